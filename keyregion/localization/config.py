"""Every knob of kr-locate's key-region fix, in one place."""

from __future__ import annotations

from dataclasses import dataclass, field

from ..errors import InputError
from .focus import FocusConfig


@dataclass(frozen=True)
class ChainConfig:
    """`frames` 1 turns chaining off. `min_inliers` 30 and `ransac_px` 4: two photos of one
    line share hundreds of keypoint matches; a relation from fewer is not trusted with cars'
    pixel positions. `max_features` 4000 at ~1600 px frames keeps matching under a second."""

    frames: int = 1
    engine: str = "sift"
    max_features: int = 4000
    ransac_px: float = 4.0
    min_inliers: int = 30
    seed: int = 0

    def __post_init__(self) -> None:
        if self.frames < 1:
            raise InputError(f"--chain-frames {self.frames} must be at least 1 (1: each frame alone)")


@dataclass(frozen=True)
class LocateConfig:
    """The key-region fix's settings, with why.

    `prob_threshold` 0.6: three of five neighbours must agree (Table 2 of the benchmark sweeps it).
    `ransac_threshold_m` 1.0: identity centres are good to ~0.2 m and box centres to ~1 px
    (0.1 m at 300 ft), but a car's roof sits 1.5 m above the ground plane it is mapped on.
    `max_queries` 16: the highest-scoring cars of a frame are enough for a pose, and encoding
    is the expensive stage (on the benchmark flights 16 and 32 gave the same fixes, 8 lost 17 %).
    `pnp_min_tilt_deg` 5: see `pose.py`. `sigma_floor_m` 0.5: the fix error that more matches
    do not remove (IMU attitude, identity centres); measured fixes were 0.4 m off on average at
    300 ft. `trusted_inliers` 10: a fix this well supported passes the filter's gate (a wrong
    lock would need ten cars to agree by chance). `scale_tolerance` 0.25: the similarity's
    height against the barometer's. `heading_tolerance_deg` 30: a compass is off by a few
    degrees, a wrong fit by anything. `search_margin_m` 15: once locked, identities within the
    predicted footprint plus this (and 3 sigma) are searched. `guide_margin_m` 2: how far from
    its predicted ground point (plus 3 sigma) a car's identity may be in guided matching, a
    little less than the spacing of parked cars. `chain`: where a frame's own matches give no
    pose, the matches of its last `chain.frames` frames together (`chain.py`). `focus`: less
    work per frame once locked (`focus.py`).
    """

    k: int = 5
    prob_threshold: float = 0.6
    max_queries: int = 16
    min_inliers: int = 3
    ransac_threshold_m: float = 1.0
    ransac_iterations: int = 2000
    pnp_min_inliers: int = 8
    pnp_min_tilt_deg: float = 5.0
    scale_tolerance: float = 0.25
    heading_tolerance_deg: float | None = 30.0
    search_margin_m: float = 15.0
    guide_margin_m: float = 2.0
    sigma_floor_m: float = 0.5
    trusted_inliers: int = 10
    seed: int = 0
    chain: ChainConfig = field(default_factory=ChainConfig)
    focus: FocusConfig = field(default_factory=FocusConfig)

    def __post_init__(self) -> None:
        checks = [
            (self.k >= 1, f"--k {self.k} must be at least 1"),
            (0.0 < self.prob_threshold <= 1.0, f"--prob-threshold {self.prob_threshold} must be in (0, 1]"),
            (self.max_queries >= 2 and self.min_inliers >= 2, "max_queries and min_inliers must be at least 2"),
            (self.ransac_threshold_m > 0 and self.sigma_floor_m > 0, "RANSAC threshold and sigma floor must be > 0"),
        ]
        for ok, message in checks:
            if not ok:
                raise InputError(message)
