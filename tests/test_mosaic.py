"""kr-mosaic: an orthomosaic of a simulated mapping flight lines up with the simulator's ground,
is a map kr-locate's keypoint mode localizes another flight against, and refuses what it cannot make."""

from __future__ import annotations

import numpy as np
import pytest
import cv2

from keyregion.cli.mosaic import main as kr_mosaic
from keyregion.flight import Flight
from keyregion.geo import ReferenceMap, ground_distance_m
from keyregion.georeference import FrameGeoref, flight_georeferencer
from keyregion.localization import build_localizer, locate_flight
from keyregion.mosaic import MosaicConfig, build_mosaic, frame_footprint, georeference_frames, place_frames
from tests.test_cli_map_locate import one_line, run, summary_of


@pytest.fixture(scope="module")
def keypoint_mosaic(mapping_flight, pipeline_world, tmp_path_factory):
    """The mapping flight mosaicked by SIFT georeferencing against the simulator's reference map."""
    flight = Flight.open(mapping_flight)
    georef = flight_georeferencer("keypoints", flight, ReferenceMap.open(pipeline_world / "map.tif"))
    mosaic = build_mosaic(flight, georeference_frames(flight, georef), georef.frame, MosaicConfig(jpeg_quality=95))
    path = mosaic.write(tmp_path_factory.mktemp("mosaic") / "mosaic.tif", 95)
    return mosaic, path


def resampled(ground: ReferenceMap, onto: ReferenceMap) -> np.ndarray:
    """`ground` resampled onto `onto`'s pixel grid, through lat/lon."""
    v, u = np.mgrid[0:onto.height, 0:onto.width] + 0.5
    lat, lon = onto.pixel_to_latlon(u.ravel(), v.ravel())
    gu, gv = ground.latlon_to_pixel(lat, lon)
    maps = [(x - 0.5).reshape(u.shape).astype(np.float32) for x in (gu, gv)]
    return cv2.remap(ground.image, *maps, cv2.INTER_LINEAR)


def test_keypoint_mosaic_is_a_utm_geotiff_that_lines_up_with_the_ground(keypoint_mosaic, pipeline_world):
    mosaic, path = keypoint_mosaic
    read = ReferenceMap.open(path)
    assert 32601 <= read.crs.to_epsg() <= 32660           # the flight's UTM zone (north)
    assert read.gsd_m == pytest.approx(mosaic.gsd_m, rel=1e-3)
    assert mosaic.covered > 0.4 and len(mosaic.placed) >= 10
    truth = resampled(ReferenceMap.open(pipeline_world / "ground.tif"), read)
    a, b = (cv2.cvtColor(x, cv2.COLOR_RGB2GRAY) for x in (read.image, truth))
    h, w, half, reach = *a.shape, 120, 20
    template = a[h // 2 - half:h // 2 + half, w // 2 - half:w // 2 + half]
    search = b[h // 2 - half - reach:h // 2 + half + reach, w // 2 - half - reach:w // 2 + half + reach]
    _, score, _, at = cv2.minMaxLoc(cv2.matchTemplate(search, template, cv2.TM_CCOEFF_NORMED))
    shift_m = np.hypot(at[0] - reach, at[1] - reach) * mosaic.gsd_m
    assert score > 0.4 and shift_m <= 0.5, (score, shift_m)


def test_another_flight_localizes_against_the_mosaic_in_keypoint_mode(keypoint_mosaic, locate_flight_folder):
    _, path = keypoint_mosaic
    flight = Flight.open(locate_flight_folder)
    localizer = build_localizer("sift", flight.camera, ref_map=ReferenceMap.open(path))
    points = [r.point for r in locate_flight(flight, localizer, progress=False)]
    truth = {t.frame: t for t in flight.truth()}
    errors = [ground_distance_m(p.lat, p.lon, truth[p.frame].lat, truth[p.frame].lon) for p in points
              if p.status == "lock"]
    assert len(errors) >= 0.6 * len(points)
    assert np.median(errors) < 1.0


def test_cli_writes_the_geotiff_and_preview_from_telemetry(mapping_flight, tmp_path):
    out, png = tmp_path / "m.tif", tmp_path / "m.png"
    code, stdout, _ = run(kr_mosaic, [mapping_flight, "-o", out, "--png", png, "--gsd", "0.25", "--no-self-calibrate",
                                      "-q", "--json"])
    assert code == 0
    summary = summary_of(stdout)
    assert summary["placed_frames"] == summary["frames"] == len(Flight.open(mapping_flight).telemetry)
    assert summary["gsd_m"] == 0.25 and summary["crs"].startswith("EPSG:326")
    assert ReferenceMap.open(out).gsd_m == pytest.approx(0.25, rel=1e-3)
    assert cv2.imread(str(png)).shape[:2] == (summary["height"], summary["width"])
    fit = summary["alignment"]  # on by default: the simulator's GPS noise leaves seams that alignment closes
    assert fit["pairs"] > 0 and fit["misfit_after_m"]["median"] < 0.5 * fit["misfit_before_m"]["median"]
    code, _, err = run(kr_mosaic, [mapping_flight, "-o", out, "-q"])
    assert code == 2 and "exists" in one_line(err)


@pytest.mark.parametrize("args, says", [(["--gsd", "0.001"], "coarser --gsd"), (["--gsd", "-1"], "positive"),
                                        (["--georef", "keypoints"], "--map"), (["-o", "m.png"], "GeoTIFF")])
def test_cli_refuses_bad_requests_in_one_line(mapping_flight, tmp_path, args, says):
    code, _, err = run(kr_mosaic, [mapping_flight, "-o", tmp_path / "m.tif", "-q", "--no-self-calibrate", *args])
    assert code == 2 and says in one_line(err)
    assert not list(tmp_path.iterdir())


def test_frames_that_see_the_horizon_or_are_far_too_big_are_not_placed():
    nadir = FrameGeoref(0, True, np.diag([0.1, -0.1, 1.0]))
    big = FrameGeoref(1, True, np.diag([1.0, -1.0, 1.0]))
    horizon = FrameGeoref(2, True, np.array([[0.1, 0, 0], [0, -0.1, 0], [0, 0.01, -0.5]]))  # w = 0 at v = 50
    assert frame_footprint(horizon, 100, 100) is None
    assert frame_footprint(nadir, 100, 100) == pytest.approx(np.array([[0, 0], [10, 0], [10, -10], [0, -10]]))
    placed = place_frames([nadir, nadir, big, horizon, FrameGeoref(3, False, reason="lost")], 100, 100)
    assert [p.footprint is not None for p in placed] == [True, True, False, False, False]
    assert "median" in placed[2].reason and "horizon" in placed[3].reason and placed[4].reason == "lost"
