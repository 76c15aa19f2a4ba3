"""Detection records and SAHI sliced inference over one frame.

Cars in a 1280×720 frame from 300 ft are about 45×18 px: slicing lets a detector look at
them at its own input scale, and SAHI merges the boxes that slice borders cut in two.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from sahi.models.base import DetectionModel
from sahi.predict import get_sliced_prediction

from ..errors import InputError

Window = tuple[int, int, int, int]
"""x0, y0, x1, y1 in a frame's pixels: the part of it to detect in."""

POSTPROCESS_TYPES = ("GREEDYNMM", "NMM", "NMS", "LSNMS")
MATCH_METRICS = ("IOS", "IOU")


@dataclass(frozen=True)
class Detection:
    """One detected object: an axis-aligned box in the image's own pixels."""

    bbox: tuple[float, float, float, float]  # x1, y1, x2, y2
    score: float
    label: str = "car"

    @property
    def center(self) -> tuple[float, float]:
        x1, y1, x2, y2 = self.bbox
        return (x1 + x2) / 2, (y1 + y2) / 2

    def to_json(self) -> dict:
        return {"bbox_xyxy": [round(float(v), 2) for v in self.bbox], "score": round(float(self.score), 4),
                "class": self.label}


@dataclass(frozen=True)
class SliceConfig:
    """How SAHI slices a frame and merges what the slices found (defaults chosen by measurement)."""

    slice_size: int = 512
    overlap: float = 0.2
    standard_pred: bool = False      # also run on the whole frame, downscaled by the model itself
    postprocess: str = "GREEDYNMM"   # NMM/IOS left duplicates in SAHI 0.12.8; GREEDYNMM/IOS merges cut boxes
    match_metric: str = "IOS"
    match_threshold: float = 0.5
    confidence: float = 0.4
    classes: tuple[str, ...] | None = None  # keep only these category names (other backends)

    def validate(self) -> None:
        checks = [
            (32 <= self.slice_size <= 4096, f"slice size {self.slice_size} must be 32 to 4096 pixels"),
            (0.0 <= self.overlap < 0.9, f"slice overlap {self.overlap} must be in [0, 0.9)"),
            (self.postprocess in POSTPROCESS_TYPES, f"postprocess {self.postprocess!r}: choose one of {', '.join(POSTPROCESS_TYPES)}"),
            (self.match_metric in MATCH_METRICS, f"match metric {self.match_metric!r}: choose IOS or IOU"),
            (0.0 < self.match_threshold <= 1.0, "match threshold must be in (0, 1]"),
            (0.0 <= self.confidence <= 1.0, f"confidence {self.confidence} must be in [0, 1]"),
        ]
        for ok, message in checks:
            if not ok:
                raise InputError(message)

    def to_json(self) -> dict:
        return {**self.__dict__, "classes": list(self.classes) if self.classes else None}


def detect(model: DetectionModel, image_rgb: np.ndarray, config: SliceConfig = SliceConfig()) -> list[Detection]:
    """Sliced inference on one RGB frame; boxes come back in the frame's own pixels."""
    model.confidence_threshold = config.confidence
    result = get_sliced_prediction(
        image_rgb, model,
        slice_height=config.slice_size, slice_width=config.slice_size,
        overlap_height_ratio=config.overlap, overlap_width_ratio=config.overlap,
        perform_standard_pred=config.standard_pred,
        postprocess_type=config.postprocess, postprocess_match_metric=config.match_metric,
        postprocess_match_threshold=config.match_threshold, postprocess_class_agnostic=True,
        force_postprocess_type=True,  # below confidence 0.1 SAHI would silently switch to NMS
        verbose=0,
    )
    detections = []
    for p in result.object_prediction_list:
        name = p.category.name or "car"
        if p.score.value < config.confidence or (config.classes and name not in config.classes):
            continue
        detections.append(Detection(tuple(float(v) for v in p.bbox.to_xyxy()), float(p.score.value), name))
    return sorted(detections, key=lambda d: -d.score)


def detect_in_window(model: DetectionModel, image_rgb: np.ndarray, window: Window,
                     config: SliceConfig = SliceConfig()) -> list[Detection]:
    """Sliced inference on a window of the frame, boxes in the frame's pixels; a box touching a
    window edge inside the frame is dropped (its car is cut, and its centre with it)."""
    x0, y0, x1, y1 = window
    h, w = image_rgb.shape[:2]
    found = detect(model, np.ascontiguousarray(image_rgb[y0:y1, x0:x1]), config)
    lo = (x0 + 1 if x0 > 0 else -np.inf, y0 + 1 if y0 > 0 else -np.inf)
    hi = (x1 - 1 if x1 < w else np.inf, y1 - 1 if y1 < h else np.inf)
    shifted = [Detection((a + x0, b + y0, c + x0, d + y0), det.score, det.label)
               for det in found for a, b, c, d in [det.bbox]]
    return [d for d in shifted if d.bbox[0] > lo[0] and d.bbox[1] > lo[1] and d.bbox[2] < hi[0] and d.bbox[3] < hi[1]]


def detect_images(model: DetectionModel, images: list, config: SliceConfig = SliceConfig(),
                  progress: bool = True) -> dict[str, list[Detection]]:
    """Detections for each image path, keyed by file name, with a progress bar over images."""
    from ..flight import read_image
    from ..progress import bar as progress_bar

    config.validate()
    return {Path(p).name: detect(model, read_image(p), config)
            for p in progress_bar(images, desc="detect", unit="image", disable=not progress)}
