"""Frame alignment (kr-mosaic): turns averaged over matched pairs outvote a wrong compass, and the
scale and shifts bring matched points together without collapsing the flight."""

import math

import numpy as np
import pytest

from keyregion.alignment import AlignConfig, average_turns, fit_corrections, offset_candidates, refusal, relative_turn
from keyregion.calibration import Consistency
from keyregion.errors import InputError


def _turn(points, rad, about):
    c, s = math.cos(rad), math.sin(rad)
    return (points - about) @ np.array([[c, -s], [s, c]]).T + about


def test_relative_turn_is_the_rotation_that_lays_one_set_onto_the_other():
    rng = np.random.default_rng(0)
    pts = rng.uniform(-10, 10, (50, 2))
    assert relative_turn(_turn(pts, 0.3, pts.mean(0)), pts) == pytest.approx(0.3, abs=1e-9)


def test_a_minority_whose_compass_is_half_a_turn_off_is_turned_back_and_the_rest_kept():
    # 9 frames in a chain, the last 3 logged 180 deg off (brighton-beach's reverse line): each pair
    # measures the true relative turn of what the photos show, plus 1 deg of noise
    wrong = np.array([0, 0, 0, 0, 0, 0, math.pi, math.pi, math.pi]) + np.radians([0, 1, -1, 2, 0, -2, 1, 0, -1])
    pairs = [(i, j, -(wrong[j] - wrong[i]) + math.radians(0.5 * (-1) ** i), 100.0)
             for i in range(9) for j in range(i + 1, min(i + 3, 9))]
    relative, parts = average_turns(9, pairs)
    assert sorted(parts[0]) == list(range(9))
    corrected = (wrong + relative + math.pi) % (2 * math.pi) - math.pi
    assert np.degrees(np.abs(corrected - np.median(corrected))).max() < 3.0
    first, second = offset_candidates(relative)  # the six agreeing compasses first, then the three
    turns = (relative + first + math.pi) % (2 * math.pi) - math.pi
    assert np.degrees(np.abs(turns[:6])).max() < 3.0 and np.all(np.degrees(np.abs(turns[6:])) > 175.0)
    assert abs(math.degrees((second - first) % (2 * math.pi)) - 180.0) < 3.0


def test_a_frame_in_no_pair_is_left_as_it_is():
    turns, parts = average_turns(3, [(0, 1, 0.2, 10.0)])
    assert turns[2] == 0.0 and parts == [[0, 1]]


def test_scale_and_shifts_bring_matched_points_together_where_gps_and_height_are_off():
    """A 3x3 block of overlapping frames whose logged height is 10 % high (every footprint 1.1x too
    big) and whose GPS wanders 2 m: the fit finds the scale and pulls the matched points together."""
    rng = np.random.default_rng(1)
    true_centres = np.array([[x, y] for y in (0.0, 25.0, 50.0) for x in (0.0, 20.0, 40.0)])
    logged_centres = true_centres + rng.normal(0, 2.0, true_centres.shape)
    matches = []
    for i in range(9):
        for j in range(i + 1, 9):
            if np.linalg.norm(true_centres[i] - true_centres[j]) > 36:
                continue
            ground = (true_centres[i] + true_centres[j]) / 2 + rng.uniform(-8, 8, (60, 2))
            # as the logs place them: about each frame's logged centre, 1.1x too far out
            gi = logged_centres[i] + 1.1 * (ground - true_centres[i])
            gj = logged_centres[j] + 1.1 * (ground - true_centres[j])
            matches.append((i, j, gi, gj))
    before = np.median([np.linalg.norm(gi - gj, axis=1).mean() for _, _, gi, gj in matches])
    scale, shifts, cost = fit_corrections(logged_centres, matches, np.zeros(9), AlignConfig())
    assert scale == pytest.approx(1 / 1.1, rel=0.02)
    after = [np.linalg.norm((logged_centres[i] + scale * (gi - logged_centres[i]) + shifts[i])
                            - (logged_centres[j] + scale * (gj - logged_centres[j]) + shifts[j]), axis=1).mean()
             for i, j, gi, gj in matches]
    assert before > 1.0 and np.median(after) < 0.1 * before
    # the flight as a whole stays where its GPS put it: the shifts average out
    assert np.linalg.norm(shifts.mean(axis=0)) < 1.0
    # turned half round, the same frames fit far worse: what tells a wrong compass for a whole line
    assert fit_corrections(logged_centres, matches, np.full(9, math.pi), AlignConfig())[2] > 10 * cost


@pytest.mark.parametrize("bad", [{"position_sigma_m": 0}, {"pair_matches": 0}, {"min_scale": 1.2}])
def test_bad_settings_are_refused(bad):
    with pytest.raises(InputError):
        AlignConfig(**bad)


def test_a_fit_at_the_edge_of_the_scale_search_or_no_closer_is_not_used():
    config = AlignConfig()
    before, closer = Consistency(100, 2.0, 4.0), Consistency(100, 0.2, 0.5)
    assert refusal(0.9, before, closer, config) == ""
    assert "edge" in refusal(config.min_scale, before, closer, config)
    assert "no closer" in refusal(0.9, closer, before, config)
