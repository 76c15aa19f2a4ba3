"""Seeded robust fits: RANSAC similarity and homography between two point sets.

OpenCV's RANSAC (and FLANN's randomized trees) draw from one process-wide RNG, so every
seeded draw in keyregion goes through `seeded`: the same inputs and seed give the same
model, whatever ran before.
"""

from __future__ import annotations

import cv2
import numpy as np

METHODS = {"magsac": cv2.USAC_MAGSAC, "ransac": cv2.RANSAC}


def seeded(seed: int) -> None:
    """Seed OpenCV's global RNG right before a call that draws from it."""
    cv2.setRNGSeed(int(seed))


def fit_similarity(src: np.ndarray, dst: np.ndarray, threshold: float, seed: int, max_iters: int = 2000,
                   confidence: float = 0.999) -> tuple[np.ndarray | None, np.ndarray]:
    """A 4-DOF similarity (2x3: scale, rotation, shift) from `src` to `dst` by RANSAC, and the
    inlier mask (all False when none was found)."""
    seeded(seed)
    model, mask = cv2.estimateAffinePartial2D(src, dst,
                                              method=cv2.RANSAC, ransacReprojThreshold=threshold,
                                              maxIters=max_iters, confidence=confidence)
    return model, _mask(mask, len(src))


def fit_homography(src: np.ndarray, dst: np.ndarray, threshold: float, seed: int, max_iters: int = 2000,
                   confidence: float = 0.999, method: str = "ransac") -> tuple[np.ndarray | None, np.ndarray]:
    """A homography (3x3) from `src` to `dst` by RANSAC (`method` "ransac" or "magsac"), and
    the inlier mask (all False when none was found). Points are passed as given (their dtype
    is part of the result)."""
    seeded(seed)
    hom, mask = cv2.findHomography(src, dst, METHODS[method],
                                   threshold, maxIters=max_iters, confidence=confidence)
    return hom, _mask(mask, len(src))


def _mask(mask: np.ndarray | None, n: int) -> np.ndarray:
    return np.zeros(n, bool) if mask is None else mask.ravel().astype(bool)
