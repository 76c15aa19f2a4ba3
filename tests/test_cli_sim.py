"""kr-sim through its command line: contracts, determinism, and one-line errors with exit 2."""

import hashlib
import json
from dataclasses import replace

import numpy as np
import pytest

from keyregion.camera import Pose, ground_to_image_homography
from keyregion.cli.sim import main
from keyregion.evaluation import flight_cars
from keyregion.flight import Flight
from keyregion.geo import LocalFrame, ReferenceMap
from keyregion.sim.fly import simulate_flight
from keyregion.sim.world import load_world

from .conftest import SMALL_FLIGHT, SMALL_WORLD

WORLD_ARGS = ["--seed", str(SMALL_WORLD.seed), "--size-m", str(SMALL_WORLD.size_m), "--gsd", str(SMALL_WORLD.gsd_m),
              "--map-gsd", str(SMALL_WORLD.map_gsd_m), "-q"]


def run(argv, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return exit_info.value.code, out, err


def digest(path):
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_world_command_writes_map_and_scene_truth(tmp_path, capsys):
    code, out, _ = run(["world", tmp_path / "w", *WORLD_ARGS, "--json"], capsys)
    assert code == 0
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["cars"] > 20
    doc = json.loads((tmp_path / "w" / "world.json").read_text())
    for car in doc["cars"]:
        assert {"id", "lat", "lon", "length_m", "width_m", "heading_deg", "color"} <= set(car)
    flight_day = {(round(c["e"]), round(c["n"]), c["color"]) for c in doc["cars"]}
    map_day = {(round(c["e"]), round(c["n"]), c["color"]) for c in doc["reference_cars"]}
    assert len(flight_day & map_day) < 0.5 * len(flight_day)  # another day, mostly other cars
    assert doc["light"]["sun_azimuth_deg"] != doc["reference_light"]["sun_azimuth_deg"]
    ref = ReferenceMap.open(tmp_path / "w" / "map.tif")
    centre = SMALL_WORLD.size_m / 2 / SMALL_WORLD.map_gsd_m  # the world origin, in map pixels
    lat, lon = ref.pixel_to_latlon(centre, centre)
    assert lat == pytest.approx(SMALL_WORLD.lat, abs=1e-7) and lon == pytest.approx(SMALL_WORLD.lon, abs=1e-7)
    assert ref.gsd_m == pytest.approx(SMALL_WORLD.map_gsd_m, rel=1e-6)


def test_same_seed_gives_the_same_world_bytes(small_world, tmp_path, capsys):
    code, _, _ = run(["world", tmp_path / "again", *WORLD_ARGS], capsys)
    assert code == 0
    for name in ("world.json", "ground.tif", "map.tif", "map_same_day.tif"):
        assert digest(tmp_path / "again" / name) == digest(small_world / name), name


def test_same_seed_gives_the_same_flight_bytes(small_world, small_flight, tmp_path):
    simulate_flight(load_world(small_world), SMALL_FLIGHT, tmp_path / "again", progress=False)
    for name in ("telemetry.csv", "truth.csv", "frames/000000.jpg", "frames/000003.jpg"):
        assert digest(tmp_path / "again" / name) == digest(small_flight / name), name


def test_frames_show_the_cars_where_the_camera_model_puts_them(small_world, tmp_path):
    """Render → project closes the loop: car centres land on car paint, not on the lot."""
    world = load_world(small_world)
    config = replace(SMALL_FLIGHT, attitude_jitter_deg=0.0, noise_sigma=0.0)
    simulate_flight(world, config, tmp_path / "f", progress=False)
    flight = Flight.open(tmp_path / "f")
    hits, misses = [], []
    for row in flight.truth():
        image = flight.read_frame(row.frame).astype(float)
        e, n = world.frame.to_enu(row.lat, row.lon)
        h = ground_to_image_homography(flight.camera, Pose(e, n, row.alt_m, row.heading_deg))
        for car in world.cars:
            for offset, bucket in ((0.0, hits), (4.0, misses)):
                p = h @ np.array([car.e + offset, car.n + offset, 1.0])
                u, v = p[:2] / p[2]
                if 3 <= u < flight.camera.width - 3 and 3 <= v < flight.camera.height - 3:
                    patch = image[int(v) - 1:int(v) + 2, int(u) - 1:int(u) + 2].reshape(-1, 3).mean(0)
                    bucket.append(np.abs(patch - np.array(car.rgb)).mean())
    assert len(hits) > 10
    assert np.median(hits) < 0.6 * np.median(misses)


def test_flight_command_writes_a_flight_folder_and_json_summary(small_world, tmp_path, capsys):
    code, out, err = run(["flight", small_world, tmp_path / "f", "--altitude-m", 25, "--width", 160, "--height", 90,
                          "--area-m", 30, "--speed", 8, "--blur", 7, "--moved", 0.1, "--gps-denied", "-q", "--json"],
                         capsys)
    assert code == 0, err
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["frames"] >= 3 and summary["cars_changed"] is True
    flight = Flight.open(tmp_path / "f")
    assert all(row.lat is None and row.lon is None for row in flight.telemetry)
    assert (tmp_path / "f" / "cars.json").is_file()


@pytest.mark.parametrize("argv, message", [
    (["flight", "{world}", "{out}", "--blur", "4"], "blur 4"),
    (["flight", "{world}", "{out}", "--altitude-ft", "300", "--altitude-m", "90"], "not both"),
    (["flight", "{missing}", "{out}"], "not a world folder"),
    (["flight", "{world}", "{out}", "--altitude-m", "400"], "too small"),
    (["flight", "{world}", "{out}", "--path", "spiral"], "spiral"),
    (["world", "{world}"], "already exists"),
    (["world", "{out}", "--size-m", "50"], "out of range"),
    (["city", "{out}", "--districts", "3"], "ROWSxCOLS"),
    (["city", "{out}", "--districts", "30x1"], "1 to 20 districts"),
    (["city", "{out}", "--district-m", "300"], "at least 400 m"),
])
def test_bad_arguments_exit_2_with_one_clear_line(argv, message, small_world, tmp_path, capsys):
    fill = {"world": small_world, "out": tmp_path / "out", "missing": tmp_path / "nowhere"}
    code, out, err = run([a.format(**fill) for a in argv], capsys)
    assert code == 2
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and message in lines[0], err
    assert "Traceback" not in err
    assert not (tmp_path / "out").exists()


def test_labels_give_each_visible_car_a_box_of_its_true_size(small_world, small_flight):
    world = load_world(small_world)
    flight = Flight.open(small_flight)
    labels = json.loads((small_flight / "labels.json").read_text())
    assert set(labels) == {p.name for p in (small_flight / "frames").iterdir()}
    cars = {c.id: c for c in world.cars}
    gsd = json.loads((small_flight / "flight.json").read_text())["frame_gsd_m"]
    sizes = []
    for boxes in labels.values():
        for box in boxes:
            x1, y1, x2, y2 = box["bbox_xyxy"]
            assert 0 <= x1 < x2 <= flight.camera.width and 0 <= y1 < y2 <= flight.camera.height
            if box["visible"] == 1.0:
                car = cars[box["car_id"]]
                sizes.append(max(x2 - x1, y2 - y1) / (car.length_m / gsd))
    assert len(sizes) > 10
    assert 0.8 < np.median(sizes) < 1.2  # the long side of the box is about the car's length


def test_a_flight_names_its_world_from_where_it_stands_not_where_it_was_staged(small_world, small_flight):
    """The flight is written in a staging folder one level deeper and then moved: the path is from its place."""
    cars, _ = flight_cars(small_flight)
    assert [c["id"] for c in cars] == [c.id for c in load_world(small_world).cars]


CITY_ARGS = ["--districts", "1x2", "--district-m", "400", "--fps", "0.1", "--gsd", "0.2", "--map-gsd", "0.4", "-q"]


def test_kr_sim_city_writes_districts_that_tile_a_grid_each_with_its_mapping_flight(tmp_path, capsys):
    code, out, err = run(["city", tmp_path / "c", *CITY_ARGS, "--json"], capsys)
    assert code == 0, err
    summary = json.loads(out.strip().splitlines()[-1])
    doc = json.loads((tmp_path / "c" / "city.json").read_text())
    assert doc["format"] == "keyregion-city" and [d["name"] for d in doc["districts"]] == ["r0c0", "r0c1"]
    assert summary["districts"] == 2 and summary["cars"] == sum(d["cars"] for d in doc["districts"]) > 100
    city = LocalFrame(doc["config"]["lat"], doc["config"]["lon"])
    centres = [city.to_enu(d["centre"]["lat"], d["centre"]["lon"]) for d in doc["districts"]]
    assert np.allclose(centres, [(-200.0, 0.0), (200.0, 0.0)], atol=0.01)   # side by side, no overlap
    layouts = set()
    for d, (e0, n0) in zip(doc["districts"], centres):
        world = load_world(tmp_path / "c" / d["world"])
        layouts.add(json.dumps([lot.center for lot in world.scene.lots]))
        (flight_dir,) = d["flights"]
        flight = Flight.open(tmp_path / "c" / flight_dir)
        e, n = city.to_enu(np.array([r.lat for r in flight.telemetry]), np.array([r.lon for r in flight.telemetry]))
        assert np.all(np.abs(e - e0) < 200.0) and np.all(np.abs(n - n0) < 200.0)   # flown over its own district
    assert len(layouts) == 2   # every district has a layout of its own
    assert (tmp_path / "c" / "preview.png").stat().st_size > 10_000


def test_the_same_city_config_gives_the_same_bytes(tmp_path, capsys):
    for name in ("a", "b"):
        assert run(["city", tmp_path / name, *CITY_ARGS, "--districts", "1x1", "--flights", "0"], capsys)[0] == 0
    assert digest(tmp_path / "a" / "r0c0" / "world" / "map.tif") == digest(tmp_path / "b" / "r0c0" / "world" / "map.tif")
    doc_a, doc_b = (json.loads((tmp_path / n / "city.json").read_text()) for n in ("a", "b"))
    assert doc_a == doc_b
