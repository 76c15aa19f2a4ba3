"""kr-map's pipeline: ground detections, support filtering, view spreading, and a whole tiny
mapping flight (telemetry georeferencing, the simulator's labels as detections) to a dictionary."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from keyregion.association import GroundIdentity
from keyregion.camera import Intrinsics, Pose, gsd_m, image_to_ground
from keyregion.detection.sliced import Detection
from keyregion.dictionary import IdentityDictionary, validate
from keyregion.errors import InputError
from keyregion.flight import Flight, TelemetryRow, frame_name
from keyregion.geo import LocalFrame
from keyregion.georeference import Georeferencer, from_telemetry
from keyregion.mapping import (MappingConfig, ground_detections, map_flight, sightings_in_view, spread_views,
                               supported)
from keyregion.sim.world import load_world
from tests.conftest import MAPPING_FLIGHT

ORIGIN = LocalFrame(40.0471, -83.1287)
CAMERA = Intrinsics.from_fov(640, 480, 70.0)


def level_row(frame: int, e: float, n: float, alt_m: float = 60.0) -> TelemetryRow:
    lat, lon = ORIGIN.to_latlon(e, n)
    return TelemetryRow(frame, float(frame), float(lat), float(lon), alt_m, 0.0, 0.0, 0.0)


class ListedDetections:
    """A detection source that needs no pixels: the same boxes in every frame it lists."""

    needs_image = False

    def __init__(self, by_name: dict[str, list[Detection]]) -> None:
        self.by_name = by_name

    def __call__(self, name: str, image=None) -> list[Detection]:
        return self.by_name.get(name, [])

    def describe(self) -> dict:
        return {"name": "listed"}


# -- pass 1: ground detections -----------------------------------------------------------------


def test_ground_detections_drop_boxes_cut_by_the_frame_border():
    rows = [level_row(0, 0.0, 0.0), level_row(1, 5.0, 0.0)]
    flight = Flight(Path("nowhere"), CAMERA, 1.0, "test", "", tuple(rows))
    whole = Detection((300.0, 200.0, 340.0, 220.0), 0.9, "car")
    cut = [Detection((0.0, 100.0, 30.0, 120.0), 0.9, "car"),        # left edge
           Detection((1.0, 300.0, 40.0, 320.0), 0.9, "car"),        # within the 2 px margin
           Detection((600.0, 100.0, 640.0, 120.0), 0.9, "car"),     # right edge
           Detection((100.0, 460.0, 140.0, 480.0), 0.9, "car"),     # bottom edge
           Detection((200.0, 0.0, 240.0, 25.0), 0.9, "car")]        # top edge
    source = ListedDetections({frame_name(0): [whole, *cut], frame_name(1): [whole]})
    georefs, found, seconds = ground_detections(flight, Georeferencer("telemetry", CAMERA, ORIGIN), source,
                                                progress=False)
    assert [g.ok for g in georefs] == [True, True]
    assert [(d.frame, d.bbox_xyxy) for d in found] == [(0, whole.bbox), (1, whole.bbox)]
    pose = Pose(0.0, 0.0, 60.0, 0.0)
    corners = np.array([[300.0, 200.0], [340.0, 200.0], [340.0, 220.0], [300.0, 220.0]])
    assert found[0].quad_en == pytest.approx(image_to_ground(CAMERA, pose, corners), abs=1e-3)
    assert found[0].gsd_m == pytest.approx(gsd_m(CAMERA, pose, (320.0, 210.0)), rel=1e-6)
    assert found[1].center_en[0] == pytest.approx(found[0].center_en[0] + 5.0, abs=1e-3)  # the camera moved 5 m east
    assert set(seconds) >= {"georeference", "detect"}


def test_frames_that_cannot_be_georeferenced_are_skipped_with_their_detections():
    rows = [level_row(0, 0.0, 0.0), TelemetryRow(1, 1.0, None, None, 60.0, 0.0)]
    flight = Flight(Path("nowhere"), CAMERA, 1.0, "test", "", tuple(rows))
    box = Detection((300.0, 200.0, 340.0, 220.0), 0.9, "car")
    source = ListedDetections({frame_name(0): [box], frame_name(1): [box]})
    georefs, found, _ = ground_detections(flight, Georeferencer("telemetry", CAMERA, ORIGIN), source, progress=False)
    assert [g.ok for g in georefs] == [True, False]
    assert [d.frame for d in found] == [0]


# -- support: a false detection comes once, a parked car in most frames over it ----------------


def _identity(members: tuple[int, ...], e: float, n: float) -> GroundIdentity:
    quad = np.array([[e - 0.9, n + 2.25], [e + 0.9, n + 2.25], [e + 0.9, n - 2.25], [e - 0.9, n - 2.25]])
    return GroundIdentity(members, np.array([e, n]), quad, 4.5, 1.8, 0.0)


@pytest.fixture
def five_frames():
    """Five level frames 5 m apart, each seeing ±42 m east and ±31 m north of its centre."""
    return [from_telemetry(level_row(i, 5.0 * i, 0.0), CAMERA, ORIGIN) for i in range(5)]


def test_sightings_in_view_count_the_frames_that_had_a_point_well_inside(five_frames):
    half_width = 60.0 * CAMERA.cx / CAMERA.fx  # 42 m
    edge = 20.0 + half_width - 3.0  # 3 m (23 px) inside the last frame's right edge, outside the others
    points = np.array([[10.0, 0.0], [-half_width + 1.0, 0.0], [200.0, 0.0], [edge, 0.0]])
    counts = sightings_in_view(five_frames, points, CAMERA.width, CAMERA.height, margin_px=0.0)
    assert counts.tolist() == [5, 1, 0, 1]
    assert sightings_in_view(five_frames, points, CAMERA.width, CAMERA.height, 20.0).tolist() == [5, 0, 0, 1]
    assert sightings_in_view(five_frames, points, CAMERA.width, CAMERA.height, 30.0).tolist() == [5, 0, 0, 0]

def test_a_frame_that_failed_does_not_count_as_having_seen_anything(five_frames):
    georefs = five_frames[:4] + [from_telemetry(TelemetryRow(4, 4.0), CAMERA, ORIGIN)]
    assert sightings_in_view(georefs, np.array([[10.0, 0.0]]), 640, 480, 30.0).tolist() == [4]


def test_supported_drops_a_one_off_detection_and_keeps_a_car_seen_in_most_frames(five_frames):
    car = _identity((0, 1, 3, 4), 10.0, 0.0)        # detected in 4 of the 5 frames over it
    false = _identity((2,), 12.0, 8.0)              # detected once, in view 5 times
    kept = supported([car, false], five_frames, CAMERA, MappingConfig())
    assert kept == [car]


def test_supported_honours_min_detections_and_min_support(five_frames):
    pair = _identity((0, 1), 10.0, 0.0)  # 2 of 5 frames: 0.4
    assert supported([pair], five_frames, CAMERA, MappingConfig(min_support=0.4)) == [pair]
    assert supported([pair], five_frames, CAMERA, MappingConfig(min_support=0.5)) == []
    assert supported([pair], five_frames, CAMERA, MappingConfig(min_support=0.1, min_detections=3)) == []
    assert supported([], five_frames, CAMERA, MappingConfig()) == []


@pytest.mark.parametrize("members, k, expected", [
    (tuple(range(10)), 4, [0, 3, 6, 9]),
    ((2, 5, 8), 4, [2, 5, 8]),
    ((7,), 4, [7]),
    ((1, 2, 3, 4, 5), 1, [1]),
    (tuple(range(0, 40, 2)), 3, [0, 20, 38]),
])
def test_spread_views_takes_up_to_k_members_evenly_over_the_flight(members, k, expected):
    assert spread_views(members, k) == expected


@pytest.mark.parametrize("kwargs", [{"iou_threshold": 0.0}, {"iou_threshold": 1.2}, {"min_detections": 0},
                                    {"views_per_identity": 0}])
def test_mapping_config_rejects_bad_values(kwargs):
    with pytest.raises(InputError):
        MappingConfig(**kwargs)


# -- a whole mapping flight --------------------------------------------------------------------


def test_map_flight_writes_a_dictionary_that_validates(mapped, mapping_flight):
    result, path = mapped
    validate(result.dictionary.to_json())
    loaded = IdentityDictionary.load(path)
    assert loaded.to_json() == result.dictionary.to_json()
    source = loaded.source
    assert source["georef"] == "telemetry" and source["map"] is None
    assert source["flight"] == mapping_flight.name  # the folder's name, not a path of the mapping machine
    assert source["frames"] == source["registered_frames"] == len(Flight.open(mapping_flight).telemetry)
    assert source["altitude_m"] == pytest.approx(MAPPING_FLIGHT.altitude_m, abs=2.0)
    assert loaded.detector["name"] == "file"
    assert loaded.association["iou_threshold"] == MappingConfig().iou_threshold


def test_map_flight_finds_about_one_identity_per_car_seen(mapped, mapping_flight, pipeline_world):
    result, _ = mapped
    labels = json.loads((mapping_flight / "labels.json").read_text())
    seen = {box["car_id"] for boxes in labels.values() for box in boxes if box["visible"] >= 0.999}
    identities = result.dictionary.identities
    assert abs(len(identities) - len(seen)) <= 0.25 * len(seen), (len(identities), len(seen))
    # and they are where cars are: telemetry georeferencing is as good as the GPS (1-3 m)
    world = load_world(pipeline_world)
    frame = result.dictionary.local_frame()
    cars = np.column_stack(frame.to_enu(*world.frame.to_latlon(np.array([c.e for c in world.cars]),
                                                               np.array([c.n for c in world.cars]))))
    lat, lon = result.dictionary.centers_latlon().T
    centres = np.column_stack(frame.to_enu(lat, lon))
    nearest = np.min(np.linalg.norm(centres[:, None] - cars[None], axis=2), axis=1)
    assert np.mean(nearest < 3.5) >= 0.8, np.round(nearest, 1)
    for ident in identities:
        assert 3.0 < ident.length_m < 7.5 and 1.2 < ident.width_m < ident.length_m
        frames = [d.frame for d in ident.detections]
        assert frames == sorted(frames) and len(set(frames)) == len(frames)  # one sighting per frame


def test_map_flight_encodes_only_the_spread_views(mapped):
    result, _ = mapped
    views = MappingConfig().views_per_identity
    dim = result.dictionary.descriptor_dim
    encoded = 0
    for ident, ground in zip(result.dictionary.identities, result.identities):
        with_descriptor = [k for k, d in enumerate(ident.detections) if d.descriptor is not None]
        assert len(ident.detections) == len(ground.members)
        assert with_descriptor == spread_views(tuple(range(len(ident.detections))), views)
        for k in with_descriptor:
            vector = ident.detections[k].descriptor
            assert vector.shape == (dim,) and np.linalg.norm(vector) == pytest.approx(1.0, abs=1e-3)
        encoded += len(with_descriptor)
    vectors, owners = result.dictionary.descriptors()
    assert len(vectors) == len(owners) == encoded == result.summary()["encoded_views"]
    assert encoded < sum(len(i.detections) for i in result.dictionary.identities)  # some are not encoded


def test_map_flight_summary_adds_up(mapped):
    result, _ = mapped
    summary = result.summary()
    assert summary["frames"] == summary["registered_frames"] > 0 and summary["skipped_frames"] == {}
    assert summary["identities"] == len(result.dictionary.identities) > 0
    members = sum(len(i.members) for i in result.identities)
    assert summary["avg_detections"] == pytest.approx(members / summary["identities"], abs=0.01)
    assert summary["detections"] == len(result.detections) >= members
    assert {"georeference", "detect", "associate", "crop", "fit", "encode"} <= set(summary["stage_seconds"])


def test_map_flight_with_no_cars_is_an_input_error(mapping_flight):
    flight = Flight.open(mapping_flight)
    georef = Georeferencer("telemetry", flight.camera, LocalFrame(*next((r.lat, r.lon) for r in flight.telemetry)))
    with pytest.raises(InputError, match="no cars were found"):
        map_flight(flight, georef, ListedDetections({}), progress=False)
