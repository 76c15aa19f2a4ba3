"""Metrics against ground truth: detection precision, recall and AP at an IoU threshold.

AP is the area under the all-point interpolated precision/recall curve over every score
(PASCAL VOC 2010+ style), pooled over all images; precision and recall are also given at
one operating score threshold, the one a pipeline actually runs at.
"""

from __future__ import annotations

import json
from collections.abc import Collection, Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from .detection.sliced import Detection
from .errors import InputError

Boxes = Sequence[Sequence[float]]


def box_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """IoU matrix (N, M) of boxes given as x1, y1, x2, y2 rows."""
    a = np.asarray(a, dtype=float).reshape(-1, 4)
    b = np.asarray(b, dtype=float).reshape(-1, 4)
    lt = np.maximum(a[:, None, :2], b[None, :, :2])
    rb = np.minimum(a[:, None, 2:], b[None, :, 2:])
    inter = np.prod(np.clip(rb - lt, 0, None), axis=2)
    area_a = np.prod(a[:, 2:] - a[:, :2], axis=1)
    area_b = np.prod(b[:, 2:] - b[:, :2], axis=1)
    return inter / np.maximum(area_a[:, None] + area_b[None, :] - inter, 1e-12)


@dataclass(frozen=True)
class DetectionScores:
    ap: float
    precision: float
    recall: float
    true_positives: int
    false_positives: int
    false_negatives: int
    iou_threshold: float
    score_threshold: float
    images: int

    def to_json(self) -> dict:
        return {k: (round(v, 4) if isinstance(v, float) else v) for k, v in asdict(self).items()}


def detection_scores(detections: Mapping[str, Sequence[Detection]], truth: Mapping[str, Boxes],
                     iou_threshold: float = 0.5, score_threshold: float = 0.3) -> DetectionScores:
    """Greedy matching by score, per image, over the images that have ground truth."""
    scored: list[tuple[float, bool]] = []
    n_truth = 0
    for name, gt in truth.items():
        gt = np.asarray(gt, dtype=float).reshape(-1, 4)
        n_truth += len(gt)
        dets = sorted(detections.get(name, []), key=lambda d: -d.score)
        taken = np.zeros(len(gt), dtype=bool)
        iou = box_iou(np.array([d.bbox for d in dets]), gt) if dets and len(gt) else np.zeros((len(dets), len(gt)))
        for i, det in enumerate(dets):
            j = int(np.argmax(iou[i])) if len(gt) else -1
            hit = j >= 0 and iou[i, j] >= iou_threshold and not taken[j]
            if hit:
                taken[j] = True
            scored.append((det.score, hit))
    scored.sort(key=lambda t: -t[0])
    hits = np.array([h for _, h in scored], dtype=bool)
    scores = np.array([s for s, _ in scored])
    tp_cum = np.cumsum(hits)
    fp_cum = np.cumsum(~hits)
    recall = tp_cum / max(n_truth, 1)
    precision = tp_cum / np.maximum(tp_cum + fp_cum, 1)
    ap = _all_point_ap(recall, precision)
    keep = scores >= score_threshold
    tp, fp = int(hits[keep].sum()), int((~hits[keep]).sum())
    return DetectionScores(ap=float(ap), precision=tp / max(tp + fp, 1), recall=tp / max(n_truth, 1),
                           true_positives=tp, false_positives=fp, false_negatives=n_truth - tp,
                           iou_threshold=iou_threshold, score_threshold=score_threshold, images=len(truth))


def _all_point_ap(recall: np.ndarray, precision: np.ndarray) -> float:
    if len(recall) == 0:
        return 0.0
    r = np.concatenate([[0.0], recall, [recall[-1]]])
    p = np.concatenate([[1.0], precision, [0.0]])
    p = np.maximum.accumulate(p[::-1])[::-1]  # precision envelope
    return float(np.sum((r[1:] - r[:-1]) * p[1:]))


def yolo_boxes(label_path: str | Path, width: int, height: int,
               classes: Collection[int] | None = None) -> list[list[float]]:
    """Pixel boxes from a YOLO label file (`class cx cy w h`, normalised to the image size), of `classes` only if given."""
    boxes = []
    for line_no, line in enumerate(Path(label_path).read_text().splitlines(), start=1):
        parts = line.split()
        if not parts:
            continue
        try:
            label, cx, cy, w, h = (float(v) for v in parts[:5])
        except ValueError:
            raise InputError(f"{label_path}:{line_no}: expected 'class cx cy w h', got {line!r}") from None
        if classes is not None and int(label) not in classes:
            continue
        boxes.append([(cx - w / 2) * width, (cy - h / 2) * height, (cx + w / 2) * width, (cy + h / 2) * height])
    return boxes


# --------------------------------------------------------------------------------------------
# identities against the simulator's cars


@dataclass(frozen=True)
class IdentityScores:
    """Identities of a dictionary scored against the cars a flight saw.

    An identity is correct when its ground centre lies within `radius_m` of a true car (its
    nearest) and no other identity claims that car; recall counts the seen cars so claimed.
    """

    identities: int
    seen_cars: int
    correct: int
    duplicates: int        # identities that claim a car another identity also claims
    unmatched: int         # identities near no true car (false detections, bad georeference)
    precision: float
    recall: float
    mean_center_error_m: float
    median_center_error_m: float
    radius_m: float

    def to_json(self) -> dict:
        return {k: (round(v, 4) if isinstance(v, float) else v) for k, v in asdict(self).items()}


def identity_scores(centers_en: np.ndarray, cars_en: np.ndarray, seen: np.ndarray,
                    radius_m: float = 1.5) -> IdentityScores:
    """Score identity centres (N, 2) against true car centres (M, 2), in one metric frame.

    `seen` (M,) marks the cars the flight saw whole at least once; identities may still claim
    an unseen car (a partly seen one), which counts as correct but not toward recall.
    """
    centers_en, cars_en = np.asarray(centers_en, float).reshape(-1, 2), np.asarray(cars_en, float).reshape(-1, 2)
    seen = np.asarray(seen, bool)
    d = np.linalg.norm(centers_en[:, None, :] - cars_en[None, :, :], axis=2) if len(cars_en) else np.zeros((len(centers_en), 0))
    nearest = d.argmin(axis=1) if d.shape[1] else np.full(len(centers_en), -1)
    dist = d[np.arange(len(centers_en)), nearest] if d.shape[1] else np.full(len(centers_en), np.inf)
    near = dist <= radius_m
    claims = np.bincount(nearest[near], minlength=len(cars_en))
    correct = near & (claims[np.maximum(nearest, 0)] == 1)
    found = np.zeros(len(cars_en), bool)
    found[nearest[correct]] = True
    errors = dist[correct]
    n, n_seen = len(centers_en), int(seen.sum())
    return IdentityScores(
        identities=n, seen_cars=n_seen, correct=int(correct.sum()), duplicates=int((near & ~correct).sum()),
        unmatched=int((~near).sum()), precision=float(correct.sum() / n) if n else 0.0,
        recall=float((found & seen).sum() / n_seen) if n_seen else 0.0,
        mean_center_error_m=float(errors.mean()) if len(errors) else float("nan"),
        median_center_error_m=float(np.median(errors)) if len(errors) else float("nan"), radius_m=radius_m)


def flight_cars(flight_root: str | Path, min_visible: float = 0.999) -> tuple[list[dict], np.ndarray]:
    """A simulated flight's true cars (its own cars.json where cars moved, else its world's)
    and which of them it saw whole in at least one frame (from labels.json)."""
    root = Path(flight_root)
    own = root / "cars.json"
    if own.is_file():
        cars = json.loads(own.read_text())["cars"]
    else:
        world = json.loads((root / "flight.json").read_text()).get("world", "../world")
        cars = json.loads(((root / world).resolve() / "world.json").read_text())["cars"]
    labels_path = root / "labels.json"
    if not labels_path.is_file():
        raise InputError(f"{root}: no labels.json; identity scores need a simulated flight (kr-sim)")
    whole = {box["car_id"] for boxes in json.loads(labels_path.read_text()).values() for box in boxes
             if box.get("visible", 0.0) >= min_visible}
    return cars, np.array([car["id"] in whole for car in cars], bool)
