"""Metrics against ground truth: detection precision, recall and AP at an IoU threshold.

AP is the area under the all-point interpolated precision/recall curve over every score
(PASCAL VOC 2010+ style), pooled over all images; precision and recall are also given at
one operating score threshold, the one a pipeline actually runs at.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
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


def yolo_boxes(label_path: str | Path, width: int, height: int) -> list[list[float]]:
    """Pixel boxes from a YOLO label file (`class cx cy w h`, normalised to the image size)."""
    boxes = []
    for line_no, line in enumerate(Path(label_path).read_text().splitlines(), start=1):
        parts = line.split()
        if not parts:
            continue
        try:
            _, cx, cy, w, h = (float(v) for v in parts[:5])
        except ValueError:
            raise InputError(f"{label_path}:{line_no}: expected 'class cx cy w h', got {line!r}") from None
        boxes.append([(cx - w / 2) * width, (cy - h / 2) * height, (cx + w / 2) * width, (cy + h / 2) * height])
    return boxes
