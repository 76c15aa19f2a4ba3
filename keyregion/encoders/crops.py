"""Car crops at a fixed ground resolution and a canonical heading.

A dictionary made at 300 ft with one camera must describe a car the way a later flight at
200 ft with another camera sees it, and parked cars face any way: so every crop is
resampled to `target_gsd_m` metres per pixel and rotated so the car's long axis is
horizontal. The axis comes from the pixels (an axis-aligned box of a rotated car is
nearly square, so its shape says little); see `long_axis_deg`. The remaining 180° ambiguity
is settled by a brightness rule (`brighter_left`, the encoder's default) or left to the
encoder, which can describe a crop and its half-turn alike (`OmniModeler(half_turn="both")`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from ..errors import InputError

FOOTPRINT_M = (6.4, 3.2)  # width × height of ground a crop covers: a car (≤ 5 × 2 m) and a margin for a box off centre
DEFAULT_SIZE = (128, 64)  # width × height in pixels: the footprint at 0.05 m/px


@dataclass(frozen=True)
class Crop:
    """One car, cut out, resampled and canonicalised.

    `angle_deg` is the rotation that was applied (counter-clockwise on screen): the angle of the
    car's long axis in the source frame, measured clockwise from its x axis, plus 180° if a rule turned it.
    """

    image: np.ndarray            # H×W×3 RGB uint8, long axis horizontal
    gsd_m: float | None          # ground metres per pixel of `image` (None: scaled to fit)
    angle_deg: float = 0.0
    bbox_xyxy: tuple[float, float, float, float] | None = None  # the box in the source frame


def _as_rgb(image: np.ndarray) -> np.ndarray:
    image = np.asarray(image)
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
        raise InputError(f"expected an H×W×3 RGB uint8 image, got {image.dtype} {image.shape}")
    return image


def _axis_vector(weight: np.ndarray, xs: np.ndarray, ys: np.ndarray, tensor: tuple[np.ndarray, np.ndarray, np.ndarray],
                 foreground: np.ndarray) -> complex:
    """Long axis as a doubled-angle vector: foreground moments plus the gradient structure tensor
    (`tensor`: per pixel gx·gx, gy·gy, gx·gy summed over the colour channels; all arrays flat).

    Each term has the coherence of its own 2×2 tensor as length, so a clear blob or clear
    parallel edges outvote an unclear one; gradients run across the long axis, hence the minus.
    """
    w = weight * foreground + np.float32(1e-12)
    t = float(w.sum(dtype=np.float64))
    mx, my = float(w @ xs) / t, float(w @ ys) / t
    dx, dy = xs - np.float32(mx), ys - np.float32(my)
    a, b, c = (float(w @ m) for m in (dx * dx, dy * dy, dx * dy))
    blob = complex(a - b, 2 * c) / (a + b + 1e-12)
    a, b, c = (float(weight @ component) for component in tensor)
    edges = -complex(a - b, 2 * c) / (a + b + 1e-12)
    return blob + edges


def _window(dx: np.ndarray, dy: np.ndarray, along: float, across: float, theta: float) -> np.ndarray:
    """A Gaussian window over pixel offsets (`dx`, `dy`) from its centre, `along` the angle `theta`."""
    cos, sin = np.float32(math.cos(theta)), np.float32(math.sin(theta))
    u, v = dx * cos + dy * sin, dy * cos - dx * sin
    return np.exp(u * u * np.float32(-0.5 / along ** 2) + v * v * np.float32(-0.5 / across ** 2))


def long_axis_deg(patch: np.ndarray, box: tuple[float, float, float, float], refinements: int = 2) -> float:
    """Orientation (degrees, image x to the right, y down) of the car inside `box`.

    Two cues, summed: the second moments of how much each pixel differs from the box's rim
    (the ground around the car), and the structure tensor of the colour gradients (a
    car's long sides, its neighbours' sides and the stall lines all run along it). A round
    Gaussian window starts it; `refinements` passes with a window stretched along the last
    estimate then cut off the neighbours parked beside it. On the simulator's cars, 83-99 %
    per flight come out within 15° of the truth; the moments alone 66-99 %, the tensor alone 77-94 %.
    """
    x1, y1, x2, y2 = box
    h, w = patch.shape[:2]
    xs, ys = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    inside = (xs >= x1) & (xs < x2) & (ys >= y1) & (ys < y2)
    rim = inside & ~((xs >= x1 + 2) & (xs < x2 - 2) & (ys >= y1 + 2) & (ys < y2 - 2))
    if rim.sum() < 8 or inside.sum() < 16:
        return 0.0
    # float32 throughout: 8-bit colours need no more, and it halves the cost of every crop
    lab = cv2.cvtColor(cv2.GaussianBlur(patch, (3, 3), 0), cv2.COLOR_RGB2LAB).astype(np.float32)
    dist = np.linalg.norm(lab - np.median(lab[rim], axis=0), axis=2)
    foreground = np.maximum(dist - np.median(dist[rim]), 0.0) * inside
    gx = cv2.Sobel(lab, cv2.CV_32F, 1, 0, ksize=3)  # colour gradients: a red car on grey asphalt
    gy = cv2.Sobel(lab, cv2.CV_32F, 0, 1, ksize=3)  # has almost no brightness edge
    tensor = tuple(np.einsum("ijk,ijk->ij", f, g).ravel() for f, g in ((gx, gx), (gy, gy), (gx, gy)))
    cx, cy, size = (x1 + x2) / 2, (y1 + y2) / 2, max(x2 - x1, y2 - y1)
    theta, along, across = 0.0, 0.3 * size, 0.3 * size
    flat_x, flat_y, foreground = xs.ravel(), ys.ravel(), foreground.ravel().astype(np.float32)
    dx, dy = flat_x - np.float32(cx), flat_y - np.float32(cy)
    for _ in range(refinements + 1):
        v = _axis_vector(_window(dx, dy, along, across, theta), flat_x, flat_y, tensor, foreground)
        theta, along, across = 0.5 * math.atan2(v.imag, v.real), 0.45 * size, 0.18 * size
    return math.degrees(theta)


def prepare_crop(image: np.ndarray, bbox_xyxy: tuple[float, float, float, float] | None = None,
                 gsd_m: float | None = None, target_gsd_m: float = 0.05, size: tuple[int, int] = DEFAULT_SIZE,
                 canonicalize: bool = True, brighter_left: bool = False) -> Crop:
    """Cut `bbox_xyxy` (default: the whole image) out of an RGB frame as a canonical crop.

    `gsd_m` is the frame's ground metres per pixel at the box; the crop comes out at
    `target_gsd_m` and `size` (width, height), centred on the box, the margin around the
    car being whatever of the ground the fixed size leaves. Without `gsd_m` the box's longer
    side is scaled to 80 % of the crop width. `brighter_left` settles the half-turn by a
    rule: the brighter half of the crop goes left.
    """
    image = _as_rgb(image)
    H, W = image.shape[:2]
    x1, y1, x2, y2 = (0.0, 0.0, float(W), float(H)) if bbox_xyxy is None else map(float, bbox_xyxy)
    if not (x2 > x1 and y2 > y1) or not (0 <= (x1 + x2) / 2 < W and 0 <= (y1 + y2) / 2 < H):
        raise InputError(f"crop box {bbox_xyxy} is empty or centred outside the {W}×{H} image")
    out_w, out_h = size
    scale = (gsd_m / target_gsd_m) if gsd_m else 0.8 * out_w / max(x2 - x1, y2 - y1)  # output px per source px
    if not (0 < scale < 100):
        raise InputError(f"gsd {gsd_m} m/px cannot be resampled to {target_gsd_m} m/px")
    # a square window that covers the output rectangle at any rotation
    cx, cy = (x1 + x2) / 2, (y1 + y2) / 2
    half = math.ceil(0.5 * math.hypot(out_w, out_h) / scale) + 2
    wx0, wy0 = int(math.floor(cx)) - half, int(math.floor(cy)) - half
    window = cv2.copyMakeBorder(image[max(wy0, 0):max(wy0 + 2 * half, 0), max(wx0, 0):max(wx0 + 2 * half, 0)],
                                max(-wy0, 0), max(wy0 + 2 * half - H, 0), max(-wx0, 0), max(wx0 + 2 * half - W, 0),
                                cv2.BORDER_REFLECT_101)
    if scale < 1.0:  # shrink with area averaging first, so downsampling does not alias
        side = max(round(2 * half * scale), 8)
        window = cv2.resize(window, (side, side), interpolation=cv2.INTER_AREA)
    k = window.shape[1] / (2 * half)  # window px per source px
    box = ((x1 - wx0) * k, (y1 - wy0) * k, (x2 - wx0) * k, (y2 - wy0) * k)
    angle = long_axis_deg(window, box) if canonicalize else 0.0
    m = cv2.getRotationMatrix2D(((cx - wx0) * k, (cy - wy0) * k), angle, scale / k)
    m[:, 2] += (out_w / 2 - (cx - wx0) * k, out_h / 2 - (cy - wy0) * k)
    crop = cv2.warpAffine(window, m, (out_w, out_h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT_101)
    if brighter_left:
        grey = crop.mean(axis=2)
        if grey[:, : out_w // 2].mean() < grey[:, out_w - out_w // 2:].mean():
            crop, angle = np.ascontiguousarray(crop[::-1, ::-1]), angle + 180.0
    return Crop(crop, target_gsd_m if gsd_m else None, angle, (x1, y1, x2, y2))
