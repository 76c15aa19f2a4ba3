"""HSV colour histograms: the re-identification baseline, and an optional block of the sentence.

A histogram ignores where the colours are, so it is blind to heading; on near-nadir views
of a few dozen cars it already tells most of them apart, and on hundreds of white cars it
cannot.
"""

from __future__ import annotations

import cv2
import numpy as np

BINS = (12, 4, 4)  # hue, saturation, value


def hsv_histogram(rgb: np.ndarray, bins: tuple[int, int, int] = BINS) -> np.ndarray:
    """Square-rooted, L2-normalised joint HSV histogram of an RGB uint8 image (float32)."""
    hsv = cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2HSV)
    hist = cv2.calcHist([hsv], [0, 1, 2], None, list(bins), [0, 180, 0, 256, 0, 256]).ravel()
    hist = np.sqrt(hist / max(hist.sum(), 1.0))
    return (hist / max(np.linalg.norm(hist), 1e-12)).astype(np.float32)


def centre_histogram(crop: np.ndarray, fraction: tuple[float, float] = (0.6, 0.5)) -> np.ndarray:
    """Histogram of the middle of a canonical crop: the car's body, not the ground around it."""
    h, w = crop.shape[:2]
    dw, dh = int(w * (1 - fraction[0]) / 2), int(h * (1 - fraction[1]) / 2)
    return hsv_histogram(crop[dh:h - dh, dw:w - dw])
