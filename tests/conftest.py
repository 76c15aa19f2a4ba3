"""Shared fixtures: a small world and flight made once per test session (seconds, not minutes)."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from keyregion.sim.fly import FlightConfig, simulate_flight
from keyregion.sim.world import WorldConfig, load_world, make_world, write_world

SMALL_WORLD = WorldConfig(seed=3, size_m=200.0, gsd_m=0.1, map_gsd_m=0.3)
SMALL_FLIGHT = FlightConfig(path="lawnmower", altitude_m=25.0, width=192, height=108, fps=1.0, speed_mps=12.0,
                            area_m=100.0, seed=4)


@pytest.fixture(scope="session", autouse=True)
def private_cache(tmp_path_factory) -> Path:
    """A cache of the session's own (ONNX exports of the encoders), never the user's ~/.cache."""
    folder = tmp_path_factory.mktemp("cache")
    os.environ["XDG_CACHE_HOME"] = str(folder)
    return folder


@pytest.fixture(scope="session")
def small_world(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("world") / "w"
    write_world(make_world(SMALL_WORLD), out, progress=False)
    return out


@pytest.fixture(scope="session")
def small_flight(small_world, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("flight") / "f"
    simulate_flight(load_world(small_world), SMALL_FLIGHT, out, progress=False)
    return out


DETECT_FLIGHT = FlightConfig(path="lawnmower", altitude_m=30.0, width=384, height=216, fps=1.0, speed_mps=15.0,
                             area_m=110.0, seed=5)  # 0.11 m/px, inside the built-in detector's range


@pytest.fixture(scope="session")
def detect_flight(small_world, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("detect") / "f"
    simulate_flight(load_world(small_world), DETECT_FLIGHT, out, progress=False)
    return out


# -- a mapping flight and a localization flight over one parking lot (kr-map / kr-locate tests) --

PIPELINE_WORLD = WorldConfig(seed=3, size_m=160.0, gsd_m=0.1, map_gsd_m=0.3)  # one lot of 33 cars near the centre
MAPPING_FLIGHT = FlightConfig(path="lawnmower", altitude_m=35.0, width=256, height=144, fps=1.0, speed_mps=6.0,
                              area_m=60.0, seed=1)  # 37 frames, each car in view 3-4 times
LOCATE_FLIGHT = FlightConfig(path="lawnmower", altitude_m=35.0, width=256, height=144, fps=1.0, speed_mps=10.0,
                             area_m=50.0, seed=2)  # 18 frames: another, faster path; other sensor noise
DETECTIONS = "labels-as-detections.json"
TINY_ENCODER = {"n_letters": 4, "n_words": 8, "layers": ["conv3"], "max_samples": 500}


def labels_as_detections(flight: Path, min_visible: float = 0.999) -> Path:
    """The simulator's whole-car labels written as a detections file (the kr-detect format), so
    that a test of the pipeline needs no detector."""
    labels = json.loads((flight / "labels.json").read_text())
    doc = {name: [{"bbox_xyxy": box["bbox_xyxy"], "score": 1.0, "class": "car"} for box in boxes
                  if box["visible"] >= min_visible] for name, boxes in labels.items()}
    path = flight / DETECTIONS
    path.write_text(json.dumps(doc) + "\n")
    return path


@pytest.fixture(scope="session")
def pipeline_world(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("pipeline") / "world"
    write_world(make_world(PIPELINE_WORLD), out, progress=False)
    return out


@pytest.fixture(scope="session")
def mapping_flight(pipeline_world, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("pipeline") / "mapping"
    simulate_flight(load_world(pipeline_world), MAPPING_FLIGHT, out, progress=False)
    labels_as_detections(out)
    return out


@pytest.fixture(scope="session")
def locate_flight_folder(pipeline_world, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("pipeline") / "locate"
    simulate_flight(load_world(pipeline_world), LOCATE_FLIGHT, out, progress=False)
    labels_as_detections(out)
    return out


@pytest.fixture(scope="session")
def mapped(mapping_flight, tmp_path_factory):
    """map_flight on the mapping flight (telemetry georeferencing, label detections, a tiny
    encoder), and the dictionary saved: (MappingResult, path)."""
    from keyregion.detection.sources import FileDetections
    from keyregion.flight import Flight, frame_name
    from keyregion.georeference import flight_georeferencer
    from keyregion.mapping import MappingConfig, map_flight

    flight = Flight.open(mapping_flight)
    result = map_flight(flight, flight_georeferencer("telemetry", flight),
                        FileDetections(mapping_flight / DETECTIONS, [frame_name(r.frame) for r in flight.telemetry]),
                        MappingConfig(encoder=TINY_ENCODER), progress=False)
    path = tmp_path_factory.mktemp("pipeline") / "mapped.json"
    result.dictionary.save(path)
    return result, path
