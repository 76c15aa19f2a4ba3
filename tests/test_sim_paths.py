import numpy as np
import pytest

from keyregion.sim.paths import PATHS, lawnmower_waypoints, make_path

AREA = (-150.0, -100.0, 150.0, 100.0)


@pytest.mark.parametrize("kind", PATHS)
def test_paths_stay_inside_their_area(kind):
    path = make_path(kind, AREA, 60.0, np.random.default_rng(0))
    e, n = path.points[:, 0], path.points[:, 1]
    assert e.min() >= AREA[0] - 1e-6 and e.max() <= AREA[2] + 1e-6
    assert n.min() >= AREA[1] - 1e-6 and n.max() <= AREA[3] + 1e-6
    assert path.length_m > 300


def test_lawnmower_lines_cover_the_area_at_the_requested_spacing():
    waypoints = lawnmower_waypoints(AREA, 60.0)
    lines_n = np.unique(waypoints[:, 1])
    assert lines_n.min() == pytest.approx(AREA[1]) and lines_n.max() == pytest.approx(AREA[3])
    assert np.diff(lines_n).max() <= 60.0
    assert set(np.unique(waypoints[:, 0])) == {AREA[0], AREA[2]}  # every line runs the whole width


def test_heading_follows_the_direction_of_travel():
    path = make_path("lawnmower", (-100.0, -10.0, 100.0, 10.0), 30.0, np.random.default_rng(0))
    _, headings = path.at(np.array([50.0]))
    assert headings[0] == pytest.approx(90.0, abs=0.1)  # first line flies east


def test_paper_setup_flies_the_papers_two_paths_at_its_heights():
    from keyregion.sim.fly import FEET
    from keyregion.sim.paper import paper_flights

    flights = paper_flights(with_blur=True)
    assert flights["fp1_300ft"].path == "lawnmower" and flights["fp1_300ft"].altitude_m == pytest.approx(300 * FEET)
    assert flights["fp2_200ft"].path == flights["fp2_300ft"].path != "lawnmower"
    assert flights["fp2_200ft"].altitude_m == pytest.approx(200 * FEET)
    assert [flights[f"fp2_300ft_blur{k}"].blur for k in (3, 5, 7)] == [3, 5, 7]
    assert flights["fp2_300ft"].moved_fraction > 0  # later the same afternoon: a few cars moved
