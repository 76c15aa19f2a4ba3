from collections import Counter

import numpy as np

from keyregion.sim.scene import CAR_COLORS, generate_scene, park_cars, scene_from_json, scene_to_json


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
