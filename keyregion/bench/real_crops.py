"""Training crops cut from real labelled aerial images (the KIT AIS part of `aerial-cars`).

Why: the simulator is cleaner and more regular than any camera, and the detector trained on it
alone reaches AP50 0.76 on real nadir crops. Real cars (real paint, shadows, occlusion, road
markings and clutter around them) in the training mix close that gap.

Only sets whose licence allows training are read here (see the data READMEs): `aerial-cars/train`
(CC-BY 3.0, credit the KIT AIS Data Set, KIT IPF). Its images are about 0.13 m/px, so crops are
upsampled by a random factor to cover the drone resolutions the detector serves (0.045–0.13 m/px).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

CAR_CLASSES = frozenset({0, 3})       # aerial.names: car, minibus (a van is a car to a car detector)
IGNORED_CLASSES = frozenset({1, 2})   # truck, bus: neither car nor background, so their cells get no loss
MIN_VISIBLE = 0.4                     # as the synthetic labels: a box cut by the crop edge counts while 40 % is in


@dataclass(frozen=True)
class LabelledImage:
    """One real image (RGB) with (N, 5) boxes x1, y1, x2, y2, keep (keep = 0: ignore, not background)."""

    name: str
    image: np.ndarray
    boxes: np.ndarray


def read_yolo_folder(folder: Path, pattern: str = "*.png") -> list[LabelledImage]:
    """Images with YOLO labels (`class cx cy w h`, normalised) beside them, sorted by name."""
    out = []
    for path in sorted(folder.glob(pattern)):
        image = cv2.cvtColor(cv2.imread(str(path), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
        h, w = image.shape[:2]
        rows = []
        for line in path.with_suffix(".txt").read_text().splitlines():
            parts = line.split()
            if len(parts) < 5 or int(parts[0]) not in CAR_CLASSES | IGNORED_CLASSES:
                continue
            cx, cy, bw, bh = (float(v) for v in parts[1:5])
            rows.append([(cx - bw / 2) * w, (cy - bh / 2) * h, (cx + bw / 2) * w, (cy + bh / 2) * h,
                         float(int(parts[0]) in CAR_CLASSES)])
        out.append(LabelledImage(path.name, image, np.array(rows, np.float32).reshape(-1, 5)))
    return out


def split_held_out(images: list[LabelledImage], every: int = 5) -> tuple[list[LabelledImage], list[LabelledImage]]:
    """Every `every`-th image (by name) held out, so the real held-out score is on unseen images."""
    return ([im for i, im in enumerate(images) if i % every != every - 1],
            [im for i, im in enumerate(images) if i % every == every - 1])


def crop_labels(boxes: np.ndarray, x0: float, y0: float, scale: float, size: int) -> np.ndarray:
    """Boxes moved into a crop whose top-left is (x0, y0) in the source, resampled by `scale`."""
    moved = (boxes[:, :4] - [x0, y0, x0, y0]) * scale
    clipped = np.clip(moved, 0, size)
    area = np.prod(np.clip(moved[:, 2:] - moved[:, :2], 1e-6, None), axis=1)
    visible = np.prod(np.clip(clipped[:, 2:] - clipped[:, :2], 0, None), axis=1) / area
    keep = boxes[:, 4] * (visible >= MIN_VISIBLE)
    return np.hstack([clipped, keep[:, None]]).astype(np.float32)[visible > 0]


def real_crop(rng: np.random.Generator, source: LabelledImage, size: int,
              scale_range: tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:
    """One `size`² crop at a log-uniform upsampling in `scale_range`, most of them near a car."""
    h, w = source.image.shape[:2]
    low = max(scale_range[0], size / min(h, w))
    scale = math.exp(rng.uniform(math.log(low), math.log(max(low, scale_range[1]))))
    side = size / scale
    cars = source.boxes[source.boxes[:, 4] == 1]
    if len(cars) and rng.random() < 0.7:
        centre = cars[rng.integers(len(cars)), :4].reshape(2, 2).mean(axis=0) + rng.normal(0, side / 4, 2)
    else:
        centre = rng.uniform([0, 0], [w, h])
    x0 = float(np.clip(centre[0] - side / 2, 0, w - side))
    y0 = float(np.clip(centre[1] - side / 2, 0, h - side))
    to_crop = np.array([[scale, 0, -x0 * scale], [0, scale, -y0 * scale]])
    crop = cv2.warpAffine(source.image, to_crop, (size, size), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    return crop, crop_labels(source.boxes, x0, y0, scale, size)


def real_crops(images: list[LabelledImage], n: int, size: int, scale_range: tuple[float, float],
               seed: int) -> tuple[np.ndarray, list[np.ndarray]]:
    """`n` crops, images drawn in proportion to their area (so big mosaics are not under-sampled)."""
    rng = np.random.default_rng([seed, 11])
    area = np.array([im.image.shape[0] * im.image.shape[1] for im in images], float)
    picks = rng.choice(len(images), n, p=area / area.sum())
    crops = [real_crop(rng, images[i], size, scale_range) for i in picks]
    return np.stack([c for c, _ in crops]), [lab for _, lab in crops]
