"""Shared fixtures: a small world and flight made once per test session (seconds, not minutes)."""

from __future__ import annotations

from pathlib import Path

import pytest

from keyregion.sim.fly import FlightConfig, simulate_flight
from keyregion.sim.world import WorldConfig, load_world, make_world, write_world

SMALL_WORLD = WorldConfig(seed=3, size_m=200.0, gsd_m=0.1, map_gsd_m=0.3)
SMALL_FLIGHT = FlightConfig(path="lawnmower", altitude_m=25.0, width=192, height=108, fps=1.0, speed_mps=12.0,
                            area_m=100.0, seed=4)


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
