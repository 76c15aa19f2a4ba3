"""Localizers: one frame (pixels, cars, height and attitude, the filter's prior) → one `Fix`.

All three speak the `Localizer` protocol, so the flight loop, the filter and the outputs never
ask which one runs:
- `KeyRegionLocalizer`: cars → the dictionary's encoder → re-identification → pose;
- `KeypointLocalizer`: the frame registered to the reference map (`registration.py`, the
  engine kr-map's keypoint georeferencing uses) → the camera below the homography;
- `FallbackLocalizer`: key-region first, keypoints where too few cars are in view.

Telemetry lat/lon and truth never reach a localizer: a `TelemetryRow` is read for its height
and attitude only, and the `Prior` is the filter's own prediction (or the user's `--init`).
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Protocol

import numpy as np

from ..camera import Intrinsics
from ..detection.sliced import Detection, SliceConfig, Window
from ..dictionary import IdentityDictionary
from ..encoders import OmniModeler
from ..errors import InputError
from ..flight import TelemetryRow
from ..fitting import Registration, frame_to_map_points
from ..geo import LocalFrame, ReferenceMap
from ..registration import Registrar, Tracker, camera_position, pose_problem
from .chain import FrameChain
from .config import LocateConfig
from .focus import DescriptorMemory, detection_window, image_points
from ..tiles import TiledDictionary
from .identities import IdentityIndex, Match, RegionIndex
from .pose import Fix, predicted_ground, solve_ground_pose


@dataclass(frozen=True)
class Prior:
    """Where the camera probably is (local metres of the localizer's frame), how sure (1 sigma),
    and its heading when known: the filter's prediction, or a rough start from the user."""

    en: tuple[float, float]
    sigma_m: float = 0.0
    heading_deg: float | None = None


class Localizer(Protocol):
    """What the flight loop needs of a localizer. `frame` is the local frame its fixes are in;
    `needs_prior` says it cannot start without a `Prior` (a dense matcher has no index);
    `source` names its fixes in the track (`tracks.SOURCES`);
    `focus` names the part of the frame worth detecting in (None: all of it);
    `locate` writes its stages' seconds into `times` when given one."""

    frame: LocalFrame
    needs_prior: bool
    source: str
    warnings: list[str]

    def focus(self, row: TelemetryRow, prior: Prior | None, slicing: SliceConfig) -> Window | None: ...

    def locate(self, image: np.ndarray, detections: Sequence[Detection], row: TelemetryRow,
               prior: Prior | None = None, times: dict[str, float] | None = None) -> Fix: ...


class _Stopwatch:
    """Seconds since the last `lap`, written under a stage name (into a dict someone else owns)."""

    def __init__(self, times: dict[str, float] | None) -> None:
        self.times = {} if times is None else times
        self.start = time.perf_counter()

    def lap(self, stage: str) -> None:
        now = time.perf_counter()
        self.times[stage] = now - self.start
        self.start = now


class KeyRegionLocalizer:
    """Localizes frames against one identity dictionary, with the dictionary's own encoder. A tile
    folder's `index` is that of the tiles around each frame's prior (`_index_around`)."""

    needs_prior = False
    source = "key-region"

    def __init__(self, dictionary: IdentityDictionary | TiledDictionary, camera: Intrinsics,
                 config: LocateConfig = LocateConfig(), backbone_weights: str | None = None) -> None:
        self.camera, self.config = camera, config
        self.region = RegionIndex(dictionary, config) if isinstance(dictionary, TiledDictionary) else None
        self.index = IdentityIndex(dictionary, config) if self.region is None else None
        self.chain = FrameChain(config.chain) if config.chain.frames > 1 else None
        self.encoder = OmniModeler.from_state(dictionary.encoder, backbone_weights)
        if self.encoder.output_dim != dictionary.descriptor_dim:
            raise InputError(f"{dictionary.path or 'dictionary'}: descriptor_dim {dictionary.descriptor_dim} is not the "
                             f"length of its encoder's descriptors ({self.encoder.output_dim}); the file is damaged: "
                             "map the flight again")
        self.encoder.ready()
        self.frame = dictionary.local_frame()
        # the mapping flight's height sizes the search around a prior when the barometer is silent
        self.mapping_height_m: float | None = dictionary.source.get("altitude_m")
        self.memory = DescriptorMemory(config.focus) if config.focus.reuse else None

    @property
    def warnings(self) -> list[str]:
        return self.index.warnings if self.index is not None else []

    def focus(self, row: TelemetryRow, prior: Prior | None, slicing: SliceConfig) -> Window | None:
        """The block of slices where the prior puts enough identities (`focus.detection_window`);
        None without a good prior with a heading and the barometer, or when frames are chained
        (a chain carries every car of the frames before)."""
        cfg, cam = self.config.focus, self.camera
        if not cfg.window or self.chain is not None or prior is None or prior.heading_deg is None \
                or prior.sigma_m > cfg.max_sigma_m or not row.alt_m or row.alt_m <= 0:
            return None
        self._index_around(prior, row.alt_m)
        near = self._candidates(prior, row.alt_m)
        kept = self.memory.ground if self.memory is not None and self.memory.ground is not None else np.empty((0, 2))
        try:
            uv = image_points(cam, self.index.centers[near], row, prior.en, prior.heading_deg)
            kept_uv = image_points(cam, kept, row, prior.en, prior.heading_deg)
        except ValueError:   # a point behind the camera: attitude far from nadir, look everywhere
            return None
        uv = uv[(uv[:, 0] >= 0) & (uv[:, 0] < cam.width) & (uv[:, 1] >= 0) & (uv[:, 1] < cam.height)]
        return detection_window(uv, cam.width, cam.height, slicing.slice_size, slicing.overlap,
                                cfg.min_identities, cfg.margin_px, kept_uv)

    def locate(self, image: np.ndarray, detections: Sequence[Detection], row: TelemetryRow,
               prior: Prior | None = None, times: dict[str, float] | None = None) -> Fix:
        """Encode the frame's strongest cars, re-identify them (by appearance; around a prior
        with a heading also by position), and solve the pose; where that gives none, with the
        matches of the frames before it too (`chain`)."""
        cfg, clock = self.config, _Stopwatch(times)
        self._index_around(prior, row.alt_m)
        ranked = sorted(detections, key=lambda d: -d.score)
        recalled = self._recall(ranked, row, prior)
        # cars already described first (no encoding), then the strongest new ones; kept in score order
        chosen = sorted(sorted(range(len(ranked)), key=lambda q: q not in recalled)[: cfg.max_queries])
        dets = [ranked[q] for q in chosen]
        recalled = {i: recalled[q] for i, q in enumerate(chosen) if q in recalled}
        few = Fix(False, f"{len(dets)} cars in view", detections=len(detections))
        if len(dets) < cfg.min_inliers and self.chain is None:
            return few
        matches, descriptors = self._matches(image, dets, recalled, row, prior, clock) if dets else ([], None)
        fix = solve_ground_pose(matches, self.camera, row, cfg, len(detections)) if len(dets) >= cfg.min_inliers \
            else few
        clock.lap("pose")
        if self.memory is not None:
            self._remember(fix, dets, descriptors, row)
        if self.chain is None:
            return fix
        if fix.ok:
            self.chain.restart(image, matches)
            return fix
        chained = self.chain.extend(image, matches)
        joint = solve_ground_pose(chained, self.camera, row, cfg, len(detections)) if len(chained) > len(matches) \
            else fix
        clock.lap("chain")
        # several frames' matches back it, but through a homography: the filter's gate has the last word
        return replace(joint, model=f"{joint.model}+chain", trusted=False) if joint.ok else fix

    def _matches(self, image: np.ndarray, dets: Sequence[Detection], recalled: dict[int, int], row: TelemetryRow,
                 prior: Prior | None, clock: _Stopwatch) -> tuple[list[Match], np.ndarray]:
        descriptors = self._descriptors(image, dets, recalled, row)
        clock.lap("encode")
        matched = self.index.match(descriptors, self._candidates(prior, row.alt_m))
        guided = self._guided(descriptors, dets, row, prior, matched)
        clock.lap("match")
        return [Match(q, int(self.index.ids[i]), p, dets[q].center, tuple(self.index.centers[i]), g)
                for g, found in ((False, matched), (True, guided)) for q, i, p in found], descriptors

    def _recall(self, ranked: Sequence[Detection], row: TelemetryRow, prior: Prior | None) -> dict[int, int]:
        """Car → the last frame's car it is (`DescriptorMemory.recall`), where a prior with a heading and the
        barometer place this frame's cars on the ground."""
        if self.memory is None or not ranked or prior is None or prior.heading_deg is None \
                or not row.alt_m or row.alt_m <= 0:
            return {}
        uv = np.array([d.center for d in ranked])
        return self.memory.recall(predicted_ground(self.camera, uv, row, prior.en, prior.heading_deg), prior.sigma_m)

    def _descriptors(self, image: np.ndarray, dets: Sequence[Detection], recalled: dict[int, int],
                     row: TelemetryRow) -> np.ndarray:
        """Each car's descriptor: kept from the last frame for the `recalled` cars when the `verify`
        strongest of them still look the same on average, else encoded now. On average: a slip by a
        parking space moves every check to another car, while one car seen through a turn can fall
        to a cosine of 0.7 alone (on Flight Path #2 four of its 64 frames were re-encoded for that)."""
        gsd = row.alt_m / self.camera.fx if row.alt_m and row.alt_m > 0 else None
        checks = list(recalled)[: self.config.focus.verify]
        fresh = [q for q in range(len(dets)) if q not in recalled or q in checks]
        kept = self.memory.descriptors if recalled else None
        encoded = self._encode(image, [dets[q] for q in fresh], gsd) if fresh else None
        out = np.empty((len(dets), (kept if encoded is None else encoded).shape[1]), np.float32)
        if fresh:
            out[fresh] = encoded
        if recalled and (not checks or np.mean([out[q] @ kept[recalled[q]] for q in checks])
                         >= self.config.focus.min_cosine):
            for q, j in recalled.items():
                if q not in checks:
                    out[q] = kept[j]
        elif recalled:   # the prediction slipped (a car's neighbour answered): encode the rest too
            rest = [q for q in recalled if q not in checks]
            if rest:
                out[rest] = self._encode(image, [dets[q] for q in rest], gsd)
        return out

    def _encode(self, image: np.ndarray, dets: Sequence[Detection], gsd: float | None) -> np.ndarray:
        return self.encoder.transform([self.encoder.prepare(image, d.bbox, gsd) for d in dets])

    def _remember(self, fix: Fix, dets: Sequence[Detection], descriptors: np.ndarray | None,
                  row: TelemetryRow) -> None:
        """This frame's cars for the next one, their ground points by this fix. An untrusted fix is
        remembered too: if it was wrong, its cars lie beyond the reach of the next frame's shift
        search (`frame_shift`, around the filter's prediction) or fail the re-encoded check."""
        if not fix.ok or descriptors is None or not row.alt_m or row.alt_m <= 0:
            self.memory.forget()
            return
        uv = np.array([d.center for d in dets])
        self.memory.remember(predicted_ground(self.camera, uv, row, (fix.e, fix.n), fix.heading_deg), descriptors)

    def _reach_m(self, prior: Prior | None, height_m: float | None) -> float | None:
        """How far from the prior the identities in view may lie: the footprint's half diagonal, plus
        3 sigma and `search_margin_m` (None without a prior, or without any height to size it by)."""
        h = height_m or self.mapping_height_m
        if prior is None or not h:
            return None
        footprint = h * math.hypot(self.camera.width / self.camera.fx, self.camera.height / self.camera.fy) / 2
        return footprint + 3 * prior.sigma_m + self.config.search_margin_m

    def _candidates(self, prior: Prior | None, height_m: float | None) -> np.ndarray | None:
        """Identities within reach of the prior (all of them without a reach)."""
        reach = self._reach_m(prior, height_m)
        return None if reach is None else self.index.near(prior.en, reach)

    def _index_around(self, prior: Prior | None, height_m: float | None) -> None:
        """A tile folder's tiles within reach of the prior and the guided matches' reach beyond it (the
        cars' predicted points lie within the first), or all of them without a reach: then the
        candidates and guided matches are those of the whole dictionary."""
        if self.region is None:
            return
        reach = self._reach_m(prior, height_m)
        self.index = self.region.around(None, None) if reach is None else \
            self.region.around(prior.en, reach + self.config.guide_margin_m + 3 * prior.sigma_m)

    def _guided(self, descriptors: np.ndarray, dets: Sequence[Detection], row: TelemetryRow, prior: Prior | None,
                matched: list[tuple[int, int, float]]) -> list[tuple[int, int, float]]:
        """Guided matches for the cars and identities the k-NN vote left (one-to-one with its
        own); they need a prior with a heading and the barometer."""
        if prior is None or prior.heading_deg is None or not row.alt_m or row.alt_m <= 0:
            return []
        uv = np.array([d.center for d in dets])
        predicted = predicted_ground(self.camera, uv, row, prior.en, prior.heading_deg)
        cars, identities = {q for q, _, _ in matched}, {i for _, i, _ in matched}
        return [m for m in self.index.guided(descriptors, predicted, prior.sigma_m)
                if m[0] not in cars and m[1] not in identities]


class KeypointLocalizer:
    """kr-locate's keypoint mode: each frame registered to the reference map by a `Registrar`
    (tracked from frame to frame), the camera position from the homography. Until the tracker
    has a registration of its own, a prior narrows its search; a dense matcher needs one to
    start at all. The compass gates the registration's rotation and the IMU the decomposed
    camera's tilt (`pose_problem`): a frame that fails either gives no fix, and says why."""

    warnings: list[str] = []
    source = "keypoints"

    def __init__(self, ref_map: ReferenceMap, registrar: Registrar, camera: Intrinsics,
                 frame: LocalFrame | None = None) -> None:
        self.ref_map, self.camera, self.frame = ref_map, camera, frame or ref_map.frame
        self.tracker = Tracker(registrar)
        self.needs_prior = registrar.needs_prior

    def focus(self, row: TelemetryRow, prior: Prior | None, slicing: SliceConfig) -> None:
        return None   # detections are not used

    def locate(self, image: np.ndarray, detections: Sequence[Detection], row: TelemetryRow,
               prior: Prior | None = None, times: dict[str, float] | None = None) -> Fix:
        clock = _Stopwatch(times)
        gsd = row.alt_m / self.camera.fx if row.alt_m and row.alt_m > 0 else None
        hint = None if prior is None else \
            tuple(map(float, self.ref_map.latlon_to_pixel(*self.frame.to_latlon(*prior.en))))
        tracked_from = self.tracker.prior, self.tracker.compass
        reg = self.tracker(image, gsd, hint, row.heading_deg)
        clock.lap("register")
        if not reg.ok:
            return Fix(False, reg.reason, matches=reg.matches, inliers=reg.inliers, compass_off_deg=reg.compass_off_deg)
        cfg = self.tracker.registrar.config
        imu = None if row.roll_deg is None or row.pitch_deg is None else (row.roll_deg, row.pitch_deg)
        cam = camera_position(reg, self.camera, self.ref_map, imu, cfg.imu_tilt_deg)
        reason = pose_problem(cam, cfg, row.roll_deg, row.pitch_deg)
        if reason:
            self.tracker.prior, self.tracker.compass = tracked_from   # a refused frame is never the next one's prior
            return Fix(False, reason, matches=reg.matches, inliers=reg.inliers)
        e, n = self.frame.to_enu(*self.ref_map.pixel_to_latlon(cam.u, cam.v))
        residual = reg.reprojection_rmse_px * self.ref_map.gsd_m
        k = reg.inliers
        return Fix(True, "", float(e), float(n), cam.height_m, reg.rotation_deg % 360.0, matches=reg.matches,
                   inliers=k, residual_m=residual, model=f"{reg.model}+imu" if cam.by_imu else reg.model,
                   strength=round(k / (k + 30.0), 4),
                   sigma_m=math.hypot(0.5, residual) * math.sqrt(30.0 / k), footprint_en=self._footprint(reg))

    def _footprint(self, reg: Registration) -> tuple[tuple[float, float], ...]:
        """The registered frame's corners on the ground, local metres (what a dashboard draws)."""
        w, h = reg.frame_size
        u, v = frame_to_map_points(reg, np.array([[0.0, 0.0], [w, 0.0], [w, h], [0.0, h]], float)).T
        e, n = self.frame.to_enu(*self.ref_map.pixel_to_latlon(u, v))
        return tuple((float(a), float(b)) for a, b in zip(e, n))


class FallbackLocalizer:
    """Key-region fixes first; a frame without enough cars (parkland, an empty lot) falls back
    to keypoints against the reference map. The track stays in the primary's frame."""

    def __init__(self, primary: Localizer, fallback: Localizer) -> None:
        self.primary, self.fallback = primary, fallback
        self.frame, self.needs_prior, self.source = primary.frame, primary.needs_prior, primary.source

    @property
    def warnings(self) -> list[str]:
        return [*self.primary.warnings, *self.fallback.warnings]

    def focus(self, row: TelemetryRow, prior: Prior | None, slicing: SliceConfig) -> Window | None:
        return self.primary.focus(row, prior, slicing)   # the fallback does not use detections

    def locate(self, image: np.ndarray, detections: Sequence[Detection], row: TelemetryRow,
               prior: Prior | None = None, times: dict[str, float] | None = None) -> Fix:
        fix = self.primary.locate(image, detections, row, prior, times)
        if fix.ok:
            return fix
        other = self.fallback.locate(image, detections, row, prior, times)
        if not other.ok:   # a compass refusal of either is kept (`loop.compass_warnings`), the cars' first
            turned = fix.compass_off_deg if not math.isnan(fix.compass_off_deg) else other.compass_off_deg
            return replace(fix, reason=f"{fix.reason}; keypoints: {other.reason}", compass_off_deg=turned)
        return replace(other, model=f"keypoints-{other.model}", detections=fix.detections)
