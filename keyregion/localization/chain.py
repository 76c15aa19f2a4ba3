"""Several consecutive frames behind one pose: a photo survey sees each car once or twice.

Where one frame re-identifies only two or three cars correctly among ten or more candidates,
no robust fit can tell the true ones from the rest. The frames before it saw other cars, and
consecutive frames of one flight line overlap: the ground-plane homography between two frames
(keypoints, RANSAC) carries each earlier frame's matches into the current frame's pixels, so
the matches of the last few frames constrain one pose together (a car's ground point is where
it was; only the pixel it would have in this frame is computed). The chain breaks, and starts
again from the current frame, where two frames do not overlap well enough to be related.
"""

from __future__ import annotations

from collections import deque
from dataclasses import replace

import numpy as np

from ..camera import apply_homography
from ..errors import InputError
from ..matchers import Features, Matcher, make_matcher
from ..robust import fit_homography
from .config import ChainConfig
from .identities import Match


class FrameChain:
    """The matches of the last `frames` frames, kept in the newest frame's pixels.

    Keypoints are extracted only when a frame needs the chain (its own matches gave no pose):
    a frame that localized alone just starts a new chain, so flights that rarely need one pay
    almost nothing for it."""

    def __init__(self, config: ChainConfig) -> None:
        if config.frames < 2:
            raise InputError("a chain needs at least two frames (--chain-frames 2 or more)")
        self.config = config
        self.matcher: Matcher = make_matcher(config.engine)
        self.earlier: deque[list[Match]] = deque(maxlen=config.frames - 1)  # newest first
        self._last: tuple[np.ndarray, Features | None] | None = None

    def restart(self, image: np.ndarray, matches: list[Match]) -> None:
        """A new chain that starts at this frame."""
        self.earlier.clear()
        self.earlier.appendleft(list(matches))
        self._last = (image, None)

    def extend(self, image: np.ndarray, matches: list[Match]) -> list[Match]:
        """This frame's matches followed by the earlier frames' still in the chain (carried into
        this frame's pixels, newest first; an identity matched more recently is not repeated);
        this frame joins the chain."""
        features = self._features(image)
        to_here = None
        if self._last is not None:
            last_image, last_features = self._last
            to_here = self._homography(last_features if last_features is not None else self._features(last_image),
                                       features)
        if to_here is None:
            self.earlier.clear()
        for k, found in enumerate(self.earlier):
            self.earlier[k] = [_carried(m, to_here) for m in found]
        seen, carried = {m.identity for m in matches}, []
        for found in self.earlier:
            fresh = [m for m in found if m.identity not in seen]
            seen |= {m.identity for m in fresh}
            carried += fresh
        self.earlier.appendleft(list(matches))
        self._last = (image, features)
        return [*matches, *carried]

    def _features(self, image: np.ndarray) -> Features:
        return self.matcher.extract(image, self.config.max_features)

    def _homography(self, a: Features, b: Features) -> np.ndarray | None:
        """Frame a's pixels → frame b's over the ground plane, or None where they barely overlap."""
        pairs = self.matcher.match(a, b)
        if len(pairs) < self.config.min_inliers:
            return None
        hom, inliers = fit_homography(a.keypoints[pairs[:, 0]], b.keypoints[pairs[:, 1]], self.config.ransac_px,
                                      self.config.seed, max_iters=5000)
        return hom if hom is not None and inliers.sum() >= self.config.min_inliers else None


def _carried(match: Match, hom: np.ndarray) -> Match:
    u, v = apply_homography(hom, np.asarray(match.image_uv, float))
    return replace(match, image_uv=(float(u), float(v)), frames_ago=match.frames_ago + 1)
