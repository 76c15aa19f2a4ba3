"""kr-locate, key-region mode: one frame's cars → where the camera is (paper, section 3.3).

    detect → encode → k-NN re-identify → robust pose → `Fix`

1. Each detected car is cut out as the dictionary's encoder expects it (ground resolution
   from the barometric height) and described by that same encoder.
2. Its `k` nearest dictionary descriptors vote: the probability of an identity is the share
   of the k that belong to it (scikit-learn's k-NN rule); matches at or over
   `prob_threshold` are kept, one detection per identity (the most probable).
3. Geometry. The IMU's roll and pitch rectify the image (VNS report: 2° of tilt at 300 ft is
   3 m): each box centre becomes the level-camera ray's ground offset per metre of height,
   rotated by the unknown heading. Ground = C + h·R(ψ)·p is then a similarity whose
   translation C is the point straight below the camera, its scale h the height and its
   rotation ψ the heading: RANSAC fits it from 2 matches up. With `pnp_min_inliers` or more
   inliers the full camera pose is solved (PnP on the ground plane with the intrinsics),
   which also finds a camera tilt nobody logged; it is kept when it explains the matches.
4. Priors that need no GPS: the barometric height bounds the similarity's scale and the
   compass its rotation; once the filter is locked, only identities near its prediction are
   searched. Telemetry lat/lon and truth never reach this module.

The result is a `Fix`: ground position, heading, matches, inliers, residual, a lock strength
and the 1-sigma that the Kalman filter (`filtering.py`) takes as measurement noise.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass

import cv2
import numpy as np
from tqdm import tqdm

from .camera import Intrinsics, Pose, rotation_enu_from_camera
from .detection.sliced import Detection
from .dictionary import IdentityDictionary
from .encoders import OmniModeler
from .errors import InputError
from .filtering import FilterConfig, Measurement, TrackFilter
from .flight import Flight, TelemetryRow, frame_name
from .geo import ReferenceMap
from .registration import MapIndex, Registrar, RegistrarConfig, Tracker, camera_position
from .tracks import TrackPoint


@dataclass(frozen=True)
class LocateConfig:
    """Every knob of the key-region fix, with why.

    `prob_threshold` 0.6: three of five neighbours must agree (Table 2 of the benchmark sweeps it).
    `ransac_threshold_m` 1.0: identity centres are good to ~0.2 m and box centres to ~1 px
    (0.1 m at 300 ft), but a car's roof sits 1.5 m above the ground plane it is mapped on.
    `max_queries` 32: the highest-scoring cars of a frame are enough for a pose, and encoding
    is the expensive stage. `scale_tolerance` 0.25: the similarity's height against the
    barometer's. `heading_tolerance_deg` 30: a compass is off by a few degrees, a wrong
    fit by anything. `search_margin_m` 15: once locked, identities within the predicted
    footprint plus this (and 3 sigma) are searched.
    """

    k: int = 5
    prob_threshold: float = 0.6
    max_queries: int = 32
    min_inliers: int = 3
    ransac_threshold_m: float = 1.0
    ransac_iterations: int = 2000
    pnp_min_inliers: int = 8
    scale_tolerance: float = 0.25
    heading_tolerance_deg: float | None = 30.0
    search_margin_m: float = 15.0
    sigma_floor_m: float = 0.5
    seed: int = 0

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


@dataclass(frozen=True)
class Match:
    """A detection re-identified as a dictionary identity."""

    detection: int
    identity: int
    probability: float
    image_uv: tuple[float, float]
    ground_en: tuple[float, float]


@dataclass(frozen=True)
class Fix:
    """One frame's camera ground position (local metres), or why there is none."""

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
    seconds: dict | None = None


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


class KeyRegionLocalizer:
    """Localizes frames against one identity dictionary, with the dictionary's own encoder."""

    def __init__(self, dictionary: IdentityDictionary, camera: Intrinsics, config: LocateConfig = LocateConfig(),
                 backbone_weights: str | None = None) -> None:
        self.dictionary, self.camera, self.config = dictionary, camera, config
        self.encoder = OmniModeler.from_state(dictionary.encoder, backbone_weights)
        self.frame = dictionary.local_frame()
        self.vectors, self.owners = dictionary.descriptors()
        if len(self.vectors) == 0:
            raise InputError("the dictionary has no encoded detections to match against")
        lat, lon = dictionary.centers_latlon().T
        self.centers = np.column_stack(self.frame.to_enu(lat, lon))
        self._rng = np.random.default_rng(config.seed)

    # -- re-identification -----------------------------------------------------------------

    def match(self, descriptors: np.ndarray, candidates: np.ndarray | None = None
              ) -> list[tuple[int, int, float]]:
        """(query, identity, probability) of the most probable identity of each query over the
        threshold; one query per identity. `candidates` restricts the search to some identities."""
        vectors, owners = self.vectors, self.owners
        if candidates is not None:
            keep = np.isin(owners, candidates)
            vectors, owners = vectors[keep], owners[keep]
        if len(vectors) == 0:
            return []
        k = min(self.config.k, len(vectors))
        sim = descriptors @ vectors.T
        nearest = np.argpartition(-sim, k - 1, axis=1)[:, :k]
        best: dict[int, tuple[int, float, float]] = {}
        for q, row in enumerate(nearest):
            ids, votes = np.unique(owners[row], return_counts=True)
            top = int(np.argmax(votes))  # ties: the lower identity index, deterministically
            prob = votes[top] / k
            ident = int(ids[top])
            score = (prob, float(sim[q, row].max()))
            if prob >= self.config.prob_threshold and (ident not in best or score > best[ident][1:]):
                best[ident] = (q, *score)
        return sorted((q, ident, p) for ident, (q, p, _) in best.items())

    def _candidates(self, near_en: tuple[float, float] | None, sigma_m: float, height_m: float | None
                    ) -> np.ndarray | None:
        if near_en is None:
            return None
        h = height_m or float(self.dictionary.source.get("altitude_m") or 100.0)
        footprint = h * math.hypot(self.camera.width / self.camera.fx, self.camera.height / self.camera.fy) / 2
        radius = footprint + 3 * sigma_m + self.config.search_margin_m
        return np.flatnonzero(np.linalg.norm(self.centers - np.asarray(near_en), axis=1) <= radius)

    # -- the fix ---------------------------------------------------------------------------

    def locate(self, image: np.ndarray, detections: Sequence[Detection], row: TelemetryRow,
               near_en: tuple[float, float] | None = None, near_sigma_m: float = 0.0) -> Fix:
        """The camera's ground position in this frame. `row` gives only height and attitude
        (baro, IMU, compass); `near_en` is the filter's own prediction, never GPS."""
        cfg, times = self.config, {}
        start = time.perf_counter()
        dets = sorted(detections, key=lambda d: -d.score)[: cfg.max_queries]
        if len(dets) < cfg.min_inliers:
            return Fix(False, f"{len(dets)} cars in view", detections=len(detections))
        gsd = row.alt_m / self.camera.fx if row.alt_m and row.alt_m > 0 else None
        crops = [self.encoder.prepare(image, d.bbox, gsd) for d in dets]
        descriptors = self.encoder.transform(crops)
        times["encode"] = time.perf_counter() - start
        start = time.perf_counter()
        matched = self.match(descriptors, self._candidates(near_en, near_sigma_m, row.alt_m))
        matches = [Match(q, i, p, dets[q].center, tuple(self.centers[i])) for q, i, p in matched]
        times["match"] = time.perf_counter() - start
        start = time.perf_counter()
        fix = self._pose(matches, row, len(detections))
        times["pose"] = time.perf_counter() - start
        return Fix(**{**fix.__dict__, "seconds": times})

    def _pose(self, matches: list[Match], row: TelemetryRow, n_detections: int) -> Fix:
        cfg = self.config
        base = {"detections": n_detections, "matches": len(matches)}
        if len(matches) < max(2, cfg.min_inliers):
            return Fix(False, f"{len(matches)} re-identified cars", **base)
        uv = np.array([m.image_uv for m in matches])
        ground = np.array([m.ground_en for m in matches])
        offsets = rectified_offsets(self.camera, uv, row.roll_deg or 0.0, row.pitch_deg or 0.0)
        cv2.setRNGSeed(cfg.seed)
        model, mask = cv2.estimateAffinePartial2D(offsets, ground, method=cv2.RANSAC,
                                                  ransacReprojThreshold=cfg.ransac_threshold_m,
                                                  maxIters=cfg.ransac_iterations, confidence=0.999)
        if model is None:
            return Fix(False, "no consistent geometry", **base)
        inliers = mask.ravel().astype(bool)
        scale = math.hypot(model[0, 0], model[1, 0])
        heading = (-math.degrees(math.atan2(model[1, 0], model[0, 0]))) % 360.0
        problem = self._implausible(scale, heading, row, int(inliers.sum()))
        if problem:
            return Fix(False, problem, inliers=int(inliers.sum()), **base)
        e, n = float(model[0, 2]), float(model[1, 2])
        pred = offsets[inliers] @ model[:, :2].T + model[:, 2]
        residual = float(np.sqrt(np.mean(np.sum((pred - ground[inliers]) ** 2, axis=1))))
        fix_model = "similarity"
        if inliers.sum() >= cfg.pnp_min_inliers:
            pnp = self._pnp(uv[inliers], ground[inliers], e, n, scale, heading, row)
            if pnp is not None and pnp[3] <= residual * 1.5 + 0.1:
                e, n, scale, residual, fix_model = *pnp, "pnp"
        k = int(inliers.sum())
        sigma = math.hypot(cfg.sigma_floor_m, residual) * math.sqrt(2.0 / k)
        return Fix(True, "", e, n, scale, heading, inliers=k, residual_m=residual, model=fix_model,
                   strength=round(k / (k + 3.0) * math.exp(-residual / (2 * cfg.ransac_threshold_m)), 4),
                   sigma_m=sigma, **base)

    def _implausible(self, scale: float, heading: float, row: TelemetryRow, inliers: int) -> str:
        cfg = self.config
        if inliers < cfg.min_inliers:
            return f"{inliers} consistent cars (< {cfg.min_inliers})"
        if row.alt_m and abs(scale / row.alt_m - 1.0) > cfg.scale_tolerance:
            return f"height {scale:.0f} m disagrees with the barometer's {row.alt_m:.0f} m"
        if not 5.0 < scale < 2000.0:
            return f"implausible height {scale:.0f} m"
        if cfg.heading_tolerance_deg is not None and row.heading_deg is not None:
            off = abs((heading - row.heading_deg + 180.0) % 360.0 - 180.0)
            if off > cfg.heading_tolerance_deg:
                return f"heading {heading:.0f}° disagrees with the compass's {row.heading_deg:.0f}°"
        return ""

    def _pnp(self, uv: np.ndarray, ground: np.ndarray, e: float, n: float, height: float, heading: float,
             row: TelemetryRow) -> tuple[float, float, float, float] | None:
        """Full pose on the ground plane from the similarity's start: (e, n, height, residual m)."""
        pose = Pose(e, n, height, heading, row.roll_deg or 0.0, row.pitch_deg or 0.0)
        r_ce = rotation_enu_from_camera(pose).T
        rvec, _ = cv2.Rodrigues(r_ce)
        tvec = -r_ce @ pose.position
        obj = np.column_stack([ground, np.zeros(len(ground))])
        ok, rvec, tvec = cv2.solvePnP(obj, uv.astype(np.float64), self.camera.K, None, rvec, tvec.reshape(3, 1),
                                      useExtrinsicGuess=True, flags=cv2.SOLVEPNP_ITERATIVE)
        if not ok:
            return None
        rot, _ = cv2.Rodrigues(rvec)
        centre = (-rot.T @ tvec).ravel()
        if centre[2] <= 0:
            return None
        # residual on the ground: reprojection error scaled by the ground resolution
        proj, _ = cv2.projectPoints(obj, rvec, tvec, self.camera.K, None)
        px = float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - uv) ** 2, axis=1))))
        return float(centre[0]), float(centre[1]), float(centre[2]), px * centre[2] / self.camera.fx


class KeypointLocalizer:
    """kr-locate's keypoint mode: each frame registered to the reference map (`registration.py`,
    the engine kr-map's keypoint georeferencing uses), the camera position from the homography."""

    needs_detections = False

    def __init__(self, ref_map: ReferenceMap, index: MapIndex, camera: Intrinsics,
                 config: RegistrarConfig | None = None) -> None:
        self.ref_map, self.camera, self.frame = ref_map, camera, ref_map.frame
        self.tracker = Tracker(Registrar(index, config=config))

    def locate(self, image: np.ndarray, detections: Sequence[Detection], row: TelemetryRow,
               near_en: tuple[float, float] | None = None, near_sigma_m: float = 0.0) -> Fix:
        start = time.perf_counter()
        gsd = row.alt_m / self.camera.fx if row.alt_m and row.alt_m > 0 else None
        reg = self.tracker(image, gsd)
        seconds = {"register": time.perf_counter() - start}
        if not reg.ok:
            return Fix(False, reg.reason, matches=reg.matches, inliers=reg.inliers, seconds=seconds)
        cam = camera_position(reg, self.camera, self.ref_map)
        e, n = self.ref_map.pixel_to_enu(cam.u, cam.v)
        residual = reg.reprojection_rmse_px * self.ref_map.gsd_m
        k = reg.inliers
        return Fix(True, "", float(e), float(n), cam.height_m, reg.rotation_deg % 360.0, matches=reg.matches,
                   inliers=k, residual_m=residual, model=reg.model, strength=round(k / (k + 30.0), 4),
                   sigma_m=math.hypot(0.5, residual) * math.sqrt(30.0 / k), seconds=seconds)


@dataclass(frozen=True)
class FrameResult:
    """What one frame produced: the raw fix and the filtered track point."""

    fix: Fix
    point: TrackPoint


def locate_flight(flight: Flight, localizer: KeyRegionLocalizer | KeypointLocalizer,
                  detections: Callable[[str, np.ndarray | None], list[Detection]] | None = None,
                  filter_config: FilterConfig | None = None, init_en: tuple[float, float] | None = None,
                  init_sigma_m: float = 50.0, progress: bool = True) -> Iterator[FrameResult]:
    """Localize every frame in order and filter the fixes; yields as it goes (for MAVLink).

    The filter's time step is the logged frame time. Only height and attitude are read from
    the telemetry; its lat/lon and the flight's truth never reach the estimate. `init_en`, a
    rough start position the user gives (`--init`), narrows the search until the first lock.
    """
    track = TrackFilter(filter_config)
    bar = tqdm(flight.telemetry, desc="kr-locate", unit="frame", disable=not progress)
    locked, status = 0, "nofix"
    for row in bar:
        image = flight.read_frame(row.frame)
        start = time.perf_counter()
        dets = detections(frame_name(row.frame), image) if detections is not None else []
        detect_s = time.perf_counter() - start
        near = track.predict(row.time_s) if status in ("lock", "coast") else None
        if near is not None:
            fix = localizer.locate(image, dets, row, tuple(near[0]), math.sqrt(np.trace(near[1]) / 2))
        elif init_en is not None and locked == 0:
            fix = localizer.locate(image, dets, row, init_en, init_sigma_m)
        else:
            fix = localizer.locate(image, dets, row)
        start = time.perf_counter()
        measurement = Measurement(fix.e, fix.n, fix.sigma_m, fix.heading_deg) if fix.ok else None
        state = track.step(row.time_s, measurement)
        seconds = {"detect": detect_s, **(fix.seconds or {}), "filter": time.perf_counter() - start}
        point = state.to_track_point(row.frame, localizer.frame, alt_m=row.alt_m if row.alt_m else
                                     (fix.height_m if fix.ok else None), matches=fix.matches, inliers=fix.inliers)
        status = point.status
        locked += status == "lock"
        bar.set_postfix(locked=locked)
        yield FrameResult(Fix(**{**fix.__dict__, "seconds": seconds}), point)


def stage_seconds(fixes: Sequence[Fix]) -> dict[str, float]:
    """Median seconds per frame of each stage (detect, encode, match, pose, register, filter)."""
    stages: dict[str, list[float]] = {}
    for fix in fixes:
        for name, value in (fix.seconds or {}).items():
            stages.setdefault(name, []).append(value)
    return {name: round(float(np.median(v)), 4) for name, v in stages.items()}
