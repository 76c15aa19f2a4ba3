"""Frame → reference-map registration, the stage shared by kr-map and kr-locate.

Coarse to fine, as in the VNS report (sections 4.2-4.3), behind one `Registrar` protocol:
- `IndexRegistrar` (keypoint engines: SIFT, XFeat, LightGlue): the frame is resized to the map's ground
  scale (features only match at compatible scales), then matched against every sector of the
  map's `MapIndex` at a cold start, or only against the window around a prior when tracking,
  so tracking cost does not grow with the map;
- `WindowRegistrar` (pair engines: LoFTR): the map is rendered around a prior into the
  frame's pixel grid and matched with it as an image pair; it cannot cold-start;
- either way `HomographyFitter` fits a RANSAC homography whose projected frame quadrilateral
  must look like a camera footprint (`fitting.py`); a frame that fails comes back `ok=False`
  with the reason, never a guess.

`make_registrar` picks the registrar by engine name; `Tracker` follows one flight with it.
Pixels are (u, v) = (column, row), pixel (0, 0) centred at (0.5, 0.5), in frames and maps alike.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Protocol

import cv2
import numpy as np

from .camera import Intrinsics, apply_homography, axes_angle_deg, imu_attitude, pose_from_ground_homography
from .errors import InputError
from .fitting import Expected, HomographyFitter, Registration, better, frame_center, frame_to_map_points
from .geo import ReferenceMap, angle_between_deg, turned
from .mapindex import MapIndex, MapWindow, index_engines
from .matchers import MATCHERS, PAIR_MATCHERS, Features, Matcher, PairMatcher, make_matcher, turn_image
from .robust import METHODS

COLD_START_HELP = ("a dense matcher has no map index to search from no prior: pass --init LAT,LON (a rough "
                   "start), or start the flight with an indexed engine (sift, xfeat, lightglue) and hand over its fix")


# --------------------------------------------------------------------------------------------
# configuration (all knobs of this stage, in one place)


@dataclass(frozen=True)
class RegistrarConfig:
    """Search, robust fit and sanity limits of a `Registrar`.

    Frame scale: with the frame's ground sampling distance known the frame is resized to the
    map's; otherwise every scale of `scale_pyramid` (map px per frame px) is tried. Sanity
    limits describe a near-nadir footprint: the measured scale must be within
    `scale_tolerance` of the expected one, the quadrilateral convex and unmirrored, its aspect
    within `max_aspect_change` of the frame's and its corners within `max_corner_deviation_deg`
    of square. Inliers must also span `min_coverage` of the frame (convex hull area): matches
    bunched on one repeated structure (a parking lot like another) are how wrong cold-start
    locks looked on the benchmark (at most 12 % coverage; all true ones but one over 19 %). Tracking tests
    one hypothesis, next to the last fix, not the best of a whole map's sectors, so it asks
    only `min_track_coverage` (true tracked frames went down to 8 %). With these checks
    `min_inliers` = 12 recovered 200 ft frames that 15 lost, at the same accuracy.

    Model: a homography (8 DOF) needs many inliers to pin its perspective terms; where the
    other day's map leaves only a few true matches (parkland with other shadows) it fails
    while a similarity (4 DOF: scale, rotation, shift - right for a near-nadir camera) still
    finds the answer from `min_similarity_inliers`; it is then returned with
    `model="similarity"` (0 turns this fallback off).

    Search: a cold start tiles the map with square sectors of half-side `sector_factor` x the
    footprint's half-diagonal, overlapping so that every footprint lies wholly inside one;
    where none of those sectors gives a fix, the map is searched once more in sectors of
    `fine_sector_factor` (None: not), smaller and more of them, so fewer look-alike map features
    compete with the true ones in each window: on brighton-beach, whose line 1 is 3/4 tree crowns,
    2 of its 6 frames locked at 2.0 and all 6 at 1.5. The simulator's frames, locked at the first
    search, are unchanged; a frame the compass refused is not searched again (it would fit turned
    again); a search at 1.5 costs 3-4x one at 2.0, so it is not the first. The second search tests
    many more windows, so it takes a homography only (no similarity fallback: at a cold start
    without a scale it locked a satellite pair 400 px off on 9 inliers), and only where the frame's
    ground resolution is known: without one the pyramid's scales already multiply the hypotheses.
    Tracking searches the prior's window grown by `track_margin_px` (about 22 m at 0.15 m/px,
    two frames of 10 m/s flight at 1 fps). `rotations_deg` re-extracts the frame turned by
    quarter turns; the default is no sweep: SIFT is rotation invariant, and an engine that is
    not (`Matcher.rotation_invariant` False) names the turns a frame is described at
    (`frame_rotations_deg`).

    Quality gate (`fitting.gate_problem`, every check of a registration in one place): besides
    the inlier count, coverage and footprint above, at least `min_inlier_ratio` of the matches
    must be inliers, their reprojection RMS at most `max_rmse_px` (at level 0), the local affine
    part's singular values within x`max_anisotropy` of each other, and, where the telemetry has
    a compass heading, the frame's rotation within `max_heading_error_deg` of it (None: unchecked).
    True registrations measured (SIFT, simulator 300 ft and ilkeston cross-line): inlier ratio
    down to 8 % (1 % for an XFeat cold start, whose mutual nearest neighbours are not
    ratio-tested: 24 of 2 449 on the simulator's 300 ft flight; the limit, 0.5 %, is below the
    weakest engine's), RMS up to 1.8 px, singular values within x1.05, rotation within 13 deg of
    the compass. The two that came out x1.14 and x1.17 (a 25-30 deg tilt no airframe here flies)
    were fits whose perspective terms were unpinned (14 and 38 inliers on 6-17 % of the frame),
    their decomposed camera 37 m and 10 m off: x1.1 refuses them. Where the intrinsics are known
    (`pose_problem`), the camera decomposed from the fit must also be within `max_tilt_deg` of the
    IMU's tilt (of nadir without one): true fixes came out within 1.2 deg on the simulator and
    within 18 deg on ilkeston (its gimbal attitude unrecorded, its focal length 9 % off), a fit on
    7 % of a frame at 21 deg and 48 m off.

    Tracking cost: an engine whose descriptions survive a change of scale (`Matcher.scale_invariant`:
    SIFT) describes a tracked frame at no more than `track_max_mpx` megapixels, matched against the
    map's own level (None: at the map's resolution). On the simulator's 300 ft flight (853x480 at
    the map's 0.15 m/px) 0.1 Mpx cut a tracked SIFT registration from 196 to 89 ms, 0.97 of the
    frames locked against 0.95, the mean error 0.90 m against 0.87 m; at 200 ft (569x320) 120 -> 64
    ms, the median error 0.35 -> 0.52 m. On ilkeston's real cross-line check the lock rate stayed
    79 %, the median and p90 errors fell, and 3 of 15 locks against 1 came out past 10 m, on a line
    whose every fix is ~9 m off (docs/BENCHMARKS.md). Cold starts, and kr-map's georeferencing
    (`georeference.MAPPING_REGISTRAR`), stay at the map's resolution. An engine whose matching cost
    grows with the product of the features (`Matcher.track_caps`: LightGlue) caps a tracked frame's
    features and spends its map cap on the strongest features inside the last footprint grown by
    the margin (its quadrilateral, not the window's bounding box).

    Scales: a tracked frame is resized by the scale its last fix measured (on ilkeston 15 % off
    the barometer's: a height above take-off, a focal length from the 35 mm equivalent); without
    a fix, the barometer's ground resolution x each of `gsd_factors` is tried (e.g. (1, 0.8, 1.25))
    and the best by inliers kept. The footprint is gated against the barometer's scale either way.

    Re-acquisition (`Tracker`): a frame lost around the last fix is searched again in windows
    grown by `track_margin_px` x each of `reacquire_factors` in turn, then, if `recover_cold`, by a
    cold start over the whole map index.

    Attitude (`imu_tilt_deg`, off by default): where the tilt decomposed from a fit is within this
    of the IMU's, the camera is placed by the IMU's roll and pitch (and the fit's heading) under
    the ground point the frame's centre sees (`camera_position`). A homography's perspective terms
    are its least certain part: on the simulator's 300 ft flight (IMU σ 0.2°) LightGlue's decomposed
    tilt strays ~0.4° and its fixes 0.84 m (median), against 0.38 m placed by the IMU at 3°; SIFT's
    strays less than the IMU's, and placed by it went 0.22 -> 0.35 m. So: for a learned engine and an
    IMU that logs the camera's attitude (a gimbal's, not a body's with an unlogged mount).
    """

    scale_pyramid: tuple[float, ...] = (1.0, 0.5, 0.25)
    rotations_deg: tuple[int, ...] = (0,)
    sector_factor: float = 2.0
    fine_sector_factor: float | None = 1.5
    track_margin_px: float = 150.0
    max_upsample: float = 1.25
    ransac: str = "magsac"
    ransac_threshold_px: float = 3.0
    ransac_confidence: float = 0.999
    ransac_max_iters: int = 10000
    seed: int = 0
    min_inliers: int = 12
    min_similarity_inliers: int = 8
    min_coverage: float = 0.15
    min_track_coverage: float = 0.05
    scale_tolerance: float = 1.5
    max_aspect_change: float = 1.3
    max_corner_deviation_deg: float = 25.0
    min_inlier_ratio: float = 0.005
    max_rmse_px: float = 2.5
    max_anisotropy: float = 1.1
    max_heading_error_deg: float | None = 30.0
    max_tilt_deg: float | None = 20.0
    track_max_mpx: float | None = 0.1
    gsd_factors: tuple[float, ...] = (1.0,)
    reacquire_factors: tuple[float, ...] = (2.0, 4.0)
    recover_cold: bool = True
    imu_tilt_deg: float | None = None

    def __post_init__(self) -> None:
        if self.ransac not in METHODS:
            raise InputError(f"unknown RANSAC {self.ransac!r}; choose one of {', '.join(METHODS)}")
        if any(r % 90 for r in self.rotations_deg) or not self.rotations_deg:
            raise InputError(f"rotations_deg must be multiples of 90, got {self.rotations_deg}")
        if not self.scale_pyramid or min(self.scale_pyramid) <= 0:
            raise InputError(f"scale_pyramid must be positive scales, got {self.scale_pyramid}")
        if self.sector_factor <= 1.0 or (self.fine_sector_factor is not None and self.fine_sector_factor <= 1.0):
            raise InputError(f"sector_factor and fine_sector_factor must be > 1 (a sector must hold a footprint), got "
                             f"{self.sector_factor} and {self.fine_sector_factor}")
        if self.track_max_mpx is not None and not self.track_max_mpx > 0:
            raise InputError(f"track_max_mpx must be > 0 megapixels (None: the map's resolution), got "
                             f"{self.track_max_mpx}")
        if self.imu_tilt_deg is not None and not self.imu_tilt_deg > 0:
            raise InputError(f"imu_tilt_deg must be > 0 degrees (None: the fit's own tilt), got {self.imu_tilt_deg}")
        if not self.gsd_factors or min(self.gsd_factors) <= 0 or min(self.reacquire_factors, default=1.0) <= 0:
            raise InputError(f"gsd_factors and reacquire_factors must be positive, got {self.gsd_factors} and "
                             f"{self.reacquire_factors}")


# --------------------------------------------------------------------------------------------
# where the camera was


@dataclass(frozen=True)
class CameraFix:
    """Where the camera was, from a registration: the map pixel straight below it, its height
    above the ground and the tilt of its optical axis from straight down (the fit's); `by_imu`
    where the IMU's attitude placed it (`RegistrarConfig.imu_tilt_deg`)."""

    u: float
    v: float
    height_m: float
    tilt_deg: float
    by_imu: bool = False


def camera_position(reg: Registration, intrinsics: Intrinsics, ref_map: ReferenceMap,
                    imu: tuple[float, float] | None = None, within_deg: float | None = None) -> CameraFix:
    """Decompose the frame->map homography with the intrinsics (planar pose, Zhang 2000); with
    the IMU's (roll, pitch) `imu`, the camera is placed by that attitude instead where the fit's
    tilt is within `within_deg` of it (`RegistrarConfig.imu_tilt_deg`).

    Unlike the frame centre, the point below the camera does not move with attitude (at 300 ft
    a 1 deg tilt moves the centre 1.6 m). The perspective terms that carry the tilt are the
    least constrained part of a homography, so a fix whose `tilt_deg` or `height_m` is far
    from what the airframe and barometer say is unreliable; a similarity has no perspective
    terms and gives a nadir camera (the frame centre).
    """
    centre = frame_center(reg)
    e, n = ref_map.pixel_to_enu(centre[0] + np.array([0.0, 1.0, 0.0]), centre[1] + np.array([0.0, 0.0, 1.0]))
    jac = np.array([[e[1] - e[0], e[2] - e[0]], [n[1] - n[0], n[2] - n[0]]])
    # map pixel -> metres east/north of the centre's ground point (locally affine)
    to_local = np.vstack([np.column_stack([jac, -jac @ centre]), [0.0, 0.0, 1.0]])
    cam, rot = pose_from_ground_homography(intrinsics, np.linalg.inv(to_local @ reg.homography))
    tilt = math.degrees(math.acos(min(1.0, abs(rot[2, 2]))))  # optical axis vs the vertical
    attitude = imu_attitude(rot, *imu) if imu is not None and within_deg is not None else None
    by_imu = attitude is not None and axes_angle_deg(rot, attitude) <= within_deg
    if by_imu:
        w, h = reg.frame_size
        ray = attitude @ np.linalg.inv(intrinsics.K) @ np.array([w / 2.0, h / 2.0, 1.0])
        cam[:2] = -abs(cam[2]) * ray[:2] / -ray[2]   # from the ground the centre sees, back up its ray
    u, v = ref_map.enu_to_pixel(e[0] + cam[0], n[0] + cam[1])
    return CameraFix(float(u), float(v), float(abs(cam[2])), tilt, by_imu)


def imu_tilt_deg(roll_deg: float, pitch_deg: float) -> float:
    """The optical axis's angle from straight down of a camera at this roll and pitch."""
    return math.degrees(math.acos(math.cos(math.radians(roll_deg)) * math.cos(math.radians(pitch_deg))))


def pose_problem(fix: CameraFix, config: RegistrarConfig, roll_deg: float | None = None,
                 pitch_deg: float | None = None) -> str:
    """Why the camera decomposed from a registration is not one the airframe flies ('' if it is):
    its optical axis more than `max_tilt_deg` off the IMU's tilt (straight down without an IMU).
    The gate of a registration that needs the intrinsics; `gate_problem` holds the others."""
    if config.max_tilt_deg is None:
        return ""
    imu = imu_tilt_deg(roll_deg or 0.0, pitch_deg or 0.0)
    if abs(fix.tilt_deg - imu) > config.max_tilt_deg:
        return f"the fit puts the camera {fix.tilt_deg:.0f} deg off nadir, the IMU {imu:.0f} deg"
    return ""


# --------------------------------------------------------------------------------------------
# the registrars


class Registrar(Protocol):
    """What trackers and localizers use of a registrar, whatever its engine.

    `needs_prior`: it cannot cold-start (a pair engine has no index to search the whole map
    with), so without a prior it registers nothing and says why (`COLD_START_HELP`).
    """

    config: RegistrarConfig
    needs_prior: bool

    def register(self, frame_rgb: np.ndarray, prior: tuple[float, float] | Registration | None = None,
                 frame_gsd_m: float | None = None, *, heading_deg: float | None = None,
                 margin_px: float | None = None) -> Registration:
        """Register one frame: at a cold start without `prior`, else around it (a map pixel
        (u, v), or the previous frame's registration) with `margin_px` (default
        `config.track_margin_px`) for the motion since; `heading_deg` (a compass) gates the
        frame's rotation."""


def _checked_frame(frame_rgb: np.ndarray, frame_gsd_m: float | None) -> np.ndarray:
    frame = np.asarray(frame_rgb)
    if frame.ndim not in (2, 3) or frame.dtype != np.uint8 or min(frame.shape[:2]) < 16:
        raise InputError(f"expected a uint8 RGB or grey frame of at least 16x16, got {frame.dtype} {frame.shape}")
    if frame_gsd_m is not None and not frame_gsd_m > 0:
        raise InputError(f"frame_gsd_m must be > 0, got {frame_gsd_m}")
    return frame


@dataclass(frozen=True)
class _View:
    """The frame's features at one (scale, rotation), in original frame pixels."""

    features: Features
    scale: float  # expected map px per frame px
    level: int


class IndexRegistrar:
    """Registers frames to a `MapIndex` with one `Matcher` (the one the index was built with,
    unless another configuration of it is given)."""

    needs_prior = False

    def __init__(self, index: MapIndex, matcher: Matcher | None = None, config: RegistrarConfig | None = None) -> None:
        self.index = index
        self.matcher = index.matcher() if matcher is None else matcher
        index.check(matcher=self.matcher)
        self.config = config or RegistrarConfig()
        self.fitter = HomographyFitter(self.config)
        # the finer sectors' second search tests many more windows: a homography only, never the weaker similarity
        self.fine_fitter = HomographyFitter(replace(self.config, min_similarity_inliers=0))

    # -- frame side ---------------------------------------------------------------------------

    def _level_for(self, scale: float) -> tuple[int, float]:
        """Finest index level at which the frame needs at most `max_upsample`; the resize factor."""
        levels = range(self.index.n_levels)
        level = next((lv for lv in levels if scale / 2.0**lv <= self.config.max_upsample), levels[-1])
        return level, scale / 2.0**level

    def frame_turns(self, prior: tuple[float, float] | Registration | None) -> tuple[int, ...]:
        """Turns the frame is described at: none for a rotation-invariant engine; else the
        engine's sweep, or when tracking only its turn nearest the previous frame's heading
        (frames of one flight turn little between fixes; XFeat then extracts a quarter as much).
        Not narrowed by the compass at a cold start: on ilkeston that let XFeat lock a frame 25 m
        off (the other turns' descriptors, competing for each map feature, had kept it out)."""
        if self.matcher.rotation_invariant:
            return (0,)
        turns = self.matcher.frame_rotations_deg
        if isinstance(prior, Registration):
            return (min(turns, key=lambda t: angle_between_deg(t, prior.rotation_deg)),)
        return turns

    def _views(self, frame: np.ndarray, scales: list[float], turns: tuple[int, ...],
               max_mpx: float | None = None, max_features: int | None = None) -> list[_View]:
        """The frame's features at each scale (resized to the index level's resolution, or to
        `max_mpx` megapixels where that is fewer) and each turn, at most `max_features` a turn."""
        h, w = frame.shape[:2]
        views = []
        for scale in scales:
            level, f = self._level_for(scale)
            if max_mpx is not None and w * h * f * f > max_mpx * 1e6:
                f = math.sqrt(max_mpx * 1e6 / (w * h))
            size = (max(1, round(w * f)), max(1, round(h * f)))
            interp = cv2.INTER_AREA if f < 1 else cv2.INTER_LINEAR
            resized = cv2.resize(frame, size, interpolation=interp) if f != 1 else frame
            fx, fy = size[0] / w, size[1] / h
            for deg in self.config.rotations_deg:
                image, back = turn_image(resized, deg)
                feats = self.matcher.extract_turned(image, turns, max_features)
                uv = back(feats.keypoints) / np.array([fx, fy])
                views.append(_View(Features(uv, feats.descriptors, feats.scores, feats.turns + deg), scale, level))
        return views

    # -- map side -----------------------------------------------------------------------------

    def _footprint_radius(self, view: _View, frame_size: tuple[int, int]) -> float:
        return view.scale * math.hypot(*frame_size) / 2.0

    def _sector_centers(self, radius: float, footprint: float) -> list[tuple[float, float]]:
        step = 2.0 * (radius - footprint)
        nu = max(1, math.ceil(self.index.width / step))
        nv = max(1, math.ceil(self.index.height / step))
        return [((i + 0.5) * self.index.width / nu, (j + 0.5) * self.index.height / nv)
                for j in range(nv) for i in range(nu)]

    def _windows(self, footprint: float, prior: tuple[float, float] | Registration | None, margin: float,
                 sector_factor: float) -> list[tuple[tuple[float, float], float]]:
        """The (centre, radius) map windows a view of this footprint radius is searched in: every sector
        at a cold start, else the prior's footprint or the window around its pixel, grown by `margin`."""
        if prior is None:
            radius = sector_factor * footprint
            return [(c, radius) for c in self._sector_centers(radius, footprint)]
        if isinstance(prior, Registration):
            return [_footprint_window(prior, margin)]
        return [(prior, footprint + margin)]

    def _fit(self, view: _View, window: MapWindow, frame_size: tuple[int, int], mode: str,
             expected: Expected, fitter: HomographyFitter | None = None) -> Registration:
        """Match the view against the window's features, then fit (by `fitter`, default the registrar's)."""
        base = {"mode": mode, "frame_size": frame_size, "frame_features": len(view.features),
                "map_features": len(window.features), "level": view.level}
        if len(view.features) == 0:
            return Registration(False, "no features in the frame (blank or featureless)", **base)
        if len(window.features) == 0:
            return Registration(False, "no map features in the searched window", **base)
        pairs = self.matcher.match(view.features, window.features)
        return (fitter or self.fitter).fit(view.features.keypoints[pairs[:, 0]],
                                           window.features.keypoints[pairs[:, 1]], expected, base)

    # -- entry point --------------------------------------------------------------------------

    def register(self, frame_rgb: np.ndarray, prior: tuple[float, float] | Registration | None = None,
                 frame_gsd_m: float | None = None, *, heading_deg: float | None = None,
                 margin_px: float | None = None) -> Registration:
        """Register one frame.

        Without `prior` every sector of the map is searched (cold start). With a map pixel
        (u, v) only the window around it is, large enough for the footprint at any heading;
        with the previous frame's `Registration` the window is its footprint's bounding box
        (smaller: the heading is known), and the frame is resized by its measured scale.
        Without one, the frame GSD x each of `gsd_factors` is tried (the pyramid if unknown).
        Either way the window grows by `margin_px` (default `track_margin_px`) for the motion
        between frames. Every candidate passes the quality gate against the expected scale and
        `heading_deg`.
        """
        start = time.perf_counter()
        frame = _checked_frame(frame_rgb, frame_gsd_m)
        size = (frame.shape[1], frame.shape[0])
        cfg, mode = self.config, "cold" if prior is None else "track"
        margin = cfg.track_margin_px if margin_px is None else margin_px
        expected = None if frame_gsd_m is None else frame_gsd_m / self.index.gsd_m
        if isinstance(prior, Registration):
            # the last fix measured the scale: truer than a barometer that reads above take-off
            scales = [prior.scale]
            expected = prior.scale if expected is None else expected
        elif expected is not None:
            scales = [expected * f for f in cfg.gsd_factors]
        else:
            scales = list(cfg.scale_pyramid)
        tracked = isinstance(prior, Registration)
        budget = cfg.track_max_mpx if tracked and self.matcher.scale_invariant else None
        caps = self.matcher.track_caps if tracked else None
        views = self._views(frame, scales, self.frame_turns(prior), budget, caps[0] if caps else None)
        fine = prior is None and expected is not None and cfg.fine_sector_factor
        sectors = [(cfg.sector_factor, self.fitter)] + ([(cfg.fine_sector_factor, self.fine_fitter)] if fine else [])
        best: Registration | None = None
        for sector_factor, fitter in sectors:
            for view in views:
                gate = Expected(view.scale if expected is None else expected, heading_deg)
                footprint = self._footprint_radius(view, size)
                found = None
                for center, radius in self._windows(footprint, prior, margin, sector_factor):
                    window = self.index.window(center, radius, view.level)
                    if caps:
                        window = window.strongest(caps[1], _in_view(window.features.keypoints, prior, margin))
                    found = better(found, self._fit(view, window, size, mode, gate, fitter))
                if prior is None and found.ok:
                    # a sector only had to contain the footprint: re-match on the tracking window
                    window = self.index.window(frame_center(found), footprint + cfg.track_margin_px, view.level)
                    found = better(found, self._fit(view, window, size, mode, gate, fitter))
                best = better(best, found)
            if best.ok or not math.isnan(best.compass_off_deg):
                break  # finer sectors are for a cold start that found nothing (a fit the compass refused, they would find again)
        return replace(best, seconds=time.perf_counter() - start)


def _in_view(uv: np.ndarray, reg: Registration, margin_px: float) -> np.ndarray:
    """Which map pixels (N, 2) a registered frame grown by `margin_px` map pixels sees: its
    footprint's quadrilateral, not the bounding box (a frame flown diagonally fills half of that)."""
    w, h = reg.frame_size
    m = margin_px / reg.scale
    frame_uv = apply_homography(np.linalg.inv(reg.homography), uv).reshape(-1, 2)
    return (frame_uv[:, 0] >= -m) & (frame_uv[:, 0] <= w + m) & (frame_uv[:, 1] >= -m) & (frame_uv[:, 1] <= h + m)


def _footprint_window(reg: Registration, margin_px: float) -> tuple[np.ndarray, np.ndarray]:
    """Centre and half-sides of the bounding box of a registered frame's footprint, grown by
    `margin_px`."""
    if not reg.ok:
        raise ValueError(f"a prior registration must be ok, got one that failed ({reg.reason})")
    w, h = reg.frame_size
    quad = frame_to_map_points(reg, np.array([[0.0, 0.0], [w, 0.0], [w, h], [0.0, h]]))
    lo, hi = quad.min(axis=0), quad.max(axis=0)
    return (lo + hi) / 2.0, (hi - lo) / 2.0 + margin_px


class WindowRegistrar:
    """Registers frames with a detector-free `PairMatcher` (LoFTR) against map windows.

    There is no index: the map is rendered around a prior into the frame's own pixel grid
    (its ground scale, and its heading where the prior knows it), grown by `track_margin_px`
    map pixels on every side, and the two images are matched as a pair. The VNS report's
    findings are built in: compatible ground scales (the map is resampled to the frame's) and
    raw grey input (the engine's own `Preprocess`). A previous `Registration` gives one
    window, through its homography; a map pixel (u, v) gives one north-up-relative window per
    turn of the engine's `frame_rotations_deg` and needs the frame's ground resolution. A cold
    start without a prior is refused with `COLD_START_HELP`: sweeping a 500 m map at 0.15 m/px
    would take ~36 windows x 4 turns, about 10 min per frame for LoFTR on 2 cores.
    """

    needs_prior = True

    def __init__(self, ref_map: ReferenceMap, matcher: PairMatcher, config: RegistrarConfig | None = None) -> None:
        self.ref_map, self.matcher = ref_map, matcher
        self.config = config or RegistrarConfig()
        self.fitter = HomographyFitter(self.config)

    def _hypotheses(self, prior: tuple[float, float] | Registration, size: tuple[int, int],
                    frame_gsd_m: float | None) -> tuple[list[np.ndarray], float] | str:
        """Frame px -> map px homographies to render windows with, and the expected scale; or why none."""
        if isinstance(prior, Registration):
            if not prior.ok:
                raise ValueError(f"a prior registration must be ok, got one that failed ({prior.reason})")
            return [prior.homography], prior.scale
        if frame_gsd_m is None:
            return "a position prior needs the frame's ground resolution (the barometric height)"
        scale = frame_gsd_m / self.ref_map.gsd_m
        w, h = size
        centre = np.array([[1.0, 0, -w / 2], [0, 1, -h / 2], [0, 0, 1]])
        hyps = []
        for deg in (0,) if self.matcher.rotation_invariant else self.matcher.frame_rotations_deg:
            c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
            hyps.append(np.array([[scale * c, -scale * s, prior[0]], [scale * s, scale * c, prior[1]], [0, 0, 1]])
                        @ centre)
        return hyps, scale

    def _window(self, hom: np.ndarray, size: tuple[int, int], margin: float) -> tuple[np.ndarray, np.ndarray]:
        """The map seen through `hom` over the frame grown by `margin` frame px, and the window
        px -> map px homography."""
        w, h = size
        to_map = hom @ np.array([[1.0, 0, -margin], [0, 1, -margin], [0, 0, 1]])
        out = (round(w + 2 * margin), round(h + 2 * margin))
        quad = apply_homography(to_map, np.array([[0.0, 0], [out[0], 0], [out[0], out[1]], [0, out[1]]]))
        u0, v0 = (max(0, math.floor(x)) for x in quad.min(axis=0))
        patch = self.ref_map.read_window(u0, v0, *quad.max(axis=0))
        if patch.size == 0:
            return np.zeros((out[1], out[0], 3), np.uint8), to_map
        # window px -> patch px, for OpenCV's integer pixel centres
        half = np.array([[1.0, 0, 0.5], [0, 1, 0.5], [0, 0, 1]])
        to_patch = np.linalg.inv(half) @ np.array([[1.0, 0, -u0], [0, 1, -v0], [0, 0, 1]]) @ to_map @ half
        window = cv2.warpPerspective(patch, to_patch, out, flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
        return window, to_map

    def register(self, frame_rgb: np.ndarray, prior: tuple[float, float] | Registration | None = None,
                 frame_gsd_m: float | None = None, *, heading_deg: float | None = None,
                 margin_px: float | None = None) -> Registration:
        """Register one frame in the window(s) around `prior` (see the class docstring), grown by
        `margin_px` map px (default `track_margin_px`)."""
        start = time.perf_counter()
        frame = _checked_frame(frame_rgb, frame_gsd_m)
        size = (frame.shape[1], frame.shape[0])
        base = {"mode": "cold" if prior is None else "track", "frame_size": size}
        found = COLD_START_HELP if prior is None else self._hypotheses(prior, size, frame_gsd_m)
        if isinstance(found, str):
            return Registration(False, found, seconds=time.perf_counter() - start, **base)
        hyps, scale = found
        margin = self.config.track_margin_px if margin_px is None else margin_px
        best: Registration | None = None
        for hom in hyps:
            window, to_map = self._window(hom, size, margin / scale)
            kp_frame, kp_window, _ = self.matcher.match_pair(frame, window)
            reg = self.fitter.fit(kp_frame, apply_homography(to_map, kp_window).reshape(-1, 2),
                                  Expected(scale, heading_deg),
                                  {**base, "frame_features": len(kp_frame), "map_features": len(kp_window),
                                   "level": 0})
            best = better(best, reg)
        return replace(best, seconds=time.perf_counter() - start)


# --------------------------------------------------------------------------------------------
# tracking and the factory


class Tracker:
    """Registers successive frames of one flight: each frame is searched around the last
    registered one, or around `hint` (a map pixel: `--init`, the filter's prediction) before
    the first. A frame lost there is re-acquired step by step (VNS: tracking, then a wider
    search, then the whole map): in windows grown by each of `reacquire_factors`, then by a
    cold start when `recover_cold` is set and the registrar can cold-start at all. Only a
    registration that passed the quality gate becomes the next frame's prior; at a turn its
    rotation is turned by the compass's change since (`geo.turned`), so an engine that describes
    a tracked frame at one quarter turn only picks the right one."""

    def __init__(self, registrar: Registrar) -> None:
        self.registrar = registrar
        self.prior: Registration | None = None
        self.compass: float | None = None   # the heading logged with the frame `prior` was made from

    def __call__(self, frame: np.ndarray, frame_gsd_m: float | None = None,
                 hint: tuple[float, float] | None = None, heading_deg: float | None = None) -> Registration:
        cfg, near = self.registrar.config, self.prior if self.prior is not None else hint
        if isinstance(near, Registration):
            near = replace(near, rotation_deg=turned(near.rotation_deg, self.compass, heading_deg))
        reg = self.registrar.register(frame, near, frame_gsd_m, heading_deg=heading_deg)
        seconds = reg.seconds
        if near is not None:
            retries = [(near, cfg.track_margin_px * f) for f in cfg.reacquire_factors]
            if cfg.recover_cold and not self.registrar.needs_prior:
                retries.append((None, None))
            for prior, margin in retries:
                if reg.ok:
                    break
                retry = self.registrar.register(frame, prior, frame_gsd_m, heading_deg=heading_deg, margin_px=margin)
                seconds += retry.seconds
                reg = retry if retry.ok else reg
        reg = replace(reg, seconds=seconds)
        if reg.ok:
            self.prior, self.compass = reg, heading_deg
        return reg


def registrar_engines(indexed_only: bool = False) -> tuple[str, ...]:
    """The engine names `make_registrar` knows, sorted: keypoint engines (registering through a
    map index; all that `indexed_only` gives) and pair engines."""
    return index_engines() if indexed_only else tuple(sorted(MATCHERS | PAIR_MATCHERS))


def make_registrar(engine: str, ref_map: ReferenceMap, *, index: str | Path | MapIndex | None = None,
                   options: dict | None = None, config: RegistrarConfig | None = None,
                   progress: bool = False) -> Registrar:
    """The registrar of `engine` (a name of `registrar_engines()`) on `ref_map`, the engine built
    from its flat `options` (e.g. {"weights": "x.ckpt"}).

    A keypoint engine registers through a map index: the `MapIndex` given (checked against
    the map; matched with the engine it was built with unless `options` are given), or the one
    saved at the path `index`, built and saved there when it is missing (kept in memory when
    `index` is None). A pair engine matches map windows and uses no index (`index` is ignored);
    its registrar `needs_prior`.
    """
    if engine in PAIR_MATCHERS:
        return WindowRegistrar(ref_map, make_matcher(engine, **(options or {})), config)
    if engine not in MATCHERS:
        raise InputError(f"unknown engine {engine!r}; choose one of {', '.join(registrar_engines())}")
    if not isinstance(index, MapIndex):
        matcher = make_matcher(engine, **(options or {}))
        return IndexRegistrar(MapIndex.open_or_build(ref_map, index, matcher, progress=progress), matcher, config)
    if index.engine != engine:
        raise InputError(f"the given map index was built with {index.engine}, not {engine}; pass its engine or "
                         "rebuild it")
    index.check(ref_map, source="the given map index")
    return IndexRegistrar(index, None if options is None else make_matcher(engine, **options), config)


__all__ = ["COLD_START_HELP", "CameraFix", "HomographyFitter", "IndexRegistrar", "Registrar", "RegistrarConfig",
           "Registration", "Tracker", "WindowRegistrar", "camera_position", "frame_center", "frame_to_map_points",
           "make_registrar", "pose_problem", "registrar_engines"]
