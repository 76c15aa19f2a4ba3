"""Where the camera is, from cars re-identified in the frame: matches → `Fix` (paper, section 3.3).

The IMU's roll and pitch rectify the image (VNS report: 2° of tilt at 300 ft is 3 m): each box
centre becomes the level camera's ground offset per metre of height, rotated by the unknown
heading. Ground = C + h·R(ψ)·p is then a similarity whose translation C is the point straight
below the camera, its scale h the height and its rotation ψ the heading: RANSAC fits it from 2
matches up. With `pnp_min_inliers` or more inliers the full camera pose is also solved (a
homography decomposed with the intrinsics, refined by PnP on the ground plane). It is used only
when it finds the camera tilted `pnp_min_tilt_deg` or more from what the IMU says (a mount tilt
nobody logged): at nadir, PnP's own tilt trades off against position and its fixes were 3×
worse than the IMU-rectified similarity (mean 1.26 m vs 0.40 m on the 300 ft benchmark flight).

What needs no GPS bounds both: the barometric height the scale, the compass the rotation.
Everything here is a pure function of its arguments.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace

import cv2
import numpy as np

from ..camera import (Intrinsics, Pose, axes_angle_deg, heading_of, imu_attitude, pose_from_ground_homography,
                      rotation_enu_from_camera)
from ..errors import InputError
from ..flight import TelemetryRow
from ..geo import angle_between_deg
from ..robust import fit_homography, fit_similarity
from .config import LocateConfig
from .identities import Match


@dataclass(frozen=True)
class PoseMatch:
    """A match as the pose saw it, for a picture of the fix (`keyregion.dashboard`): the car's
    image point, its identity's ground point (local metres) and whether the pose kept it."""

    uv: tuple[float, float]
    ground_en: tuple[float, float]
    inlier: bool


@dataclass(frozen=True)
class Fix:
    """One frame's camera ground position (local metres), or why there is none.

    `strength` grows with inliers and falls with the residual; `sigma_m` is the 1-sigma the
    Kalman filter takes as measurement noise; a `trusted` fix passes the filter's gate.
    `pose_matches` and `footprint_en` (the frame's corners on the ground) say what the fix was
    made from and what it saw, in a few numbers, for whoever draws it. `compass_off_deg`, on a
    frame with no fix, is how far from the compass a fit was that the compass alone refused
    (NaN where none was): half a turn, frame after frame, is a log turned round (`loop.compass_warnings`)."""

    ok: bool
    reason: str = ""
    e: float = math.nan
    n: float = math.nan
    height_m: float = math.nan
    heading_deg: float = math.nan
    detections: int = 0
    matches: int = 0
    inliers: int = 0
    residual_m: float = math.nan
    model: str = ""
    strength: float = 0.0
    sigma_m: float = math.nan
    trusted: bool = False
    pose_matches: tuple[PoseMatch, ...] = ()
    footprint_en: tuple[tuple[float, float], ...] = ()
    compass_off_deg: float = math.nan


def rectified_offsets(camera: Intrinsics, uv: np.ndarray, roll_deg: float, pitch_deg: float) -> np.ndarray:
    """Ground offsets (N, 2) per metre of height of image points, for a camera with heading 0.

    Ground = C + h·R(ψ)·p for the point C below the camera, height h and heading ψ: the
    IMU's attitude is taken out here, so what is left to fit is a similarity.
    """
    rot = rotation_enu_from_camera(Pose(0.0, 0.0, 1.0, 0.0, roll_deg, pitch_deg))
    rays = np.column_stack([(uv[:, 0] - camera.cx) / camera.fx, (uv[:, 1] - camera.cy) / camera.fy,
                            np.ones(len(uv))]) @ rot.T
    if np.any(rays[:, 2] >= 0):
        raise InputError("a detection lies at or above the horizon; kr-locate needs a downward-looking camera")
    return rays[:, :2] / -rays[:, 2:3]


def predicted_ground(camera: Intrinsics, uv: np.ndarray, row: TelemetryRow, en: tuple[float, float],
                     heading_deg: float) -> np.ndarray:
    """Ground points (N, 2) of image points for a camera at `en` with this heading and the
    logged height and attitude: where guided matching looks for each car's identity."""
    offsets = rectified_offsets(camera, uv, row.roll_deg or 0.0, row.pitch_deg or 0.0)
    psi = math.radians(heading_deg)
    turn = np.array([[math.cos(psi), math.sin(psi)], [-math.sin(psi), math.cos(psi)]])
    return np.asarray(en) + row.alt_m * offsets @ turn.T


def solve_ground_pose(matches: Sequence[Match], camera: Intrinsics, row: TelemetryRow,
                      config: LocateConfig = LocateConfig(), detections: int = 0) -> Fix:
    """The camera's ground position from re-identified cars; `row` gives only height and
    attitude (barometer, IMU, compass), never GPS. `detections` is the frame's car count, kept
    on the fix for the track."""
    base = {"detections": detections, "matches": len(matches)}
    if len(matches) < max(2, config.min_inliers):
        return Fix(False, f"{len(matches)} re-identified cars", **base)
    uv = np.array([m.image_uv for m in matches])
    ground = np.array([m.ground_en for m in matches])
    level = level_pose(uv, ground, camera, row, config)
    tilted = tilted_pose(uv, ground, camera, row, config) if len(matches) >= config.pnp_min_inliers else None
    fix = choose_pose(level, tilted)
    if fix is None:
        return Fix(False, "no consistent geometry", **base)
    if not fix.ok:
        return replace(fix, **base)
    k = fix.inliers
    # attitude and map errors do not average out over matches; the residual's share does
    sigma = math.hypot(config.sigma_floor_m, fix.residual_m * math.sqrt(2.0 / k))
    strength = round(k / (k + 3.0) * math.exp(-fix.residual_m / (2 * config.ransac_threshold_m)), 4)
    # a fix guided matches helped make checks a prediction, so only appearance makes it trusted
    by_appearance = sum(not m.guided for m in matches)
    return replace(fix, **base, strength=strength, sigma_m=sigma,
                   trusted=min(k, by_appearance) >= config.trusted_inliers,
                   footprint_en=ground_footprint(camera, row, fix))


def ground_footprint(camera: Intrinsics, row: TelemetryRow, fix: Fix) -> tuple[tuple[float, float], ...]:
    """The frame's four corners on the ground (local metres) for a fix, at the logged attitude
    and the fix's own height; none where a corner looks above the horizon."""
    corners = np.array([[0.0, 0.0], [camera.width, 0.0], [camera.width, camera.height], [0.0, camera.height]])
    try:
        ground = predicted_ground(camera, corners, replace(row, alt_m=fix.height_m), (fix.e, fix.n), fix.heading_deg)
    except InputError:
        return ()
    return tuple((float(e), float(n)) for e, n in ground)


def _pose_matches(uv: np.ndarray, ground: np.ndarray, inliers: np.ndarray) -> tuple[PoseMatch, ...]:
    return tuple(PoseMatch((float(p[0]), float(p[1])), (float(g[0]), float(g[1])), bool(k))
                 for p, g, k in zip(uv, ground, inliers))


def choose_pose(level: Fix | None, tilted: Fix | None) -> Fix | None:
    """The tilted (PnP) pose only where it explains clearly more cars, or the same cars at half
    the residual; else the IMU-rectified one."""
    if tilted is not None and (level is None or not level.ok or tilted.inliers >= 1.25 * level.inliers + 1
                               or (tilted.inliers >= level.inliers and tilted.residual_m <= 0.5 * level.residual_m)):
        return tilted
    return level


def level_pose(uv: np.ndarray, ground: np.ndarray, camera: Intrinsics, row: TelemetryRow,
               config: LocateConfig = LocateConfig()) -> Fix | None:
    """The IMU-rectified similarity (a level camera at the IMU's attitude), by RANSAC; None
    when RANSAC finds nothing."""
    offsets = rectified_offsets(camera, uv, row.roll_deg or 0.0, row.pitch_deg or 0.0)
    model, inliers = fit_similarity(offsets, ground, config.ransac_threshold_m, config.seed,
                                    config.ransac_iterations)
    if model is None:
        return None
    scale = math.hypot(model[0, 0], model[1, 0])
    heading = (-math.degrees(math.atan2(model[1, 0], model[0, 0]))) % 360.0
    problem = implausible(scale, heading, row, int(inliers.sum()), config)
    if problem:
        return Fix(False, problem, inliers=int(inliers.sum()),
                   compass_off_deg=compass_refusal(scale, heading, row, int(inliers.sum()), config))
    pred = offsets[inliers] @ model[:, :2].T + model[:, 2]
    residual = float(np.sqrt(np.mean(np.sum((pred - ground[inliers]) ** 2, axis=1))))
    return Fix(True, "", float(model[0, 2]), float(model[1, 2]), scale, heading, inliers=int(inliers.sum()),
               residual_m=residual, model="similarity", pose_matches=_pose_matches(uv, ground, inliers))


def tilted_pose(uv: np.ndarray, ground: np.ndarray, camera: Intrinsics, row: TelemetryRow,
                config: LocateConfig = LocateConfig()) -> Fix | None:
    """The full camera pose, for a camera tilted away from what the IMU says (an unlogged mount
    tilt): a RANSAC homography, decomposed with the intrinsics, refined by PnP on its inliers.
    None unless it finds a plausible tilt of `pnp_min_tilt_deg` or more."""
    hom, inliers = fit_homography(uv, ground, config.ransac_threshold_m, config.seed, config.ransac_iterations)
    if hom is None or inliers.sum() < config.pnp_min_inliers or abs(np.linalg.det(hom)) < 1e-12:
        return None
    obj = np.column_stack([ground[inliers], np.zeros(int(inliers.sum()))])
    centre, rot = pose_from_ground_homography(camera, np.linalg.inv(hom), ground[inliers].mean(axis=0))
    rvec, _ = cv2.Rodrigues(rot)
    ok, rvec, tvec = cv2.solvePnP(obj, uv[inliers].astype(np.float64), camera.K, None, rvec,
                                  (-rot @ centre).reshape(3, 1), useExtrinsicGuess=True, flags=cv2.SOLVEPNP_ITERATIVE)
    if not ok:
        return None
    rot, _ = cv2.Rodrigues(rvec)
    centre = (-rot.T @ tvec).ravel()
    heading = heading_of(rot)
    tilt = axes_angle_deg(rot, imu_attitude(rot, row.roll_deg or 0.0, row.pitch_deg or 0.0))
    if tilt < config.pnp_min_tilt_deg or centre[2] <= 0 or implausible(centre[2], heading, row,
                                                                       int(inliers.sum()), config):
        return None
    proj, _ = cv2.projectPoints(obj, rvec, tvec, camera.K, None)
    px = float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - uv[inliers]) ** 2, axis=1))))
    return Fix(True, "", float(centre[0]), float(centre[1]), float(centre[2]), heading,
               inliers=int(inliers.sum()), residual_m=px * centre[2] / camera.fx, model="pnp",
               pose_matches=_pose_matches(uv, ground, inliers))


def compass_refusal(height_m: float, heading_deg: float, row: TelemetryRow, inliers: int,
                    config: LocateConfig = LocateConfig()) -> float:
    """How far `heading_deg` is from the compass where that alone makes a fit `implausible` (NaN otherwise)."""
    if row.heading_deg is None or config.heading_tolerance_deg is None \
            or implausible(height_m, heading_deg, replace(row, heading_deg=None), inliers, config):
        return math.nan
    off = angle_between_deg(heading_deg, row.heading_deg)
    return off if off > config.heading_tolerance_deg else math.nan


def implausible(height_m: float, heading_deg: float, row: TelemetryRow, inliers: int,
                config: LocateConfig = LocateConfig()) -> str:
    """Why a fit contradicts what needs no GPS (barometer, compass), or ''."""
    if inliers < config.min_inliers:
        return f"{inliers} consistent cars (< {config.min_inliers})"
    if row.alt_m and abs(height_m / row.alt_m - 1.0) > config.scale_tolerance:
        return f"height {height_m:.0f} m disagrees with the barometer's {row.alt_m:.0f} m"
    if not 5.0 < height_m < 2000.0:
        return f"implausible height {height_m:.0f} m"
    if config.heading_tolerance_deg is not None and row.heading_deg is not None:
        off = angle_between_deg(heading_deg, row.heading_deg)
        if off > config.heading_tolerance_deg:
            return f"heading {heading_deg:.0f}° disagrees with the compass's {row.heading_deg:.0f}°"
    return ""
