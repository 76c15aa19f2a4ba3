"""Less work per frame once locked: where to detect, and which cars need no new descriptor.

A locked filter predicts the camera's ground position and heading; with the barometer and the
IMU that predicts where each dictionary identity appears in the frame. Two savings follow:

- `detection_window`: the detector runs only on the block of SAHI slices that holds enough
  predicted identities (`FocusConfig.min_identities`) instead of the whole frame;
- `DescriptorMemory`: a car seen in the previous frame, whose predicted ground point falls on
  that frame's ground point of the same box, keeps its descriptor; only cars new in view are
  encoded. A few of the reused ones are encoded again every frame and must still look the same
  (`verify`), so a prediction that has slipped by one parking space is caught, not believed.

When the prediction is wrong the cost is one more pass: a window that yields no fix is followed
by the whole frame (`loop.py`), and a failed verification encodes every car of the frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..camera import Intrinsics, Pose, ground_to_image
from ..detection.sliced import Window
from ..errors import InputError
from ..flight import TelemetryRow
from ..robust import fit_similarity


@dataclass(frozen=True)
class FocusConfig:
    """`window`: detect in a window once locked; it must hold `min_identities` predicted
    identities `margin_px` inside its edges (16 cars are encoded per frame, the detector finds
    ~95 % of them and not all are re-identified). The prediction must be good to `max_sigma_m`.
    `reuse`: keep the descriptors of cars seen in the last frame whose predicted ground point
    is within `reuse_gate_m` of theirs there and no other car's within `reuse_clear_m`
    (parked cars stand ~2.5 m apart); `verify` reused cars are encoded again and must keep a
    mean cosine of `min_cosine` with their kept descriptors (the same car in consecutive frames:
    mostly 0.9 and more, rarely below 0.8; another car: median 0.3, 1 in 100 over 0.85)."""

    window: bool = True
    min_identities: int = 20
    margin_px: float = 24.0
    max_sigma_m: float = 3.0
    reuse: bool = True
    reuse_gate_m: float = 0.75
    reuse_clear_m: float = 2.0
    reuse_max_sigma_m: float = 2.5
    verify: int = 2
    min_cosine: float = 0.8

    def __post_init__(self) -> None:
        if self.min_identities < 1 or self.margin_px < 0 or self.verify < 0:
            raise InputError("focus: min_identities must be at least 1, margin_px and verify not negative")


def image_points(camera: Intrinsics, en: np.ndarray, row: TelemetryRow, camera_en: tuple[float, float],
                 heading_deg: float) -> np.ndarray:
    """Pixels (N, 2) of ground points for a camera at `camera_en` with this heading and the
    logged height and attitude: the inverse of `pose.predicted_ground`."""
    pose = Pose(float(camera_en[0]), float(camera_en[1]), float(row.alt_m), float(heading_deg),
                row.roll_deg or 0.0, row.pitch_deg or 0.0)
    return ground_to_image(camera, pose, np.asarray(en, float).reshape(-1, 2))


def slice_grid(width: int, height: int, slice_size: int, overlap: float) -> tuple[list[int], list[int]]:
    """The x and y origins of SAHI's slices of a `width` × `height` frame (as `sahi.slicing`
    cuts them: a step of the size less its whole-pixel overlap, the last one flush with the edge)."""
    step = slice_size - int(overlap * slice_size)

    def origins(extent: int) -> list[int]:
        starts, x = [], 0
        while x + slice_size < extent:
            starts.append(x)
            x += step
        return [*starts, x if x + slice_size == extent else max(0, extent - slice_size)]
    return origins(width), origins(height)


def detection_window(uv: np.ndarray, width: int, height: int, slice_size: int, overlap: float,
                     min_identities: int, margin_px: float, kept_uv: np.ndarray | None = None) -> Window | None:
    """The cheapest block of whole SAHI slices (x0, y0, x1, y1) holding `min_identities` of the
    predicted pixels `uv` at least `margin_px` inside it; None: only the whole frame does.
    Cost is the block's slice count; among equals, the one holding most of `kept_uv` (the last
    frame's described cars, whose descriptors are kept only if they are detected again), then
    most identities, then the most central."""
    kept_uv = np.empty((0, 2)) if kept_uv is None else kept_uv
    xs, ys = slice_grid(width, height, slice_size, overlap)
    best: tuple[tuple[float, ...], Window] | None = None
    for i0 in range(len(xs)):
        for i1 in range(i0, len(xs)):
            for j0 in range(len(ys)):
                for j1 in range(j0, len(ys)):
                    box = (xs[i0], ys[j0], min(xs[i1] + slice_size, width), min(ys[j1] + slice_size, height))
                    slices = (i1 - i0 + 1) * (j1 - j0 + 1)
                    if slices == len(xs) * len(ys):
                        continue
                    inside = _inside(uv, box, margin_px, width, height)
                    if inside < min_identities:
                        continue
                    off_centre = math.hypot((box[0] + box[2] - width) / 2, (box[1] + box[3] - height) / 2)
                    key = (slices, -_inside(kept_uv, box, margin_px, width, height), -inside, off_centre)
                    if best is None or key < best[0]:
                        best = (key, box)
    return None if best is None else best[1]


def _inside(uv: np.ndarray, box: Window, margin: float, width: int, height: int) -> int:
    """Points inside `box`, `margin` from its edges, except edges that are the frame's own."""
    x0, y0, x1, y1 = box
    lo = np.array([x0 + margin if x0 > 0 else 0.0, y0 + margin if y0 > 0 else 0.0])
    hi = np.array([x1 - margin if x1 < width else width, y1 - margin if y1 < height else height])
    return int(np.all((uv >= lo) & (uv < hi), axis=1).sum())


class DescriptorMemory:
    """The last located frame's cars (ground points by its fix, descriptors), to reuse in the next."""

    def __init__(self, config: FocusConfig) -> None:
        self.config = config
        self.ground: np.ndarray | None = None
        self.descriptors: np.ndarray | None = None

    def forget(self) -> None:
        self.ground = self.descriptors = None

    def remember(self, ground_en: np.ndarray, descriptors: np.ndarray) -> None:
        self.ground, self.descriptors = np.asarray(ground_en, float), descriptors

    def recall(self, predicted_en: np.ndarray, sigma_m: float) -> dict[int, int]:
        """Car of this frame → the remembered car it is, for cars unambiguously where one was.

        The filter's prediction is good to a metre or two, not to a parking space, so the shift
        that lays this frame's cars onto the last frame's is measured first (`frame_shift`)."""
        cfg = self.config
        if self.ground is None or len(self.ground) < 2 or len(predicted_en) == 0 or sigma_m > cfg.reuse_max_sigma_m:
            return {}
        shift = frame_shift(predicted_en, self.ground, 3 * sigma_m + cfg.reuse_gate_m, cfg.reuse_gate_m,
                            prior_m=sigma_m + cfg.reuse_gate_m)
        if shift is None:
            return {}
        d = np.linalg.norm(self._aligned(predicted_en + shift)[:, None, :] - self.ground[None, :, :], axis=2)
        order = np.argsort(d, axis=1)
        rows = np.arange(len(d))
        nearest, second = d[rows, order[:, 0]], d[rows, order[:, 1]]
        pairs = {q: int(order[q, 0]) for q in range(len(d))
                 if nearest[q] <= cfg.reuse_gate_m and second[q] >= cfg.reuse_clear_m}
        taken: dict[int, int] = {}
        for q, j in sorted(pairs.items(), key=lambda kv: nearest[kv[0]]):
            if j not in taken.values():
                taken[q] = j
        return dict(sorted(taken.items()))

    def _aligned(self, moved: np.ndarray) -> np.ndarray:
        """The shifted points laid on the remembered ones by a similarity, fitted (RANSAC, seeded) on the
        pairs within twice the reuse gate: a fix's heading is good to a degree or so and its height to a
        metre, which moves a car 30 m from the centre by half a metre, more than any shift takes out and
        most of the reuse gate. A fit that turns or scales more than that is not believed."""
        gate = self.config.reuse_gate_m
        d = np.linalg.norm(moved[:, None, :] - self.ground[None, :, :], axis=2)
        near = d.min(axis=1) <= 2 * gate
        if near.sum() < 3:
            return moved
        model, inliers = fit_similarity(moved[near], self.ground[d.argmin(axis=1)[near]], gate, seed=0)
        if model is None or inliers.sum() < 3:
            return moved
        scale = math.hypot(*model[:, 0])
        if abs(scale - 1.0) > 0.05 or math.degrees(abs(math.atan2(model[1, 0], model[0, 0]))) > 5.0:
            return moved
        return moved @ model[:, :2].T + model[:, 2]


def frame_shift(points: np.ndarray, reference: np.ndarray, reach_m: float, tolerance_m: float,
                min_pairs: int = 3, prior_m: float | None = None) -> np.ndarray | None:
    """The translation (within `reach_m`) that lays most `points` within `tolerance_m` of a
    `reference` point, refined over its supporters; None when fewer than `min_pairs` agree, or
    when a second translation at least a car's length away is as well supported. A row of evenly
    parked cars fits a shift by one space as well as the true one: there the prediction decides
    when it can, that is when exactly one of the best-supported shifts lies within `prior_m` of
    no shift at all (a locked filter is good to about a metre, a parking space is 2.5 m); the
    cars `DescriptorMemory`'s caller encodes again to verify catch what slips through."""
    offsets = (reference[None, :, :] - points[:, None, :]).reshape(-1, 2)
    offsets = offsets[np.linalg.norm(offsets, axis=1) <= reach_m]
    if len(offsets) < min_pairs:
        return None
    near = np.linalg.norm(offsets[:, None, :] - offsets[None, :, :], axis=2) <= tolerance_m
    support = near.sum(1)
    best = int(np.argmax(support))
    if support[best] < min_pairs:
        return None
    rival = np.linalg.norm(offsets - offsets[best], axis=1) > 2 * tolerance_m + 1.0
    if rival.any() and support[rival].max() >= support[best]:
        if prior_m is None:
            return None
        top = np.flatnonzero(support == support[best])
        close = top[np.linalg.norm(offsets[top], axis=1) <= prior_m]
        if len(close) == 0 or np.ptp(offsets[close], axis=0).max() > 2 * tolerance_m:
            return None
        best = int(close[0])
    return offsets[near[best]].mean(axis=0)
