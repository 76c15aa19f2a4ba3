"""Pictures people look at: detections on a frame (and, as stages land, tracks and identities)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import cv2
import numpy as np

if TYPE_CHECKING:
    from .detection.sliced import Detection

DETECTION_COLOUR = (255, 64, 32)   # RGB
TRUTH_COLOUR = (40, 220, 255)


def draw_detections(image_rgb: np.ndarray, detections: Sequence[Detection],
                    truth: Sequence[Sequence[float]] = ()) -> np.ndarray:
    """A copy of the image with detections (scored boxes) and optional ground-truth boxes."""
    out = image_rgb.copy()
    thick = max(1, round(min(out.shape[:2]) / 500))
    for box in truth:
        x1, y1, x2, y2 = (int(round(v)) for v in box)
        cv2.rectangle(out, (x1, y1), (x2, y2), TRUTH_COLOUR, thick)
    for det in detections:
        x1, y1, x2, y2 = (int(round(v)) for v in det.bbox)
        cv2.rectangle(out, (x1, y1), (x2, y2), DETECTION_COLOUR, thick)
        cv2.putText(out, f"{det.score:.2f}", (x1, max(10, y1 - 3)), cv2.FONT_HERSHEY_SIMPLEX, 0.35 * thick,
                    DETECTION_COLOUR, 1, cv2.LINE_AA)
    return out


def save_png(path: str | Path, image_rgb: np.ndarray) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), cv2.cvtColor(image_rgb, cv2.COLOR_RGB2BGR)):
        raise OSError(f"could not write {path}")


def draw_path(map_rgb: np.ndarray, path_px: np.ndarray, footprints_px: Sequence[np.ndarray] = (),
              colour: tuple[int, int, int] = (255, 40, 40)) -> np.ndarray:
    """A copy of a map image with a flight path (pixel polyline) and some frame footprints on it."""
    out = map_rgb.copy()
    thick = max(2, round(min(out.shape[:2]) / 400))
    for quad in footprints_px:
        cv2.polylines(out, [np.round(quad).astype(np.int32)], True, (255, 255, 255), max(1, thick // 2), cv2.LINE_AA)
    cv2.polylines(out, [np.round(path_px).astype(np.int32)], False, colour, thick, cv2.LINE_AA)
    start = tuple(int(v) for v in np.round(path_px[0]))
    cv2.circle(out, start, 3 * thick, (40, 255, 40), -1, cv2.LINE_AA)
    return out
