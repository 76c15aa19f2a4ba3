"""Frame-to-frame visual odometry: how far the camera moved over the ground since the last frame.

Consecutive frames overlap by most of their width, so what the map or the dictionary cannot
say between fixes the frames themselves can: ORB keypoints matched between the two frames are
rectified by each frame's own IMU attitude and scaled by its barometric height (as `pose.py`
rectifies cars), which leaves a rigid motion on the ground plane between the two cameras'
nadir points. RANSAC fits it as a similarity whose scale must come out ≈ 1 (the two heights
agree): what remains is the displacement in the previous camera's heading frame and the turn
between the frames. Turned into east/north by the previous heading, it is the filter's
displacement measurement (`filtering.Displacement`), so coasting follows the ground instead of
a constant velocity.

ORB on a half-size grey frame: the motion between frames is a few percent of the footprint,
binary descriptors are ~10× cheaper than SIFT, and the fit averages hundreds of matches.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from .camera import Intrinsics
from .errors import InputError
from .filtering import Displacement
from .flight import TelemetryRow
from .geo import angle_between_deg
from .localization.pose import rectified_offsets
from .robust import fit_similarity


@dataclass(frozen=True)
class OdometryConfig:
    """Every knob of the odometry, with why.

    `width_px` 640: half of a 1280 px frame; the motion between frames is tens of pixels there.
    `features` 1500 ORB keypoints: a few hundred survive matching and RANSAC on grass and asphalt.
    `ratio` 0.8: Lowe's test on Hamming distances. `ransac_m` 0.5: ground metres per inlier
    (a keypoint on a car roof is 1.5 m above the plane, ~1 % of its offset at 150 m).
    `min_inliers` 40 and `min_inlier_ratio` 0.25: fewer than that on a frame pair with this much
    overlap means a blurred or repetitive frame, whose fit is not trusted. `scale_tolerance`
    0.1: the fitted scale is the ratio of the heights the barometer already gave.
    `max_turn_deg` 135: a multirotor yaws up to ~100°/s at a corner of its survey (the benchmark
    flights turn 97° between two frames a second apart); `compass_tolerance_deg` 30: the turn
    must agree with the compass's (when both frames log one), as a fix's heading must.
    `sigma_floor_m` 0.1 and `sigma_per_m` 0.01: the displacement's 1-sigma is this floor plus 1 %
    of the distance (height errors scale with it), plus what `attitude_sigma_deg` 0.2 (a MEMS
    IMU's roll/pitch noise, white from frame to frame) does to both frames' rectification,
    √2·h·tan(0.2°), 0.45 m at 90 m: the largest share, and the same error the frames' fixes
    carry, so odometry bridges fixes but cannot average them; `heading_sigma_deg` 0.3 per
    step: how much each measured turn adds to the heading's uncertainty; `compass_sigma_deg` 5:
    a magnetometer's heading near a vehicle's motors, where no fix has given one yet;
    `fix_heading_sigma_deg` 0.5: a fix's heading (cars tens of metres apart).
    """

    width_px: int = 640
    features: int = 1500
    ratio: float = 0.8
    ransac_m: float = 0.5
    min_inliers: int = 40
    min_inlier_ratio: float = 0.25
    scale_tolerance: float = 0.1
    max_turn_deg: float = 135.0
    compass_tolerance_deg: float = 30.0
    sigma_floor_m: float = 0.1
    sigma_per_m: float = 0.01
    attitude_sigma_deg: float = 0.2
    heading_sigma_deg: float = 0.3
    compass_sigma_deg: float = 5.0
    fix_heading_sigma_deg: float = 0.5
    seed: int = 0

    def __post_init__(self) -> None:
        if self.width_px < 64 or self.features < 10 or self.min_inliers < 3:
            raise InputError("odometry needs width_px >= 64, features >= 10 and min_inliers >= 3")


@dataclass(frozen=True)
class Step:
    """The camera's motion from the previous frame to this one, or why there is none.

    `shift` is the displacement (metres) of this camera's nadir point from the previous one's, in
    the previous camera's heading-0 ground frame (`rectified_offsets`: east/north had it flown
    north); `turn_deg` the heading change (clockwise, as headings run); `sigma_m` the shift's
    1-sigma per axis."""

    ok: bool
    reason: str = ""
    shift: tuple[float, float] = (math.nan, math.nan)
    turn_deg: float = math.nan
    inliers: int = 0
    matches: int = 0
    sigma_m: float = math.nan

    def displacement_en(self, heading_deg: float) -> tuple[float, float]:
        """The shift in east/north metres, for the previous camera's heading."""
        psi = math.radians(heading_deg)
        x, y = self.shift
        return (math.cos(psi) * x + math.sin(psi) * y, -math.sin(psi) * x + math.cos(psi) * y)


@dataclass(frozen=True)
class _Keyframe:
    points: np.ndarray          # (N, 2) full-resolution pixels
    descriptors: np.ndarray | None
    row: TelemetryRow


class VisualOdometry:
    """`measure(image, row)` once per frame, in order: the displacement since the previous frame.

    It keeps the camera's heading, which turns the motion into east/north: a fix's heading where
    the filter accepted one (`anchor`), carried on by each frame pair's measured turn, else the
    compass; `heading_deg` is the current frame's (None where nothing gives one)."""

    def __init__(self, camera: Intrinsics, config: OdometryConfig | None = None) -> None:
        self.camera, self.config = camera, config or OdometryConfig()
        self._orb = cv2.ORB_create(nfeatures=self.config.features, fastThreshold=10)
        self._matcher = cv2.BFMatcher(cv2.NORM_HAMMING)
        self._last: _Keyframe | None = None
        self.heading_deg: float | None = None
        self.heading_sigma_deg = math.inf
        self.last_step = Step(False, "no frame yet")

    def measure(self, image: np.ndarray, row: TelemetryRow) -> Displacement | None:
        """This frame's motion since the previous one in east/north metres, with its 1-sigma (the
        heading's uncertainty included); None where the frames or the heading give none."""
        heading, sigma = self.heading_deg, self.heading_sigma_deg
        if heading is None and self._last is not None and self._last.row.heading_deg is not None:
            heading, sigma = self._last.row.heading_deg, self.config.compass_sigma_deg
        step = self.last_step = self.step(image, row)
        if not step.ok or heading is None:
            self.heading_deg, self.heading_sigma_deg = None, math.inf
            return None
        self.heading_deg = (heading + step.turn_deg) % 360.0
        self.heading_sigma_deg = math.hypot(sigma, self.config.heading_sigma_deg)
        de, dn = step.displacement_en(heading)
        return Displacement(de, dn, math.hypot(step.sigma_m, math.hypot(de, dn) * math.radians(sigma)))

    def anchor(self, heading_deg: float) -> None:
        """The current frame's heading from a fix the filter accepted."""
        self.heading_deg, self.heading_sigma_deg = heading_deg % 360.0, self.config.fix_heading_sigma_deg

    def step(self, image: np.ndarray, row: TelemetryRow) -> Step:
        """This frame's motion from the previous one (a first frame, or one without a height, has none)."""
        current = self._keyframe(image, row)
        last, self._last = self._last, current
        if last is None:
            return Step(False, "first frame")
        if not (last.row.alt_m and current.row.alt_m):
            return Step(False, "no barometric height")
        if last.descriptors is None or current.descriptors is None:
            return Step(False, "no keypoints")
        return self._motion(last, current)

    def _keyframe(self, image: np.ndarray, row: TelemetryRow) -> _Keyframe:
        grey = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        scale = min(1.0, self.config.width_px / grey.shape[1])
        small = cv2.resize(grey, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA) if scale < 1 else grey
        keypoints, descriptors = self._orb.detectAndCompute(small, None)
        points = np.array([k.pt for k in keypoints], np.float64).reshape(-1, 2) / scale
        return _Keyframe(points, descriptors, row)

    def _motion(self, last: _Keyframe, current: _Keyframe) -> Step:
        cfg = self.config
        pairs = self._matcher.knnMatch(current.descriptors, last.descriptors, k=2)
        good = [p[0] for p in pairs if len(p) == 2 and p[0].distance < cfg.ratio * p[1].distance]
        if len(good) < cfg.min_inliers:
            return Step(False, f"{len(good)} keypoint matches", matches=len(good))
        try:
            here = current.row.alt_m * rectified_offsets(self.camera, current.points[[m.queryIdx for m in good]],
                                                         current.row.roll_deg or 0.0, current.row.pitch_deg or 0.0)
            there = last.row.alt_m * rectified_offsets(self.camera, last.points[[m.trainIdx for m in good]],
                                                       last.row.roll_deg or 0.0, last.row.pitch_deg or 0.0)
        except InputError:
            return Step(False, "a keypoint above the horizon", matches=len(good))
        model, inliers = fit_similarity(here, there, cfg.ransac_m, cfg.seed)
        k = int(inliers.sum())
        if model is None or k < cfg.min_inliers or k < cfg.min_inlier_ratio * len(good):
            return Step(False, f"{k} of {len(good)} matches agree on a motion", inliers=k, matches=len(good))
        scale = math.hypot(model[0, 0], model[1, 0])
        turn = math.degrees(math.atan2(model[1, 0], model[0, 0]))   # counter-clockwise in the ground frame
        if abs(scale - 1.0) > cfg.scale_tolerance:
            return Step(False, f"scale {scale:.2f} between frames disagrees with the barometer", inliers=k,
                        matches=len(good))
        if abs(turn) > cfg.max_turn_deg:
            return Step(False, f"a {abs(turn):.0f}° turn between frames", inliers=k, matches=len(good))
        if last.row.heading_deg is not None and current.row.heading_deg is not None:
            compass = current.row.heading_deg - last.row.heading_deg
            if angle_between_deg(-turn, compass) > cfg.compass_tolerance_deg:
                return Step(False, f"a {-turn:.0f}° turn between frames where the compass turned {compass:.0f}°",
                            inliers=k, matches=len(good))
        shift = (float(model[0, 2]), float(model[1, 2]))
        residual = there[inliers] - (here[inliers] @ model[:, :2].T + model[:, 2])
        rms = float(np.sqrt(np.mean(np.sum(residual**2, axis=1))))
        height = (current.row.alt_m + last.row.alt_m) / 2
        sigma = cfg.sigma_floor_m + cfg.sigma_per_m * math.hypot(*shift) + rms / math.sqrt(k) \
            + math.sqrt(2.0) * height * math.tan(math.radians(cfg.attitude_sigma_deg))
        return Step(True, "", shift, -turn, k, len(good), sigma)
