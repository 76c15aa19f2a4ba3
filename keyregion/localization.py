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
   inliers the full camera pose is also solved (PnP on the ground plane with the
   intrinsics). It is used only when it finds the camera tilted `pnp_min_tilt_deg` or more
   from what the IMU says (a mount tilt nobody logged): at nadir, PnP's own tilt trades off
   against position and its fixes were 3× worse than the IMU-rectified similarity (mean
   1.26 m vs 0.40 m on the 300 ft benchmark flight).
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

from .camera import Intrinsics, Pose, pose_from_ground_homography, rotation_enu_from_camera
from .detection.sliced import Detection
from .dictionary import IdentityDictionary
from .encoders import OmniModeler
from .errors import InputError
from .filtering import FilterConfig, Measurement, TrackFilter
from .flight import Flight, TelemetryRow, frame_name
from .geo import LocalFrame, ReferenceMap
from .registration import MapIndex, Registrar, RegistrarConfig, Tracker, WindowRegistrar, camera_position
from .tracks import TrackPoint


@dataclass(frozen=True)
class LocateConfig:
    """Every knob of the key-region fix, with why.

    `prob_threshold` 0.6: three of five neighbours must agree (Table 2 of the benchmark sweeps it).
    `ransac_threshold_m` 1.0: identity centres are good to ~0.2 m and box centres to ~1 px
    (0.1 m at 300 ft), but a car's roof sits 1.5 m above the ground plane it is mapped on.
    `max_queries` 16: the highest-scoring cars of a frame are enough for a pose, and encoding
    is the expensive stage (on the benchmark flights 16 and 32 gave the same fixes, 8 lost 17 %). `pnp_min_tilt_deg` 5: see the module docstring. `sigma_floor_m`
    0.5: the fix error that more matches do not remove (IMU attitude, identity centres);
    measured fixes were 0.4 m off on average at 300 ft. `trusted_inliers` 10: a fix this well
    supported passes the filter's gate (a wrong lock would need ten cars to agree by chance).
    `scale_tolerance` 0.25: the similarity's height against the
    barometer's. `heading_tolerance_deg` 30: a compass is off by a few degrees, a wrong
    fit by anything. `search_margin_m` 15: once locked, identities within the predicted
    footprint plus this (and 3 sigma) are searched. `guide_margin_m` 2: how far from its
    predicted ground point (plus 3 sigma) a car's identity may be in guided matching, a
    little less than the spacing of parked cars.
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
    """A detection re-identified as a dictionary identity (by appearance, or `guided` by the
    predicted position)."""

    detection: int
    identity: int
    probability: float
    image_uv: tuple[float, float]
    ground_en: tuple[float, float]
    guided: bool = False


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
    trusted: bool = False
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

    @property
    def warnings(self) -> list[str]:
        """Settings under which most identities can never be matched (said before a flight runs for nothing):
        a sparse photo survey sees each car only once or twice, and 3 of 5 neighbours cannot agree."""
        k = min(self.config.k, len(self.vectors))
        needed = math.ceil(self.config.prob_threshold * k - 1e-9)
        views = np.bincount(self.owners, minlength=len(self.dictionary.identities))
        reachable = float(np.mean(views >= needed))
        if reachable >= 0.5:
            return []
        return [f"--prob-threshold {self.config.prob_threshold} with --k {k} needs {needed} of {k} neighbours on "
                f"one identity, but only {reachable:.0%} of the identities have {needed} encoded views: "
                f"lower --k (e.g. --k {max(1, int(np.median(views)))}) or --prob-threshold, "
                f"or map with more --views-per-identity"]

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

    def guided(self, descriptors: np.ndarray, uv: np.ndarray, row: TelemetryRow, near_en: tuple[float, float],
               near_sigma_m: float, heading_deg: float) -> list[tuple[int, int, float]]:
        """Matches predicted by geometry: each car's ground point under the predicted pose (the
        filter's position, its last heading, the barometer's height), and of the identities
        within reach of it the one whose views it resembles most. Where near-identical cars
        defeat the k-NN vote, position tells them apart; RANSAC still has the last word."""
        if not row.alt_m or row.alt_m <= 0:
            return []
        cfg = self.config
        offsets = rectified_offsets(self.camera, uv, row.roll_deg or 0.0, row.pitch_deg or 0.0)
        psi = math.radians(heading_deg)
        turn = np.array([[math.cos(psi), math.sin(psi)], [-math.sin(psi), math.cos(psi)]])
        predicted = np.asarray(near_en) + row.alt_m * offsets @ turn.T
        reach = cfg.guide_margin_m + 3.0 * near_sigma_m
        best: dict[int, tuple[int, float, float]] = {}  # identity -> (query, probability, similarity)
        for q, point in enumerate(predicted):
            near = np.flatnonzero(np.linalg.norm(self.centers - point, axis=1) <= reach)
            views = np.isin(self.owners, near)
            if not views.any():
                continue
            sim = self.vectors[views] @ descriptors[q]
            ident, value = int(self.owners[views][int(np.argmax(sim))]), float(sim.max())
            if ident not in best or value > best[ident][2]:
                best[ident] = (q, 1.0 / len(near), value)
        return sorted((q, ident, p) for ident, (q, p, _) in best.items())

    # -- the fix ---------------------------------------------------------------------------

    def locate(self, image: np.ndarray, detections: Sequence[Detection], row: TelemetryRow,
               near_en: tuple[float, float] | None = None, near_sigma_m: float = 0.0,
               near_heading_deg: float | None = None) -> Fix:
        """The camera's ground position in this frame. `row` gives only height and attitude
        (baro, IMU, compass); `near_en` and `near_heading_deg` are the filter's own prediction,
        never GPS."""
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
        if near_en is not None and near_heading_deg is not None:
            uv = np.array([d.center for d in dets])
            taken = {q for q, _, _ in matched} | {-1 - i for _, i, _ in matched}  # one-to-one with k-NN's
            guided = [m for m in self.guided(descriptors, uv, row, near_en, near_sigma_m, near_heading_deg)
                      if m[0] not in taken and -1 - m[1] not in taken]
        else:
            guided = []
        matches = [Match(q, i, p, dets[q].center, tuple(self.centers[i]), g)
                   for g, found in ((False, matched), (True, guided)) for q, i, p in found]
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
        level = self._similarity(uv, ground, row)
        tilted = self._tilted(uv, ground, row) if len(matches) >= cfg.pnp_min_inliers else None
        # a tilted pose must explain clearly more cars, or the same cars clearly better
        if tilted is not None and (level is None or not level.ok or tilted.inliers >= 1.25 * level.inliers + 1
                                   or (tilted.inliers >= level.inliers and tilted.residual_m <= 0.5 * level.residual_m)):
            fix = tilted
        elif level is not None:
            fix = level
        else:
            return Fix(False, "no consistent geometry", **base)
        if not fix.ok:
            return Fix(**{**fix.__dict__, **base})
        k = fix.inliers
        # attitude and map errors do not average out over matches; the residual's share does
        sigma = math.hypot(cfg.sigma_floor_m, fix.residual_m * math.sqrt(2.0 / k))
        strength = round(k / (k + 3.0) * math.exp(-fix.residual_m / (2 * cfg.ransac_threshold_m)), 4)
        # a fix guided matches helped make checks a prediction, so only appearance makes it trusted
        by_appearance = sum(not m.guided for m in matches)
        return Fix(**{**fix.__dict__, **base, "strength": strength, "sigma_m": sigma,
                      "trusted": min(k, by_appearance) >= cfg.trusted_inliers})

    def _similarity(self, uv: np.ndarray, ground: np.ndarray, row: TelemetryRow) -> Fix | None:
        """The IMU-rectified similarity (a level camera at the IMU's attitude), by RANSAC."""
        cfg = self.config
        offsets = rectified_offsets(self.camera, uv, row.roll_deg or 0.0, row.pitch_deg or 0.0)
        cv2.setRNGSeed(cfg.seed)
        model, mask = cv2.estimateAffinePartial2D(offsets, ground, method=cv2.RANSAC,
                                                  ransacReprojThreshold=cfg.ransac_threshold_m,
                                                  maxIters=cfg.ransac_iterations, confidence=0.999)
        if model is None:
            return None
        inliers = mask.ravel().astype(bool)
        scale = math.hypot(model[0, 0], model[1, 0])
        heading = (-math.degrees(math.atan2(model[1, 0], model[0, 0]))) % 360.0
        problem = self._implausible(scale, heading, row, int(inliers.sum()))
        if problem:
            return Fix(False, problem, inliers=int(inliers.sum()))
        pred = offsets[inliers] @ model[:, :2].T + model[:, 2]
        residual = float(np.sqrt(np.mean(np.sum((pred - ground[inliers]) ** 2, axis=1))))
        return Fix(True, "", float(model[0, 2]), float(model[1, 2]), scale, heading, inliers=int(inliers.sum()),
                   residual_m=residual, model="similarity")

    def _implausible(self, scale: float, heading: float, row: TelemetryRow, inliers: int) -> str:
        """Why a fit contradicts what needs no GPS (barometer, compass), or ''."""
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

    def _tilted(self, uv: np.ndarray, ground: np.ndarray, row: TelemetryRow) -> Fix | None:
        """The full camera pose, for a camera tilted away from what the IMU says (an unlogged
        mount tilt): a RANSAC homography, decomposed with the intrinsics, refined by PnP on
        its inliers. None unless it finds a tilt of `pnp_min_tilt_deg` or more."""
        cfg = self.config
        cv2.setRNGSeed(cfg.seed)
        hom, mask = cv2.findHomography(uv, ground, cv2.RANSAC, cfg.ransac_threshold_m,
                                       maxIters=cfg.ransac_iterations, confidence=0.999)
        if hom is None or mask.sum() < cfg.pnp_min_inliers or abs(np.linalg.det(hom)) < 1e-12:
            return None
        inliers = mask.ravel().astype(bool)
        obj = np.column_stack([ground[inliers], np.zeros(int(inliers.sum()))])
        centre, rot = pose_from_ground_homography(self.camera, np.linalg.inv(hom), ground[inliers].mean(axis=0))
        rvec, _ = cv2.Rodrigues(rot)
        ok, rvec, tvec = cv2.solvePnP(obj, uv[inliers].astype(np.float64), self.camera.K, None, rvec,
                                      (-rot @ centre).reshape(3, 1), useExtrinsicGuess=True,
                                      flags=cv2.SOLVEPNP_ITERATIVE)
        if not ok:
            return None
        rot, _ = cv2.Rodrigues(rvec)
        centre = (-rot.T @ tvec).ravel()
        forward = rot.T @ np.array([0.0, -1.0, 0.0])  # the image's up is the airframe's forward
        heading = math.degrees(math.atan2(forward[0], forward[1])) % 360.0
        imu = rotation_enu_from_camera(Pose(0.0, 0.0, 1.0, heading, row.roll_deg or 0.0, row.pitch_deg or 0.0))
        tilt = math.degrees(math.acos(np.clip(rot[2] @ imu[:, 2], -1.0, 1.0)))  # optical axes in ENU
        if tilt < cfg.pnp_min_tilt_deg or centre[2] <= 0 or self._implausible(centre[2], heading, row,
                                                                              int(inliers.sum())):
            return None
        proj, _ = cv2.projectPoints(obj, rvec, tvec, self.camera.K, None)
        px = float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - uv[inliers]) ** 2, axis=1))))
        return Fix(True, "", float(centre[0]), float(centre[1]), float(centre[2]), heading,
                   inliers=int(inliers.sum()), residual_m=px * centre[2] / self.camera.fx, model="pnp")


class KeypointLocalizer:
    """kr-locate's keypoint mode: each frame registered to the reference map (`registration.py`,
    the engine kr-map's keypoint georeferencing uses), the camera position from the homography.

    `index` is a map index (keypoint engines) or a ready registrar (a `WindowRegistrar` for
    LoFTR). Until the tracker has a fix of its own, `near_en` (`--init`, the filter's
    prediction) narrows its search; a dense matcher needs it to start at all."""

    needs_detections = False

    def __init__(self, ref_map: ReferenceMap, index: MapIndex | Registrar | WindowRegistrar, camera: Intrinsics,
                 config: RegistrarConfig | None = None, frame: LocalFrame | None = None) -> None:
        self.ref_map, self.camera, self.frame = ref_map, camera, frame or ref_map.frame
        self.tracker = Tracker(Registrar(index, config=config) if isinstance(index, MapIndex) else index)

    def locate(self, image: np.ndarray, detections: Sequence[Detection], row: TelemetryRow,
               near_en: tuple[float, float] | None = None, near_sigma_m: float = 0.0,
               near_heading_deg: float | None = None) -> Fix:
        start = time.perf_counter()
        gsd = row.alt_m / self.camera.fx if row.alt_m and row.alt_m > 0 else None
        hint = None if near_en is None else tuple(map(float, self.ref_map.latlon_to_pixel(*self.frame.to_latlon(*near_en))))
        reg = self.tracker(image, gsd, hint)
        seconds = {"register": time.perf_counter() - start}
        if not reg.ok:
            return Fix(False, reg.reason, matches=reg.matches, inliers=reg.inliers, seconds=seconds)
        cam = camera_position(reg, self.camera, self.ref_map)
        e, n = self.frame.to_enu(*self.ref_map.pixel_to_latlon(cam.u, cam.v))
        residual = reg.reprojection_rmse_px * self.ref_map.gsd_m
        k = reg.inliers
        return Fix(True, "", float(e), float(n), cam.height_m, reg.rotation_deg % 360.0, matches=reg.matches,
                   inliers=k, residual_m=residual, model=reg.model, strength=round(k / (k + 30.0), 4),
                   sigma_m=math.hypot(0.5, residual) * math.sqrt(30.0 / k), seconds=seconds)


class FallbackLocalizer:
    """Key-region fixes first; a frame without enough cars (parkland, an empty lot) falls back
    to keypoints against the reference map. The track stays in the dictionary's frame."""

    needs_detections = True

    def __init__(self, primary: KeyRegionLocalizer, fallback: KeypointLocalizer) -> None:
        self.primary, self.fallback = primary, fallback
        self.frame, self.dictionary = primary.frame, primary.dictionary

    def locate(self, image: np.ndarray, detections: Sequence[Detection], row: TelemetryRow,
               near_en: tuple[float, float] | None = None, near_sigma_m: float = 0.0,
               near_heading_deg: float | None = None) -> Fix:
        fix = self.primary.locate(image, detections, row, near_en, near_sigma_m, near_heading_deg)
        if fix.ok:
            return fix
        other = self.fallback.locate(image, detections, row, near_en, near_sigma_m, near_heading_deg)
        seconds = {**(fix.seconds or {}), **(other.seconds or {})}
        if not other.ok:
            return Fix(**{**fix.__dict__, "reason": f"{fix.reason}; keypoints: {other.reason}", "seconds": seconds})
        return Fix(**{**other.__dict__, "model": f"keypoints-{other.model}", "detections": fix.detections,
                      "seconds": seconds})


@dataclass(frozen=True)
class FrameResult:
    """What one frame produced: the raw fix and the filtered track point."""

    fix: Fix
    point: TrackPoint


def locate_flight(flight: Flight, localizer: KeyRegionLocalizer | KeypointLocalizer | FallbackLocalizer,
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
    locked, status, heading = 0, "nofix", None
    for row in bar:
        image = flight.read_frame(row.frame)
        start = time.perf_counter()
        dets = detections(frame_name(row.frame), image) if detections is not None else []
        detect_s = time.perf_counter() - start
        near = track.predict(row.time_s) if status in ("lock", "coast") else None
        if near is not None:
            fix = localizer.locate(image, dets, row, tuple(near[0]), math.sqrt(np.trace(near[1]) / 2), heading)
        elif init_en is not None and locked == 0:
            fix = localizer.locate(image, dets, row, init_en, init_sigma_m)
        else:
            fix = localizer.locate(image, dets, row)
        start = time.perf_counter()
        measurement = Measurement(fix.e, fix.n, fix.sigma_m, fix.heading_deg, fix.trusted) if fix.ok else None
        state = track.step(row.time_s, measurement)
        seconds = {"detect": detect_s, **(fix.seconds or {}), "filter": time.perf_counter() - start}
        point = state.to_track_point(row.frame, localizer.frame, alt_m=row.alt_m if row.alt_m else
                                     (fix.height_m if fix.ok else None), matches=fix.matches, inliers=fix.inliers)
        status, heading = point.status, point.heading_deg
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
