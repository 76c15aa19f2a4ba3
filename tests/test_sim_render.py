"""The orthophoto renderer on tiny hand-built scenes: determinism, geometry, cars and shadows."""

from __future__ import annotations

import numpy as np
import pytest

from keyregion.sim.render import Light, draw_cars, render_day, render_ground, world_to_pixel
from keyregion.sim.scene import Building, Car, ParkingLot, Scene, Stall, Tree

GSD = 0.05
NOON_EAST = Light(90.0, 45.0, 1.0, (1.0, 1.0, 1.0), 0.6, 0.0)   # sun in the east: shadows fall west


def lot_scene(width: float = 20.0, height: float = 14.0) -> Scene:
    lot = ParkingLot((0.0, 0.0), (width - 2, height - 2), 0.0, (Stall(0.0, 0.0, 0.0),))
    return Scene(width, height, (), (lot,), (), ())


def red_car(heading: float = 0.0) -> Car:
    return Car(1, 0.0, 0.0, heading, "sedan", 4.7, 1.8, 1.45, "red", (150, 22, 26))


def region(image: np.ndarray, scene: Scene, e0: float, e1: float, n0: float, n1: float) -> np.ndarray:
    (c0, c1), (r1, r0) = world_to_pixel([e0, e1], [n0, n1], scene.width_m, scene.height_m, GSD)
    return image[int(r0):int(r1), int(c0):int(c1)].astype(float)


def test_same_seed_gives_identical_bytes_and_another_seed_does_not():
    scene = Scene(16.0, 12.0, (), lot_scene(16, 12).lots, (), (Tree(-5.0, 3.0, 2.0, 6.0),))
    a = render_day(scene, [red_car(30.0)], NOON_EAST, GSD, seed=4)
    b = render_day(scene, [red_car(30.0)], NOON_EAST, GSD, seed=4)
    c = render_day(scene, [red_car(30.0)], NOON_EAST, GSD, seed=5)
    assert a.tobytes() == b.tobytes()
    assert a.tobytes() != c.tobytes()


@pytest.mark.parametrize("gsd", [0.02, 0.05, 0.15])
def test_image_size_is_world_size_over_gsd(gsd):
    scene = lot_scene(12.0, 9.0)
    image = render_ground(scene, NOON_EAST, gsd, seed=0)
    assert image.shape == (round(9.0 / gsd), round(12.0 / gsd), 3) and image.dtype == np.uint8


def test_world_to_pixel_maps_world_corners_to_image_corners():
    col, row = world_to_pixel(np.array([-10.0, 10.0, 10.0, -10.0]), np.array([7.0, 7.0, -7.0, -7.0]), 20.0, 14.0, GSD)
    np.testing.assert_allclose(col, [0, 400, 400, 0])
    np.testing.assert_allclose(row, [0, 0, 280, 280])
    centre = world_to_pixel(-10.0 + GSD / 2, 7.0 - GSD / 2, 20.0, 14.0, GSD)
    np.testing.assert_allclose(centre, (0.5, 0.5))


@pytest.mark.parametrize("heading", [0.0, 37.0, 90.0])
def test_car_paint_dominates_its_footprint_and_not_its_surroundings(heading):
    scene = lot_scene()
    image = render_ground(scene, NOON_EAST, GSD, seed=1)
    draw_cars(image, [red_car(heading)], NOON_EAST, GSD, scene.width_m, scene.height_m)
    redness = image[..., 0].astype(float) - image[..., 1]
    col, row = np.meshgrid(np.arange(image.shape[1]) + 0.5, np.arange(image.shape[0]) + 0.5)
    e, n = col * GSD - scene.width_m / 2, scene.height_m / 2 - row * GSD
    h = np.radians(heading)
    along, across = e * np.sin(h) + n * np.cos(h), e * np.cos(h) - n * np.sin(h)
    inside = (np.abs(along) < 2.2) & (np.abs(across) < 0.8)
    outside = (np.abs(along) > 3.0) | (np.abs(across) > 1.6)
    assert np.mean(redness[inside] > 40) > 0.6        # paint, not glass, covers most of the top
    assert np.mean(redness[outside] > 40) < 0.001


def test_car_shadow_falls_on_the_side_away_from_the_sun():
    scene = lot_scene()
    for sun_az, dark_side in ((90.0, "west"), (270.0, "east")):
        light = Light(sun_az, 40.0, 1.0, (1.0, 1.0, 1.0), 0.6, 0.0)
        image = render_ground(scene, light, GSD, seed=2)
        draw_cars(image, [red_car(0.0)], light, GSD, scene.width_m, scene.height_m)
        west = region(image, scene, -2.3, -1.2, -1.5, 1.5).mean()
        east = region(image, scene, 1.2, 2.3, -1.5, 1.5).mean()
        darker, lighter = (west, east) if dark_side == "west" else (east, west)
        assert darker < 0.7 * lighter


def test_white_car_is_not_blown_out_and_black_car_shows_its_glass():
    scene = lot_scene()
    image = render_ground(scene, NOON_EAST, GSD, seed=3)
    white = Car(2, -4.0, 0.0, 0.0, "suv", 4.8, 1.9, 1.75, "white", (232, 233, 230))
    black = Car(3, 4.0, 0.0, 0.0, "sedan", 4.7, 1.8, 1.45, "black", (22, 23, 26))
    draw_cars(image, [white, black], NOON_EAST, GSD, scene.width_m, scene.height_m)
    top = region(image, scene, -4.6, -3.4, -2.2, 2.2)
    assert 200 < np.median(top) and np.mean(top == 255) < 0.05     # white roof and hood, grey glass
    car = region(image, scene, 3.6, 4.4, -2.2, 2.2).mean(axis=(1, 2))   # a profile nose to tail
    assert car.max() - car.min() > 8


def test_building_shadow_moves_with_the_sun_azimuth():
    building = Building(((-3.0, -3.0), (3.0, -3.0), (3.0, 3.0), (-3.0, 3.0)), 6.0, "membrane", ((0.0, 0.0),))
    scene = Scene(24.0, 24.0, (), (), (building,), ())
    brightness = {}
    for az in (90.0, 270.0):
        image = render_ground(scene, Light(az, 45.0, 1.0, (1.0, 1.0, 1.0), 0.6, 0.0), GSD, seed=0)
        west, east = region(image, scene, -8.0, -4.0, -2.0, 2.0), region(image, scene, 4.0, 8.0, -2.0, 2.0)
        brightness[az] = (west.mean(), east.mean())
    (west_am, east_am), (west_pm, east_pm) = brightness[90.0], brightness[270.0]
    assert west_am < 0.7 * east_am and east_pm < 0.7 * west_pm


def test_light_round_trips_through_json():
    light = Light(140.0, 58.0, 0.95, (0.96, 1.0, 1.05), 0.45, 0.18)
    assert Light.from_json(light.to_json()) == light
