from collections import Counter

import numpy as np

from keyregion.sim.scene import (CAR_COLORS, axes, generate_scene, heading_of, park_cars, rect_corners, scene_from_json,
                                  scene_to_json)


def test_scene_layout_is_deterministic_and_round_trips_through_json():
    a = generate_scene(np.random.default_rng(5))
    b = generate_scene(np.random.default_rng(5))
    assert a == b
    assert scene_from_json(scene_to_json(a)) == a


def test_parked_cars_follow_the_real_world_colour_mix():
    scene = generate_scene(np.random.default_rng(1))
    cars = park_cars(np.random.default_rng(2), scene.lots, 0.7)
    assert len(cars) > 200
    share = Counter(c.color for c in cars)
    neutral = sum(share[c] for c in ("white", "black", "grey", "silver")) / len(cars)
    assert 0.65 < neutral < 0.85  # mostly white, black, grey and silver, as on real roads
    assert set(share) <= set(CAR_COLORS)


def test_cars_have_realistic_sizes_and_sit_in_stalls():
    scene = generate_scene(np.random.default_rng(1))
    cars = park_cars(np.random.default_rng(2), scene.lots, 0.7)
    lengths = np.array([c.length_m for c in cars])
    widths = np.array([c.width_m for c in cars])
    assert lengths.min() >= 3.9 and lengths.max() <= 6.0 and widths.min() >= 1.7 and widths.max() <= 2.15
    stalls = np.array([(s.e, s.n) for s in scene.stalls])
    nearest = np.array([np.min(np.hypot(*(stalls - (c.e, c.n)).T)) for c in cars])
    assert nearest.max() < 1.0
    ids = [c.id for c in cars]
    assert len(set(ids)) == len(ids)


def test_block_axes_rectangles_and_headings_agree():
    u, v = axes(30.0)
    assert round(heading_of(u), 9) == 60.0 and round(heading_of(v), 9) == 330.0  # v: u turned left
    corners = rect_corners((10.0, -5.0), (8.0, 2.0), 30.0)
    np.testing.assert_allclose(corners.mean(axis=0), (10.0, -5.0))
    np.testing.assert_allclose([np.linalg.norm(corners[1] - corners[0]), np.linalg.norm(corners[2] - corners[1])],
                               (8.0, 2.0))
    np.testing.assert_allclose((corners[1] - corners[0]) / 8.0, u)


def test_training_patches_are_deterministic_with_stalls_on_the_patch_and_unique_car_ids():
    from keyregion.bench.training import random_scene

    total_cars = 0
    for seed in range(12):
        scene, cars = random_scene(np.random.default_rng(seed), 60.0)
        assert (scene, cars) == random_scene(np.random.default_rng(seed), 60.0)
        assert all(abs(s.e) < 33.0 and abs(s.n) < 33.0 for s in scene.stalls)  # within 3 m of the 60 m patch
        assert len({c.id for c in cars}) == len(cars)
        total_cars += len(cars)
    assert total_cars > 100
