"""Frame georeferencing for kr-map: from telemetry through the camera model, from a keypoint
registration through the map, and the frames and flights that cannot be georeferenced."""

from __future__ import annotations

import math
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from affine import Affine

from keyregion.camera import Intrinsics, Pose, gsd_m, image_to_ground
from keyregion.errors import InputError
from keyregion.flight import Flight, TelemetryRow
from keyregion.geo import LocalFrame, ReferenceMap
from keyregion.georeference import (Georeferencer, box_corners, flight_georeferencer,
                                    from_registration, from_telemetry, project_box, telemetry_pose)
from keyregion.mapindex import MapIndex
from keyregion.registration import RegistrarConfig, Registration
from tests.test_registration import _map, _texture

ORIGIN = LocalFrame(40.0471, -83.1287)
CAMERA = Intrinsics.from_fov(640, 480, 70.0)
UV = np.array([[0.0, 0.0], [640.0, 0.0], [640.0, 480.0], [0.0, 480.0], [320.0, 240.0], [100.0, 377.5]])


def row_at(e: float, n: float, frame: int = 0, **kwargs) -> TelemetryRow:
    lat, lon = ORIGIN.to_latlon(e, n)
    values = {"alt_m": 60.0, "heading_deg": 35.0, "roll_deg": 4.0, "pitch_deg": -3.0, **kwargs}
    return TelemetryRow(frame, float(frame), float(lat), float(lon), **values)


# -- telemetry ---------------------------------------------------------------------------------


def test_from_telemetry_projects_pixels_where_the_camera_model_does():
    row = row_at(12.0, -7.0)
    georef = from_telemetry(row, CAMERA, ORIGIN)
    assert georef.ok and georef.method == "telemetry" and georef.frame == 0
    pose = Pose(12.0, -7.0, 60.0, 35.0, 4.0, -3.0)
    assert georef.project(UV) == pytest.approx(image_to_ground(CAMERA, pose, UV), abs=1e-3)
    assert telemetry_pose(row, ORIGIN).position == pytest.approx(pose.position, abs=1e-3)


def test_a_level_north_facing_camera_has_east_to_the_right_and_north_up():
    georef = from_telemetry(row_at(0.0, 0.0, heading_deg=0.0, roll_deg=0.0, pitch_deg=0.0), CAMERA, ORIGIN)
    centre, right, up = georef.project(np.array([[320.0, 240.0], [420.0, 240.0], [320.0, 140.0]]))
    assert centre == pytest.approx([0.0, 0.0], abs=1e-3)
    assert right[0] > 0 and abs(right[1]) < 1e-3
    assert up[1] > 0 and abs(up[0]) < 1e-3


def test_missing_attitude_is_taken_as_level():
    row = row_at(0.0, 0.0, roll_deg=None, pitch_deg=None)
    georef = from_telemetry(row, CAMERA, ORIGIN)
    assert georef.project((320.0, 240.0)) == pytest.approx([0.0, 0.0], abs=1e-3)


def test_project_box_projects_all_four_corners():
    georef = from_telemetry(row_at(3.0, 4.0), CAMERA, ORIGIN)
    bbox = (100.0, 50.0, 160.0, 80.0)
    quad = project_box(georef, bbox)
    assert quad.shape == (4, 2)
    assert quad == pytest.approx(georef.project(box_corners(bbox)))
    assert box_corners(bbox).tolist() == [[100, 50], [160, 50], [160, 80], [100, 80]]


def test_gsd_is_height_over_focal_length_at_nadir_and_matches_the_camera_elsewhere():
    level = from_telemetry(row_at(0.0, 0.0, roll_deg=0.0, pitch_deg=0.0), CAMERA, ORIGIN)
    assert level.gsd_m((320.0, 240.0)) == pytest.approx(60.0 / CAMERA.fx, rel=1e-6)
    tilted = from_telemetry(row_at(0.0, 0.0), CAMERA, ORIGIN)
    pose = Pose(0.0, 0.0, 60.0, 35.0, 4.0, -3.0)
    for uv in UV:
        assert tilted.gsd_m(uv) == pytest.approx(gsd_m(CAMERA, pose, uv), rel=1e-6)


@pytest.mark.parametrize("missing", [{"lat": None}, {"lon": None}, {"alt_m": None}, {"heading_deg": None},
                                     {"alt_m": 0.0}, {"alt_m": -5.0}])
def test_a_frame_without_gps_height_or_heading_is_not_georeferenced_and_says_why(missing):
    row = row_at(0.0, 0.0, frame=7)
    values = {**row.__dict__, **missing}
    georef = from_telemetry(TelemetryRow(**values), CAMERA, ORIGIN)
    assert not georef.ok and georef.frame == 7 and georef.image_to_ground is None
    assert "lat/lon" in georef.reason and "height" in georef.reason
    with pytest.raises(ValueError, match="frame 7 is not georeferenced"):
        georef.project((1.0, 2.0))


# -- keypoint registration ---------------------------------------------------------------------


def _registration(h: np.ndarray, size=(640, 480)) -> Registration:
    return Registration(True, homography=h, inliers=321, matches=400, frame_size=size)


FRAME_TO_MAP = np.array([[0.55, -0.32, 410.0], [0.30, 0.57, 205.0], [2e-5, -1e-5, 1.0]])


@pytest.mark.parametrize("crs, transform", [
    ("EPSG:32617", Affine(0.3, 0, 328000.0, 0, -0.3, 4434000.0)),                  # UTM: metres
    ("EPSG:3857", Affine(0.4, 0, -9253600.0, 0, -0.4, 4872700.0)),                 # Web Mercator
])
def test_from_registration_carries_frame_pixels_through_the_map_into_local_metres(crs, transform):
    ref_map = ReferenceMap.from_array(np.zeros((1200, 1200, 3), np.uint8), transform, crs)
    lat0, lon0 = ref_map.pixel_to_latlon(560.0, 640.0)
    frame = LocalFrame(float(lat0), float(lon0))  # not the map's own centre
    georef = from_registration(4, _registration(FRAME_TO_MAP), ref_map, frame)
    assert georef.ok and georef.method == "keypoints" and georef.inliers == 321 and georef.frame == 4
    uv = np.array([[0.0, 0.0], [640.0, 0.0], [640.0, 480.0], [0.0, 480.0], [320.0, 240.0], [51.0, 400.0]])
    q = np.column_stack([uv, np.ones(len(uv))]) @ FRAME_TO_MAP.T
    lat, lon = ref_map.pixel_to_latlon(q[:, 0] / q[:, 2], q[:, 1] / q[:, 2])
    expected = np.column_stack(frame.to_enu(lat, lon))
    assert georef.project(uv) == pytest.approx(expected, abs=0.005)
    # a metre is a metre: frame pixel → metres scale = map px per frame px × map metres per px
    scale = math.sqrt(abs(np.linalg.det(FRAME_TO_MAP[:2, :2])))
    assert georef.gsd_m((320.0, 240.0)) == pytest.approx(scale * ref_map.gsd_m, rel=0.05)


def test_a_failed_registration_is_not_georeferenced_and_keeps_its_reason():
    ref_map = ReferenceMap.from_array(np.zeros((100, 100, 3), np.uint8), Affine(0.3, 0, 328000.0, 0, -0.3, 4434000.0),
                                      "EPSG:32617")
    georef = from_registration(9, Registration(False, reason="too few inliers (4)", inliers=4), ref_map, ref_map.frame)
    assert not georef.ok and georef.method == "keypoints" and georef.reason == "too few inliers (4)"
    assert georef.inliers == 4


# -- flights -----------------------------------------------------------------------------------


def _flight(rows) -> Flight:
    return Flight(Path("nowhere"), CAMERA, 1.0, "test", "", tuple(rows))


def test_telemetry_georeferencing_is_in_a_frame_at_the_first_gps_fix():
    rows = [TelemetryRow(0, 0.0, None, None, 50.0, 0.0), row_at(20.0, 10.0, frame=1), row_at(30.0, 10.0, frame=2)]
    georef = flight_georeferencer("telemetry", _flight(rows))
    assert georef.method == "telemetry" and georef.ref_map is None
    assert (georef.frame.lat0, georef.frame.lon0) == (rows[1].lat, rows[1].lon)
    assert not georef(rows[0]).ok
    below = georef(TelemetryRow(**{**rows[2].__dict__, "roll_deg": 0.0, "pitch_deg": 0.0}))
    assert below.project((320.0, 240.0)) == pytest.approx([10.0, 0.0], abs=0.01)


def test_telemetry_georeferencing_of_a_flight_without_any_gps_is_an_input_error():
    rows = [TelemetryRow(i, float(i), None, None, 50.0, 90.0) for i in range(3)]
    with pytest.raises(InputError, match="no GPS positions.*--georef keypoints"):
        flight_georeferencer("telemetry", _flight(rows))


def test_keypoint_georeferencing_without_a_map_is_an_input_error():
    with pytest.raises(InputError, match="needs a reference map"):
        flight_georeferencer("keypoints", _flight([row_at(0.0, 0.0)]))
    with pytest.raises(InputError, match="needs a reference map"):
        Georeferencer("keypoints", CAMERA, ORIGIN)


def test_keypoint_georeferencing_picks_its_engine_by_name(tmp_path):
    ref_map = _map(_texture(256, seed=2))
    flight = _flight([row_at(0.0, 0.0)])
    georef = flight_georeferencer("keypoints", flight, ref_map, tmp_path / "index.npz", engine="sift")
    assert georef.method == "keypoints" and MapIndex.load(tmp_path / "index.npz", ref_map).engine == "sift"
    with pytest.raises(InputError, match="unknown engine"):
        flight_georeferencer("keypoints", flight, ref_map, engine="orb")
    with pytest.raises(InputError, match="starts cold"):  # a dense matcher's registrar needs a prior
        Georeferencer("keypoints", CAMERA, ORIGIN, ref_map, SimpleNamespace(needs_prior=True))


def test_keypoint_georeferencing_describes_tracked_frames_at_the_maps_resolution(tmp_path):
    """The dictionary's positions come from these fits: none of kr-locate's tracking budget (on Flight
    Path #1 it moved 200 ft key-region from 0.859 locked and 0.51 m to 0.844 and 0.57 m)."""
    georef = flight_georeferencer("keypoints", _flight([row_at(0.0, 0.0)]), _map(_texture(256, seed=2)),
                                  tmp_path / "index.npz")
    assert georef._tracker.registrar.config.track_max_mpx is None
    assert RegistrarConfig().track_max_mpx is not None   # kr-locate's default


def test_an_unknown_georeferencing_method_is_an_input_error():
    with pytest.raises(InputError, match="keypoints or telemetry"):
        Georeferencer("gps", CAMERA, ORIGIN)

