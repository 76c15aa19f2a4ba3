"""The track filter: real-time steps, honest coasting, gating and re-acquisition."""

from __future__ import annotations

import math

import numpy as np
import pytest

from keyregion.errors import InputError
from keyregion.filtering import FilterConfig, FilterState, Measurement, TrackFilter
from keyregion.geo import LocalFrame

V = np.array([6.0, -3.0])  # true velocity, m/s
P0 = np.array([20.0, 40.0])


def truth(t: float) -> np.ndarray:
    return P0 + V * t


def irregular_times(n: int, seed: int = 0) -> np.ndarray:
    return np.cumsum(np.random.default_rng(seed).uniform(0.3, 1.7, n))


def run(times, noise_m: float = 2.0, seed: int = 1, config: FilterConfig | None = None) -> list[FilterState]:
    rng = np.random.default_rng(seed)
    f = TrackFilter(config)
    states = []
    for t in times:
        e, n = truth(t) + rng.normal(0.0, noise_m, 2)
        states.append(f.step(float(t), Measurement(e, n, noise_m)))
    return states


def test_tracks_constant_velocity_target_with_irregular_dt_and_converges():
    times = irregular_times(200)
    states = run(times)
    assert all(s.status == "lock" and s.accepted for s in states)
    late = slice(30, None)
    err = [math.hypot(s.e - truth(t)[0], s.n - truth(t)[1]) for s, t in zip(states[late], times[late])]
    assert np.mean(err) < 2.0  # below the raw fix error (2.0 m per axis: ~2.5 m mean distance)
    v_err = [math.hypot(s.ve - V[0], s.vn - V[1]) for s in states[late]]
    assert np.mean(v_err) < 1.5
    assert all(s.sigma_m < 2.0 for s in states[late])


def test_time_step_comes_from_timestamps_so_dropped_frames_still_track():
    times = np.arange(1.0, 61.0, 1.0)
    kept = times[np.random.default_rng(5).random(times.size) > 0.5]  # about half the frames dropped
    f = TrackFilter()
    for t in kept:
        e, n = truth(t)
        state = f.step(float(t), Measurement(e, n, 0.5))
    assert state.ve == pytest.approx(V[0], abs=0.05) and state.vn == pytest.approx(V[1], abs=0.05)
    mean, _ = f.predict(kept[-1] + 2.5)
    assert np.allclose(mean, truth(kept[-1] + 2.5), atol=0.3)


def test_coasts_with_growing_sigma_then_nofix_after_coast_s():
    f = TrackFilter(FilterConfig(coast_s=3.0))
    for t in range(10):
        state = f.step(float(t), Measurement(*truth(t), 1.0, heading_deg=120.0))
    sigmas = []
    for t in (10.0, 11.0, 12.0):
        state = f.step(t, None)
        assert state.status == "coast" and not state.accepted and state.innovation_m is None
        assert state.heading_deg == 120.0
        assert np.allclose([state.e, state.n], truth(t), atol=0.5)  # dead reckoning on the velocity
        sigmas.append(state.sigma_m)
    assert sigmas[0] < sigmas[1] < sigmas[2]
    state = f.step(12.5, None)  # 3.5 s since the last lock
    assert state.status == "nofix"
    assert state.e is None and state.n is None and state.sigma_m is None and state.heading_deg is None


def test_nofix_before_the_first_fix_and_first_fix_locks():
    f = TrackFilter()
    assert f.step(0.0, None).status == "nofix"
    assert f.predict(1.0) is None
    state = f.step(1.0, Measurement(5.0, 6.0, 3.0))
    assert state.status == "lock" and state.innovation_m is None
    assert (state.e, state.n, state.ve, state.vn) == (5.0, 6.0, 0.0, 0.0)
    assert state.sigma_m == pytest.approx(3.0)


def test_gate_rejects_an_outlier_100_m_away_once_locked():
    f = TrackFilter()
    for t in range(15):
        f.step(float(t), Measurement(*truth(t), 1.5))
    outlier = Measurement(*(truth(15) + [100.0, 0.0]), 1.5)
    assert not f.accepts(15.0, outlier)
    state = f.step(15.0, outlier)
    assert not state.accepted and state.status == "coast"
    assert state.innovation_m == pytest.approx(100.0, abs=1.0)
    assert np.allclose([state.e, state.n], truth(15), atol=1.0)
    state = f.step(16.0, Measurement(*truth(16), 1.5))
    assert state.accepted and state.status == "lock"


def test_reacquires_after_persistent_rejection():
    f = TrackFilter(FilterConfig(reacquire_s=3.0, reacquire_fixes=0))
    for t in range(15):
        f.step(float(t), Measurement(*truth(t), 1.5))

    def jumped(t: float) -> np.ndarray:  # the fixes say the vehicle is elsewhere from t=15 on
        return truth(t) + [150.0, 80.0]

    for t in (15.0, 16.0, 17.0):
        assert not f.step(t, Measurement(*jumped(t), 1.5)).accepted
    state = f.step(18.0, Measurement(*jumped(18.0), 1.5))  # rejected for 3 s: start again here
    assert state.accepted and state.status == "lock"
    assert (state.e, state.n) == tuple(jumped(18.0))
    assert f.step(19.0, Measurement(*jumped(19.0), 1.5)).accepted


def coast_through_a_turn(f: TrackFilter) -> list[tuple[float, np.ndarray]]:
    """10 frames/s north at 20 m/s, then frames lost while the vehicle turns east: the
    fixes after the gap, (time, true position), that the constant-velocity prediction misses."""
    for k in range(15):
        f.step(k / 10, Measurement(0.0, 2.0 * k, 0.4))
    corner = np.array([0.0, 28.0])
    return [(k / 10, corner + [2.0 * (k - 14), 0.0]) for k in range(22, 30)]


def test_fixes_that_agree_with_each_other_restart_a_track_that_coasted_through_a_turn():
    f = TrackFilter()
    after = coast_through_a_turn(f)
    states = [f.step(t, Measurement(*p, 0.4)) for t, p in after]
    assert [s.accepted for s in states[:2]] == [False, False]   # 16 m and more off the prediction
    assert all(s.accepted for s in states[2:])                  # the third agrees with the first two
    assert np.allclose([states[-1].e, states[-1].n], after[-1][1], atol=0.5)
    assert states[-1].ve == pytest.approx(20.0, abs=2.0)        # the new track knows its velocity


def test_scattered_wrong_fixes_never_restart_the_track_before_reacquire_s():
    f = TrackFilter()
    for t in range(15):
        f.step(float(t), Measurement(*truth(t), 1.5))
    wrong = [[150.0, 80.0], [-120.0, 60.0], [90.0, -140.0], [-60.0, -110.0]]
    for k, offset in enumerate(wrong):
        state = f.step(15.0 + k * 0.5, Measurement(*(truth(15.0 + k * 0.5) + offset), 1.5))
        assert not state.accepted and state.status == "coast"
    assert np.allclose([state.e, state.n], truth(16.5), atol=2.0)


def test_min_gate_radius_accepts_near_fixes_of_an_overconfident_filter():
    f = TrackFilter(FilterConfig(min_gate_m=10.0, accel_sigma_mps2=0.01))
    for t in range(50):
        f.step(float(t), Measurement(*truth(t), 0.1))
    assert f.accepts(50.0, Measurement(*(truth(50) + [6.0, 0.0]), 0.1))
    assert not f.accepts(50.0, Measurement(*(truth(50) + [12.0, 0.0]), 0.1))


def test_predict_does_not_change_the_filter():
    f = TrackFilter()
    for t in range(5):
        f.step(float(t), Measurement(*truth(t), 1.0))
    before = f.predict(4.0)
    f.predict(9.0)
    after = f.predict(4.0)
    assert np.array_equal(before[0], after[0]) and np.array_equal(before[1], after[1])
    assert before[1].shape == (2, 2)


@pytest.mark.parametrize("t", [3.0, 2.0, float("nan")])
def test_non_increasing_time_is_an_input_error(t):
    f = TrackFilter()
    f.step(3.0, Measurement(0.0, 0.0, 1.0))
    with pytest.raises(InputError, match="time_s"):
        f.step(t, None)


def test_reset_forgets_the_track():
    f = TrackFilter()
    f.step(5.0, Measurement(0.0, 0.0, 1.0))
    f.reset()
    assert f.step(1.0, None).status == "nofix"


@pytest.mark.parametrize("kwargs", [{"coast_s": -1.0}, {"gate_chi2": 0.0}, {"accel_sigma_mps2": float("nan")},
                                    {"min_gate_m": float("inf")}, {"reacquire_s": "3"},
                                    {"reacquire_fixes": 1}, {"reacquire_fixes": 2.5}])
def test_bad_config_is_an_input_error(kwargs):
    with pytest.raises(InputError):
        FilterConfig(**kwargs)


@pytest.mark.parametrize("gate_chi2, accepted", [(FilterConfig().gate_chi2, False), (math.inf, True)])
def test_gate_can_be_turned_off(gate_chi2, accepted):
    f = TrackFilter(FilterConfig(gate_chi2=gate_chi2))
    for t in (0.0, 1.0, 2.0):
        f.step(t, Measurement(0.0, 0.0, 1.0))
    state = f.step(3.0, Measurement(400.0, 0.0, 1.0))  # a jump no drone makes in a second
    assert (state.e > 100.0) == accepted


@pytest.mark.parametrize("args", [(0.0, 0.0, 0.0), (0.0, float("inf"), 1.0), (0.0, 0.0, -1.0)])
def test_bad_measurement_is_an_input_error(args):
    with pytest.raises(InputError):
        Measurement(*args)


def test_state_becomes_a_track_point_in_wgs84():
    local = LocalFrame(40.0, -83.0)
    f = TrackFilter()
    point = f.step(1.0, Measurement(100.0, 0.0, 2.0, heading_deg=90.0)).to_track_point(7, local, alt_m=60.0,
                                                                                       matches=9, inliers=6)
    assert (point.frame, point.status, point.matches, point.inliers, point.alt_m) == (7, "lock", 9, 6, 60.0)
    assert point.lat == pytest.approx(40.0, abs=1e-5) and point.lon > -83.0
    assert point.heading_deg == 90.0 and point.sigma_m == pytest.approx(2.0)
    empty = TrackFilter().step(1.0, None).to_track_point(0, local)
    assert empty.status == "nofix" and empty.lat is None


def test_velocity_sigma_starts_at_its_prior_and_shrinks_with_fixes():
    """The track point's speed sigma is the filter's velocity covariance (GPS speed accuracy downstream)."""
    f, local = TrackFilter(), LocalFrame(40.0, -83.0)
    sigmas = [f.step(float(t), Measurement(10.0 * t, 0.0, 1.5)).to_track_point(t, local).speed_sigma_mps
              for t in range(10)]
    assert sigmas[0] == pytest.approx(FilterConfig().init_velocity_sigma_mps)
    assert all(a > b for a, b in zip(sigmas[:3], sigmas[1:4])) and sigmas[-1] < 2.5
    coasting = f.step(12.0, None)
    assert coasting.status == "coast" and coasting.speed_sigma_mps > sigmas[-1]


def _locked(seconds: int = 15, config: FilterConfig | None = None) -> TrackFilter:
    f = TrackFilter(config)
    for t in range(seconds):
        f.step(float(t), Measurement(*truth(t), 1.5, heading_deg=30.0))
    return f


def test_a_trusted_fix_outside_the_gate_restarts_a_coasting_track_on_it():
    f = _locked()
    assert f.step(15.0, None).status == "coast"
    far = truth(16) + [100.0, -60.0]
    assert not f.accepts(16.0, Measurement(*far, 1.5, trusted=True))  # the gate alone would refuse it
    state = f.step(16.0, Measurement(*far, 1.5, heading_deg=200.0, trusted=True))
    assert state.accepted and state.status == "lock"
    assert (state.e, state.n) == tuple(far)
    assert (state.ve, state.vn) == (0.0, 0.0) and state.sigma_m == pytest.approx(1.5)  # a new track
    assert state.heading_deg == 200.0
    after = f.step(17.0, Measurement(*(far + [1.0, 0.5]), 1.5))  # and it follows the new track
    assert after.accepted and after.status == "lock"


def test_right_after_a_lock_a_trusted_fix_outside_the_gate_waits_for_the_next_frame():
    """Ten cars of the next row over can agree on a fix a row off: the prediction one frame old wins."""
    f = _locked()
    wrong = truth(15) + [0.0, 19.0]
    state = f.step(15.0, Measurement(*wrong, 1.0, trusted=True))
    assert not state.accepted and state.status == "coast"
    assert np.allclose([state.e, state.n], truth(15), atol=1.0)
    assert f.step(16.0, Measurement(*truth(16), 1.0, trusted=True)).status == "lock"   # the track goes on


def test_an_untrusted_fix_outside_the_gate_is_rejected_and_the_track_coasts():
    f = _locked()
    far = truth(15) + [100.0, -60.0]
    state = f.step(15.0, Measurement(*far, 1.5, heading_deg=200.0))
    assert not state.accepted and state.status == "coast"
    assert np.allclose([state.e, state.n], truth(15), atol=1.0)
    assert state.heading_deg == 30.0


def test_after_nofix_the_next_fix_starts_a_new_track_however_far_it_is():
    f = _locked(10, FilterConfig(coast_s=3.0))
    for t in (10.0, 11.0, 12.0):
        assert f.step(t, None).status == "coast"
    assert f.step(12.5, None).status == "nofix"  # 3.5 s since the last lock (t = 9)
    far = truth(14.0) + [500.0, 300.0]
    state = f.step(14.0, Measurement(*far, 2.0))
    assert state.accepted and state.status == "lock" and state.innovation_m is None
    assert (state.e, state.n) == tuple(far) and (state.ve, state.vn) == (0.0, 0.0)


def test_a_far_fix_while_still_coasting_is_gated_out():
    f = _locked(10, FilterConfig(coast_s=3.0))
    assert f.step(10.0, None).status == "coast"
    state = f.step(11.5, Measurement(*(truth(11.5) + [500.0, 300.0]), 2.0))  # 2.5 s since the last lock (t = 9)
    assert not state.accepted and state.status == "coast"
    assert state.innovation_m == pytest.approx(math.hypot(500.0, 300.0), abs=2.0)


def survey_turn() -> tuple[TrackFilter, list[tuple[float, np.ndarray, float]]]:
    """A locked track flying north at 12 m/s, 1 frame/s, and the frames of a right turn to the east
    (time, true position, the compass's turn since the frame before)."""
    f = TrackFilter()
    for k in range(8):
        f.step(float(k), Measurement(0.0, 12.0 * k, 0.4))
    return f, [(8.0, np.array([8.5, 90.0]), 90.0), (9.0, np.array([20.5, 90.0]), 0.0),
               (10.0, np.array([32.5, 90.0]), 0.0)]


def test_a_turn_the_compass_reports_widens_the_prediction_so_its_fixes_pass_the_gate():
    f, frames = survey_turn()
    states = [f.step(t, Measurement(*p, 0.4), turn_deg=turn) for t, p, turn in frames]
    assert all(s.accepted for s in states)
    assert np.allclose([states[-1].e, states[-1].n], frames[-1][1], atol=1.5)
    # not told, the constant-velocity prediction lands 10 m, then 27 m off: both fixes fail the gate
    f, frames = survey_turn()
    assert [f.step(t, Measurement(*p, 0.4)).accepted for t, p, _ in frames[:2]] == [False, False]


def test_the_turns_widening_follows_the_speed_before_it():
    f, _ = survey_turn()
    straight, turning = f.predict(8.0), f.predict(8.0, turn_deg=90.0)
    assert np.sqrt(straight[1][0, 0]) < 2.0
    assert np.sqrt(turning[1][0, 0]) == pytest.approx(12.0 * math.sqrt(2.0), rel=0.1)   # |v| · 2 sin(45°)
    assert np.allclose(straight[0], turning[0])                                          # the mean is not turned
