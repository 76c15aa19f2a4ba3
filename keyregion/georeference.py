"""Frame georeferencing for kr-map: each frame's pixels → metres on the ground.

Two sources, one result. With a reference map (`--georef keypoints`, the paper's way) the
frame is registered to the map by a keypoint engine (`registration.py`) and the
frame→map homography is carried on into the mapping's local metric frame; without one
(`--georef telemetry`) the pinhole camera model is posed from the logged GPS, height,
heading and attitude. Either way a frame becomes a `FrameGeoref`: one 3×3 homography from
frame pixels to (east, north) metres in a `LocalFrame`, so projection, ground resolution
and footprints are the same code whatever the source. A frame that cannot be georeferenced
is reported with its reason and skipped, never guessed.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .calibration import Calibration, CalibrationConfig, self_calibrate
from .camera import Intrinsics, Pose, apply_homography, image_to_ground_homography
from .errors import InputError
from .flight import Flight, TelemetryRow
from .geo import LocalFrame, ReferenceMap
from .registration import Registrar, RegistrarConfig, Registration, Tracker, frame_to_map_points, make_registrar

GEOREF_METHODS = ("keypoints", "telemetry")


@dataclass(frozen=True)
class FrameGeoref:
    """Where one frame lies on the ground: `image_to_ground` maps frame pixels (u, v) to
    (east, north) metres in the mapping's local frame. `reason` says why not, when `ok` is False."""

    frame: int
    ok: bool
    image_to_ground: np.ndarray | None = None
    method: str = "telemetry"
    reason: str = ""
    inliers: int = 0

    def project(self, uv: np.ndarray | Sequence[float]) -> np.ndarray:
        """Ground (e, n) of frame pixels (N, 2) or (2,)."""
        if not self.ok:
            raise ValueError(f"frame {self.frame} is not georeferenced ({self.reason})")
        return apply_homography(self.image_to_ground, np.asarray(uv, float))

    def gsd_m(self, uv: Sequence[float]) -> float:
        """Ground metres per frame pixel at a point: sqrt|det J| of the homography there."""
        h = self.image_to_ground
        w = float(np.dot(h[2, :2], uv) + h[2, 2])
        return float(np.sqrt(abs(np.linalg.det(h)) / abs(w) ** 3))


def box_corners(bbox_xyxy: Sequence[float]) -> np.ndarray:
    """The four corners of an image box, clockwise on screen from the top left: (4, 2)."""
    x1, y1, x2, y2 = bbox_xyxy
    return np.array([[x1, y1], [x2, y1], [x2, y2], [x1, y2]], float)


def project_box(georef: FrameGeoref, bbox_xyxy: Sequence[float]) -> np.ndarray:
    """The ground quadrilateral (4, 2) of an image box: each corner projected, not just the centre."""
    return georef.project(box_corners(bbox_xyxy))


def _map_to_ground(ref_map: ReferenceMap, frame: LocalFrame, uv: np.ndarray) -> np.ndarray:
    """The affine map pixels → local metres that best fits `uv` (a frame's footprint on the map).

    Exact for a map in a projected CRS, and within millimetres over a frame's footprint for a
    Web-Mercator or geographic map, so a frame stays one homography.
    """
    lat, lon = ref_map.pixel_to_latlon(uv[:, 0], uv[:, 1])
    e, n = frame.to_enu(lat, lon)
    design = np.column_stack([uv, np.ones(len(uv))])
    coef, *_ = np.linalg.lstsq(design, np.column_stack([e, n]), rcond=None)
    return np.vstack([coef.T, [0.0, 0.0, 1.0]])


def from_registration(frame_index: int, reg: Registration, ref_map: ReferenceMap, frame: LocalFrame) -> FrameGeoref:
    """A frame registered to the reference map, carried into `frame`'s metres."""
    if not reg.ok:
        return FrameGeoref(frame_index, False, method="keypoints", reason=reg.reason, inliers=reg.inliers)
    w, h = reg.frame_size
    grid = np.array([[u, v] for u in (0.0, w / 2, w) for v in (0.0, h / 2, h)])
    to_ground = _map_to_ground(ref_map, frame, frame_to_map_points(reg, grid)) @ reg.homography
    return FrameGeoref(frame_index, True, to_ground / to_ground[2, 2], "keypoints", inliers=reg.inliers)


def telemetry_pose(row: TelemetryRow, frame: LocalFrame) -> Pose | None:
    """The camera pose the log gives (None when it lacks a position, a height or a heading)."""
    if None in (row.lat, row.lon, row.alt_m, row.heading_deg) or row.alt_m <= 0:
        return None
    e, n = frame.to_enu(row.lat, row.lon)
    return Pose(float(e), float(n), row.alt_m, row.heading_deg, row.roll_deg or 0.0, row.pitch_deg or 0.0)


def from_telemetry(row: TelemetryRow, camera: Intrinsics, frame: LocalFrame) -> FrameGeoref:
    """A frame posed from its logged GPS, height, heading (and attitude, where logged)."""
    pose = telemetry_pose(row, frame)
    if pose is None:
        return FrameGeoref(row.frame, False, reason="telemetry lacks lat/lon, height or heading")
    return FrameGeoref(row.frame, True, image_to_ground_homography(camera, pose), "telemetry")


class Georeferencer:
    """Georeferences the frames of one flight in order, by keypoints or by telemetry.

    The telemetry way poses each camera from its row, refined by a `calibration` where one
    was made (`calibration.py`: the unlogged camera attitude, from overlapping frames) and
    found plausible; one that was not (`Calibration.used` False) is kept for kr-map's summary
    while the logged poses stand.
    The keypoint way tracks: each frame is searched around the last registered one (see
    `IndexRegistrar.register`), with a cold start over the whole map first and after a loss; the
    frame's ground resolution comes from the logged height where there is one (a barometer
    works without GPS) and is otherwise searched over the registrar's scale pyramid.
    """

    def __init__(self, method: str, camera: Intrinsics, frame: LocalFrame,
                 ref_map: ReferenceMap | None = None, registrar: Registrar | None = None,
                 calibration: Calibration | None = None) -> None:
        if method not in GEOREF_METHODS:
            raise InputError(f"georeferencing {method!r}: choose {' or '.join(GEOREF_METHODS)}")
        if method == "keypoints" and (ref_map is None or registrar is None):
            raise InputError("--georef keypoints needs a reference map (--map MAP); "
                             "without one use --georef telemetry")
        if registrar is not None and registrar.needs_prior:
            raise InputError("--georef keypoints starts cold (there is no prior position): use an indexed engine")
        self.method, self.camera, self.frame = method, camera, frame
        self.ref_map, self.calibration = ref_map, calibration
        self._tracker = Tracker(registrar) if registrar is not None else None

    @classmethod
    def keypoints(cls, camera: Intrinsics, ref_map: ReferenceMap, registrar: Registrar) -> Georeferencer:
        """Keypoint georeferencing in the map's own local frame."""
        return cls("keypoints", camera, ref_map.frame, ref_map, registrar)

    def __call__(self, row: TelemetryRow, image: np.ndarray | None = None) -> FrameGeoref:
        """Georeference one frame (the keypoint way needs its pixels)."""
        if self.method == "telemetry":
            return from_telemetry(self.calibration.apply(row) if self.calibration else row, self.camera, self.frame)
        gsd = row.alt_m / self.camera.fx if row.alt_m and row.alt_m > 0 else None
        return from_registration(row.frame, self._tracker(image, gsd), self.ref_map, self.frame)


MAPPING_REGISTRAR = RegistrarConfig(track_max_mpx=None, fine_sector_factor=None)
"""Keypoint georeferencing describes every frame at the map's resolution: the dictionary's ground
positions come from these registrations, made once, so they get the precision kr-locate's
tracking trades for speed (`RegistrarConfig.track_max_mpx`). Nor does a cold start get the finer
sectors' second search: a mapping frame is rather skipped than placed by the weakest fits (on the
simulator's two overlapping flights one so placed put an identity 3.7 m from its car)."""


def flight_georeferencer(method: str, flight: Flight, ref_map: ReferenceMap | None = None,
                         index_path: str | Path | None = None, progress: bool = False,
                         calibrate: CalibrationConfig | None = None, engine: str = "sift") -> Georeferencer:
    """The georeferencer kr-map uses for `flight`: keypoints of `engine` against `ref_map` (its
    index loaded from `index_path`, or built and saved there), or telemetry in a frame at the
    first GPS fix, self-calibrated by `calibrate` where that is given and frames overlap (an
    implausible fit falls back to the logged poses, see `Calibration.reason`)."""
    if method == "keypoints":
        if ref_map is None:
            raise InputError("--georef keypoints needs a reference map (--map MAP); without one use --georef telemetry")
        return Georeferencer.keypoints(flight.camera, ref_map,
                                       make_registrar(engine, ref_map, index=index_path, progress=progress,
                                                      config=MAPPING_REGISTRAR))
    origin = next(((r.lat, r.lon) for r in flight.telemetry if r.lat is not None and r.lon is not None), None)
    if origin is None:
        raise InputError(f"{flight.root}: telemetry.csv has no GPS positions, which --georef telemetry needs; "
                         "use --georef keypoints with --map")
    frame = LocalFrame(*origin)
    calibration = None
    if calibrate is not None:
        posed = [(row, pose) for row in flight.telemetry if (pose := telemetry_pose(row, frame)) is not None]
        calibration = self_calibrate(flight, [r for r, _ in posed], [p for _, p in posed], calibrate)
    return Georeferencer(method, flight.camera, frame, ref_map, calibration=calibration)
