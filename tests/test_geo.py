import json

import cv2
import numpy as np
import pytest
from affine import Affine

from keyregion.geo import (
    LocalFrame,
    MapError,
    MercatorAnchor,
    ReferenceMap,
    bearing_deg,
    ground_distance_m,
    mercator_latlon,
    mercator_pixel,
    meters_per_pixel,
    turned,
    write_geotiff,
)

UTM_K0 = 0.9996  # UTM grid scale on the central meridian: ground = grid / k0


def _image(height: int = 300, width: int = 400) -> np.ndarray:
    return np.random.default_rng(0).integers(0, 256, size=(height, width, 3), dtype=np.uint8)


def test_local_frame_round_trip_is_sub_millimetre():
    frame = LocalFrame(40.0, -83.0)
    en = np.random.default_rng(0).uniform(-5000.0, 5000.0, size=(2, 1000))
    lat, lon = frame.to_latlon(*en)
    np.testing.assert_array_less(np.hypot(*(np.array(frame.to_enu(lat, lon)) - en)), 1e-3)


def test_local_frame_returns_floats_for_scalars_and_origin_is_zero():
    frame = LocalFrame(40.0, -83.0)
    e, n = frame.to_enu(40.0, -83.0)
    assert isinstance(e, float) and isinstance(n, float)
    assert abs(e) < 1e-9 and abs(n) < 1e-9


def test_local_frame_distances_and_headings_are_true_within_a_few_km():
    frame = LocalFrame(40.0, -83.0)
    lat, lon = frame.to_latlon(np.array([3000.0, -2000.0]), np.array([1000.0, -2500.0]))
    dist = ground_distance_m(40.0, -83.0, lat, lon)
    np.testing.assert_allclose(dist, np.hypot([3000.0, -2000.0], [1000.0, -2500.0]), rtol=1e-6)
    grid_heading = np.degrees(np.arctan2([3000.0, -2000.0], [1000.0, -2500.0])) % 360.0
    np.testing.assert_allclose(bearing_deg(40.0, -83.0, lat, lon), grid_heading, atol=1e-3)


def test_ground_distance_of_a_millidegree_of_latitude_is_about_111_m():
    assert ground_distance_m(40.0, -83.0, 40.001, -83.0) == pytest.approx(111.0, abs=0.5)
    many = ground_distance_m(40.0, -83.0, np.full(3, 40.001), np.full(3, -83.0))
    assert many.shape == (3,)


def test_bearing_is_clockwise_from_north_in_0_360():
    assert bearing_deg(40.0, -83.0, 40.01, -83.0) == pytest.approx(0.0, abs=1e-9)
    assert bearing_deg(40.0, -83.0, 40.0, -82.99) == pytest.approx(90.0, abs=0.01)
    assert bearing_deg(40.0, -83.0, 39.99, -83.0) == pytest.approx(180.0, abs=1e-9)
    assert bearing_deg(40.0, -83.0, 40.0, -83.01) == pytest.approx(270.0, abs=0.01)


def test_mercator_origin_is_centre_of_the_zoom_0_tile():
    assert mercator_pixel(0.0, 0.0, 0) == (128.0, 128.0)
    assert mercator_pixel(0.0, -180.0, 1) == (0.0, 256.0)
    assert meters_per_pixel(0.0, 0) == pytest.approx(156543.034, abs=1e-3)


def test_mercator_pixel_latlon_round_trip_is_sub_micropixel():
    rng = np.random.default_rng(0)
    lat, lon = rng.uniform(-85.0, 85.0, 500), rng.uniform(-180.0, 180.0, 500)
    px, py = mercator_pixel(lat, lon, 19)
    px2, py2 = mercator_pixel(*mercator_latlon(px, py, 19), 19)
    np.testing.assert_array_less(np.abs(np.concatenate([px2 - px, py2 - py])), 1e-6)


def test_mercator_anchor_grid_image_is_the_tile_block_around_the_centre():
    anchor = MercatorAnchor(40.0, -83.0, 18, grid=2)
    assert anchor.size == (5 * 256, 5 * 256)
    u, v = anchor.latlon_to_image(40.0, -83.0)
    assert 2 * 256 <= u < 3 * 256 and 2 * 256 <= v < 3 * 256  # inside the central tile
    px, py = mercator_pixel(40.0, -83.0, 18)
    assert (px - u) % 256 == 0 and (py - v) % 256 == 0  # image is aligned to the tile lattice
    np.testing.assert_allclose(anchor.image_to_latlon(u, v), (40.0, -83.0), atol=1e-12)


def test_mercator_anchor_without_grid_centres_the_anchor_point():
    anchor = MercatorAnchor(40.0, -83.0, 18)
    np.testing.assert_allclose(anchor.latlon_to_image(40.0, -83.0, 640, 480), (320.0, 240.0))
    with pytest.raises(ValueError, match="width and height"):
        anchor.latlon_to_image(40.0, -83.0)


def test_mercator_anchor_json_round_trip():
    anchor = MercatorAnchor(40.0, -83.0, 18, grid=1, tile_size=512)
    assert MercatorAnchor.from_json(json.loads(json.dumps(anchor.to_json()))) == anchor


@pytest.mark.parametrize(
    ("data", "message"),
    [
        ({"center_lat": 40.0, "center_lon": -83.0, "zoom": 24}, "zoom"),
        ({"center_lat": 40.0, "center_lon": -83.0, "zoom": 17.5}, "zoom"),
        ({"center_lat": 86.0, "center_lon": -83.0, "zoom": 17}, "center_lat"),
        ({"center_lat": 40.0, "center_lon": 181.0, "zoom": 17}, "center_lon"),
        ({"center_lat": 40.0, "center_lon": -83.0, "zoom": 17, "grid": -1}, "grid"),
        ({"center_lat": 40.0, "center_lon": -83.0}, "zoom"),
    ],
)
def test_mercator_anchor_rejects_bad_values(data, message):
    with pytest.raises(ValueError, match=message):
        MercatorAnchor.from_json(data)


@pytest.fixture(
    params=[
        # UTM 17N, centred on the central meridian (-81 deg) at about 28 N, 0.5 m pixels.
        ("EPSG:32617", Affine(0.5, 0.0, 500000.0 - 100.0, 0.0, -0.5, 3100000.0 + 75.0)),
        ("EPSG:4326", Affine(1e-5, 0.0, -83.002, 0.0, -1e-5, 40.0015)),
    ],
    ids=["utm17n", "wgs84"],
)
def geotiff(request, tmp_path):
    crs, transform = request.param
    path = write_geotiff(tmp_path / "map.tif", _image(), transform, crs)
    return path, crs, transform


def test_geotiff_pixel_latlon_round_trip_is_sub_micropixel(geotiff):
    ref = ReferenceMap.open(geotiff[0])
    rng = np.random.default_rng(0)
    u, v = rng.uniform(0, ref.width, 200), rng.uniform(0, ref.height, 200)
    u2, v2 = ref.latlon_to_pixel(*ref.pixel_to_latlon(u, v))
    np.testing.assert_array_less(np.abs(np.concatenate([u2 - u, v2 - v])), 1e-6)
    u3, v3 = ref.enu_to_pixel(*ref.pixel_to_enu(u, v))
    np.testing.assert_array_less(np.abs(np.concatenate([u3 - u, v3 - v])), 1e-6)


def test_geotiff_frame_is_centred_on_the_map(geotiff):
    ref = ReferenceMap.open(geotiff[0])
    np.testing.assert_allclose(ref.pixel_to_enu(ref.width / 2, ref.height / 2), (0, 0), atol=1e-6)
    min_lat, min_lon, max_lat, max_lon = ref.bounds_latlon()
    assert min_lat < ref.frame.lat0 < max_lat and min_lon < ref.frame.lon0 < max_lon


def test_geotiff_gsd_matches_the_transform(geotiff):
    path, crs, t = geotiff
    ref = ReferenceMap.open(path)
    if crs == "EPSG:32617":
        expected = t.a / UTM_K0
    else:
        lat, lon = ref.frame.lat0, ref.frame.lon0
        dx = ground_distance_m(lat, lon - t.a / 2, lat, lon + t.a / 2)
        dy = ground_distance_m(lat - t.e / 2, lon, lat + t.e / 2, lon)
        expected = (dx + dy) / 2
    assert ref.gsd_m == pytest.approx(expected, rel=1e-6)


def test_geotiff_read_window_equals_slice_of_image(geotiff):
    ref = ReferenceMap.open(geotiff[0])
    window = ref.read_window(10, 20, 130, 90)
    np.testing.assert_array_equal(ReferenceMap.open(geotiff[0]).image[20:90, 10:130], window)
    np.testing.assert_array_equal(ref.image, _image())  # DEFLATE is lossless
    assert ref.read_window(-50, -50, 5, 3).shape == (3, 5, 3)  # clipped to the map


def test_jpeg_geotiff_round_trips_through_open(tmp_path):
    image = cv2.GaussianBlur(_image(), (0, 0), 3)  # smooth content, as in real imagery
    transform = Affine(0.5, 0.0, 500000.0, 0.0, -0.5, 3100000.0)
    path = write_geotiff(tmp_path / "map.tif", image, transform, 32617, jpeg_quality=90)
    ref = ReferenceMap.open(path)
    assert ref.image.shape == image.shape and ref.crs.to_epsg() == 32617
    assert np.abs(ref.image.astype(int) - image).mean() < 3.0
    assert [p.name for p in tmp_path.iterdir()] == ["map.tif"]  # no temp file left behind


def test_from_array_matches_the_same_map_on_disk(tmp_path):
    transform = Affine(0.5, 0.0, 500000.0, 0.0, -0.5, 3100000.0)
    in_memory = ReferenceMap.from_array(_image(), transform, "EPSG:32617")
    on_disk = ReferenceMap.open(write_geotiff(tmp_path / "m.tif", _image(), transform, 32617))
    assert in_memory.frame == on_disk.frame
    assert in_memory.pixel_to_latlon(12.5, 40.0) == on_disk.pixel_to_latlon(12.5, 40.0)
    np.testing.assert_array_equal(
        in_memory.read_window(5, 5, 50, 60), on_disk.read_window(5, 5, 50, 60)
    )


def _write_png(path, rgb):
    cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))


def test_png_with_anchor_json_is_georeferenced(tmp_path):
    anchor = MercatorAnchor(40.0, -83.0, 18, grid=1)
    rgb = _image(768, 768)
    _write_png(tmp_path / "tiles.png", rgb)
    (tmp_path / "tiles.anchor.json").write_text(json.dumps(anchor.to_json()))
    ref = ReferenceMap.open(tmp_path / "tiles.png")
    assert ref.anchor == anchor and (ref.width, ref.height) == (768, 768)
    np.testing.assert_array_equal(ref.image, rgb)  # channels come back in RGB order
    u = np.array([0.0, 100.5, 767.0])
    v = np.array([3.0, 400.0, 768.0])
    np.testing.assert_allclose(ref.pixel_to_latlon(u, v), anchor.image_to_latlon(u, v), atol=1e-10)
    np.testing.assert_allclose(
        ref.latlon_to_pixel(40.0, -83.0), anchor.latlon_to_image(40.0, -83.0), atol=1e-6
    )
    # Web Mercator scales a sphere; WGS-84 ground distances differ from it by < 0.5 %.
    assert ref.gsd_m == pytest.approx(meters_per_pixel(ref.frame.lat0, 18), rel=5e-3)


def test_png_anchor_may_be_named_after_the_full_file_name(tmp_path):
    _write_png(tmp_path / "tiles.jpg", _image(100, 120))
    anchor = {"center_lat": 40.0, "center_lon": -83.0, "zoom": 19, "grid": None}
    (tmp_path / "tiles.jpg.json").write_text(json.dumps(anchor))
    ref = ReferenceMap.open(tmp_path / "tiles.jpg")
    np.testing.assert_allclose(ref.pixel_to_latlon(60.0, 50.0), (40.0, -83.0), atol=1e-12)


def test_missing_anchor_raises_map_error_naming_the_file(tmp_path):
    _write_png(tmp_path / "orphan.png", _image(64, 64))
    with pytest.raises(MapError, match=r"orphan\.png.*orphan\.anchor\.json"):
        ReferenceMap.open(tmp_path / "orphan.png")


def test_invalid_anchor_raises_map_error_naming_the_anchor(tmp_path):
    _write_png(tmp_path / "bad.png", _image(64, 64))
    (tmp_path / "bad.anchor.json").write_text('{"center_lat": 40, "center_lon": -83, "zoom": 30}')
    with pytest.raises(MapError, match=r"bad\.anchor\.json.*zoom"):
        ReferenceMap.open(tmp_path / "bad.png")


def test_anchor_grid_disagreeing_with_image_size_raises(tmp_path):
    _write_png(tmp_path / "small.png", _image(64, 64))
    anchor = MercatorAnchor(40.0, -83.0, 18, grid=1)
    (tmp_path / "small.anchor.json").write_text(json.dumps(anchor.to_json()))
    with pytest.raises(MapError, match="768x768"):
        ReferenceMap.open(tmp_path / "small.png")


def test_missing_map_file_raises_map_error(tmp_path):
    with pytest.raises(MapError, match=r"nowhere\.tif"):
        ReferenceMap.open(tmp_path / "nowhere.tif")


def test_map_error_is_a_value_error():
    assert issubclass(MapError, ValueError)


def test_the_compass_turns_the_heading_by_a_turn_and_not_by_its_noise():
    assert turned(100.0, 350.0, 20.0) == pytest.approx(130.0)      # through north: +30°
    assert turned(10.0, 90.0, 0.0) == pytest.approx(280.0)
    assert turned(100.0, 160.0, 163.0) == 100.0                     # 3°: the compass's noise, not a turn
    assert turned(None, 160.0, 250.0) is None and turned(100.0, None, 250.0) == 100.0
