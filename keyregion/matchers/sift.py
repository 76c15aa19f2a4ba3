"""SIFT keypoints, FLANN KD-tree nearest neighbours and Lowe's ratio test (VNS report, 4.2-4.3)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import cv2
import numpy as np

from ..robust import seeded
from .base import Features, Matcher, Preprocess, radius_nms

_FLANN_KDTREE = 1


@dataclass(frozen=True)
class SiftConfig:
    """SIFT/FLANN knobs, with defaults measured on the kr-sim paper flights against the
    other-day map (figures in the registration benchmark).

    `nfeatures` caps a frame's features (a map index sets its own cap from the map area). A
    contrast threshold of 0.02 (OpenCV's default is 0.04) keeps the faint texture left under
    other-day light: the 200 ft tracking rate rose from 52 % to 81 %; RootSIFT (Hellinger
    descriptors) and a ratio of 0.8 instead of Lowe's 0.75 took it to 100 % with more inliers
    at 300 ft. One randomized KD-tree with 32 checks keeps as many ratio-test survivors as
    four trees with 64 checks at a third of the matching time. `nms_radius_px` > 0 thins
    keypoints to one per radius.
    """

    nfeatures: int = 2000
    contrast_threshold: float = 0.02
    edge_threshold: float = 10.0
    sigma: float = 1.6
    n_octave_layers: int = 3
    nms_radius_px: float = 0.0
    root_sift: bool = True
    ratio: float = 0.8
    flann_trees: int = 1
    flann_checks: int = 32
    seed: int = 0


class SiftMatcher(Matcher):
    """OpenCV SIFT + FLANN KD-tree kNN + ratio test.

    CLAHE is on by default: against the other-day map it raised tracking from 85 % to 95 %
    (mapping flight, 300 ft), 91 % to 100 % (300 ft) and 72 % to 100 % (200 ft), as the VNS
    report found for SIFT on real video. Rechecked with the filter (keyregion/bench/keypoints.py,
    64 frames): 95 % vs 91 % locked at 300 ft, 97 % vs 72 % at 200 ft, for a mean error of
    1.1 m instead of 0.5-0.8 m (CLAHE lets in weaker, less precise matches). The real
    UAV-to-satellite pairs could not decide (neither setting registers them). The VNS report
    found CLAHE hurts LoFTR, so the LoFTR engine declares `Preprocess(clahe=False)`.
    """

    name = "sift"
    config_class = SiftConfig
    default_preprocess = Preprocess(clahe=True)
    scale_invariant = True
    query_options: ClassVar[frozenset[str]] = frozenset(
        {"nfeatures", "root_sift", "ratio", "flann_trees", "flann_checks", "seed"})
    config: SiftConfig

    def _sift(self, nfeatures: int) -> cv2.SIFT:
        c = self.config
        return cv2.SIFT_create(nfeatures=nfeatures, nOctaveLayers=c.n_octave_layers,
                               contrastThreshold=c.contrast_threshold, edgeThreshold=c.edge_threshold,
                               sigma=c.sigma)

    def extract(self, image: np.ndarray, max_features: int | None = None) -> Features:
        gray = self.preprocess(image)
        cap = self.config.nfeatures if max_features is None else int(max_features)
        if cap <= 0:
            return Features.empty(128, np.uint8)
        if self.config.nms_radius_px > 0:
            sift = self._sift(0)
            kps = sift.detect(gray, None)
            pts = np.array([k.pt for k in kps], np.float32).reshape(-1, 2)
            resp = np.array([k.response for k in kps], np.float32)
            keep = radius_nms(pts, resp, self.config.nms_radius_px)
            keep = keep[np.argsort(-resp[keep], kind="stable")[:cap]]
            kps, desc = sift.compute(gray, [kps[i] for i in np.sort(keep)])
        else:
            kps, desc = self._sift(cap).detectAndCompute(gray, None)
        if desc is None or not kps:
            return Features.empty(128, np.uint8)
        # OpenCV puts pixel centres on integers; keyregion puts them at +0.5. SIFT descriptors
        # are saturated integers 0..255, so uint8 stores them losslessly in a quarter of the space.
        pts = np.array([k.pt for k in kps], np.float32) + np.float32(0.5)
        return Features(pts, desc.astype(np.uint8), np.array([k.response for k in kps], np.float32))

    def match(self, a: Features, b: Features) -> np.ndarray:
        if len(a) == 0 or len(b) < 2:
            return np.zeros((0, 2), np.int64)
        seeded(self.config.seed)  # FLANN's randomized KD-trees draw from OpenCV's RNG
        params = {"algorithm": _FLANN_KDTREE, "trees": self.config.flann_trees}
        tree = cv2.flann_Index(self._prepare(b.descriptors), params)
        nn, dist2 = tree.knnSearch(self._prepare(a.descriptors), 2, params={"checks": self.config.flann_checks})
        keep = np.flatnonzero(dist2[:, 0] < self.config.ratio**2 * dist2[:, 1])  # squared L2 distances
        return np.column_stack([keep, nn[keep, 0]]).astype(np.int64)

    def _prepare(self, desc: np.ndarray) -> np.ndarray:
        """float32 for FLANN; RootSIFT: L1-normalise, then square-root (Arandjelovic & Zisserman 2012)."""
        d = np.asarray(desc, np.float32)
        if self.config.root_sift:
            d = np.sqrt(d / np.maximum(d.sum(axis=1, keepdims=True), 1e-6))
        return np.ascontiguousarray(d)
