"""Visual odometry between consecutive frames, and the filter's displacement measurement."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from keyregion.errors import InputError
from keyregion.filtering import Displacement, FilterConfig, Measurement, TrackFilter
from keyregion.flight import Flight, read_truth
from keyregion.geo import LocalFrame
from keyregion.odometry import OdometryConfig, VisualOdometry


@pytest.fixture(scope="module")
def flight_and_truth(locate_flight_folder):
    flight = Flight.open(locate_flight_folder)
    truth = read_truth(locate_flight_folder / "truth.csv")
    local = LocalFrame(truth[0].lat, truth[0].lon)
    return flight, truth, [np.array(local.to_enu(t.lat, t.lon)) for t in truth]


def test_odometry_measures_the_ground_motion_and_turn_between_consecutive_frames(flight_and_truth):
    flight, truth, en = flight_and_truth
    odometry = VisualOdometry(flight.camera)
    good = 0
    for i, row in enumerate(flight.telemetry):
        step = odometry.step(flight.read_frame(row.frame), row)
        if i == 0:
            assert not step.ok and step.reason == "first frame"
            continue
        if not step.ok:
            continue
        good += 1
        moved = np.array(step.displacement_en(truth[i - 1].heading_deg))
        assert np.hypot(*(moved - (en[i] - en[i - 1]))) < 1.2, (i, moved, en[i] - en[i - 1])
        turn = truth[i].heading_deg - truth[i - 1].heading_deg
        assert abs((step.turn_deg - turn + 180.0) % 360.0 - 180.0) < 1.0
    assert good >= 12   # of 17 frame pairs; the rest turn over bare grass or lose overlap


def test_odometry_refuses_frames_that_do_not_overlap(flight_and_truth):
    flight, _, _ = flight_and_truth
    rows = flight.telemetry
    odometry = VisualOdometry(flight.camera)
    odometry.step(flight.read_frame(rows[0].frame), rows[0])
    noise = np.random.default_rng(0).integers(0, 255, flight.read_frame(rows[1].frame).shape, np.uint8)
    step = odometry.step(noise, rows[1])
    assert not step.ok and step.reason


def test_odometry_turns_the_motion_by_the_heading_it_keeps(flight_and_truth):
    flight, truth, en = flight_and_truth
    rows = [dataclasses.replace(r, heading_deg=None) for r in flight.telemetry[:3]]   # no compass
    odometry = VisualOdometry(flight.camera)
    assert odometry.measure(flight.read_frame(rows[0].frame), rows[0]) is None
    assert odometry.measure(flight.read_frame(rows[1].frame), rows[1]) is None   # nothing gives a heading yet
    odometry.anchor(truth[1].heading_deg)
    d = odometry.measure(flight.read_frame(rows[2].frame), rows[2])
    assert d is not None and np.hypot(d.de - (en[2] - en[1])[0], d.dn - (en[2] - en[1])[1]) < 1.2
    assert odometry.heading_deg == pytest.approx(truth[2].heading_deg, abs=1.0)
    assert d.sigma_m >= OdometryConfig().sigma_floor_m


def _straight(track: TrackFilter, times, fixes: set[int], odometry: bool, speed=8.0, heading_deg=30.0):
    """A vehicle flying straight at `speed`: fixes at `fixes`, displacements every step when `odometry`."""
    psi = math.radians(heading_deg)
    ve, vn = speed * math.sin(psi), speed * math.cos(psi)
    states = []
    for i, t in enumerate(times):
        fix = Measurement(ve * t, vn * t, 0.5) if i in fixes else None
        step = Displacement(ve * (t - times[i - 1]), vn * (t - times[i - 1]), 0.3) if odometry and i else None
        states.append((track.step(t, fix, step), ve * t, vn * t))
    return states


def test_odometry_carries_the_track_through_ten_seconds_without_fixes():
    times = np.arange(0.0, 25.0, 1.0)
    fixes = {i for i in range(len(times)) if not 8 <= i < 18}   # fixes withheld from 8 s to 18 s
    with_odometry = _straight(TrackFilter(), times, fixes, odometry=True)
    coasting = _straight(TrackFilter(), times, fixes, odometry=False)
    gap = range(8, 18)
    assert all(with_odometry[i][0].status == "coast" and with_odometry[i][0].moved for i in gap)
    errors = [math.hypot(s.e - e, s.n - n) for s, e, n in (with_odometry[i] for i in gap)]
    assert max(errors) < 0.5
    sigmas = [with_odometry[i][0].sigma_m for i in gap]
    assert sigmas == sorted(sigmas)   # honest: the uncertainty grows while only odometry speaks
    assert coasting[17][0].status == "nofix"   # constant velocity alone gives up after coast_s


def test_odometry_alone_lapses_after_odometry_coast_s():
    times = np.arange(0.0, 12.0, 1.0)
    states = _straight(TrackFilter(FilterConfig(odometry_coast_s=5.0)), times, {0, 1}, odometry=True)
    assert [s.status for s, _, _ in states[2:7]] == ["coast"] * 5
    assert states[7][0].status == "nofix"


def test_a_displacement_against_the_predicted_motion_is_gated_out():
    track = TrackFilter()
    for t in range(6):
        track.step(float(t), Measurement(8.0 * t, 0.0, 0.3), Displacement(8.0, 0.0, 0.3) if t else None)
    state = track.step(6.0, None, Displacement(-8.0, 30.0, 0.3))   # matched on something else entirely
    assert not state.moved and state.e == pytest.approx(48.0, abs=0.5)
    state = track.step(7.0, None, Displacement(4.0, 6.0, 0.3))      # a sharp corner: within min_gate_m, taken
    assert state.moved and state.n > 4.0 and state.vn > 4.0          # the track turns with it


@pytest.mark.parametrize("field, value", [("de", math.nan), ("dn", math.inf), ("sigma_m", 0.0)])
def test_a_displacement_must_be_finite_with_a_positive_sigma(field, value):
    values = {"de": 1.0, "dn": 1.0, "sigma_m": 0.3, field: value}
    with pytest.raises(InputError, match=field):
        Displacement(**values)
