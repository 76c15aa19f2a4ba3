"""Track files (CSV, GeoJSON, GPX), errors against truth, the summary and the figures."""

from __future__ import annotations

import dataclasses
import json
import math
import xml.etree.ElementTree as ET
from datetime import datetime, timezone

import numpy as np
import pytest
from affine import Affine

from keyregion.errors import InputError
from keyregion.flight import TruthRow
from keyregion.geo import LocalFrame, ReferenceMap
from keyregion.plots import plot_errors, plot_track
from keyregion.tracks import (
    KR_GPX_NS,
    TRACK_COLUMNS,
    TrackPoint,
    read_track_csv,
    track_summary,
    with_errors,
    write_geojson,
    write_gpx,
    write_track_csv,
)

LOCAL = LocalFrame(40.0, -83.0)
GPX = "{http://www.topografix.com/GPX/1/1}"
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
# frame: (status, metres east of the truth, has truth); truth moves 5 m north per frame
LAYOUT = {0: ("lock", 1.0, True), 1: ("lock", 2.0, True), 2: ("coast", 3.0, True), 3: ("lock", 4.0, True),
          4: ("nofix", None, True), 5: ("coast", 10.0, True), 6: ("lock", 0.0, False)}


def truth_rows() -> list[TruthRow]:
    rows = []
    for frame, (_, _, has_truth) in LAYOUT.items():
        if has_truth:
            lat, lon = LOCAL.to_latlon(0.0, 5.0 * frame)
            rows.append(TruthRow(frame, 0.5 * frame, lat, lon, 60.0, 0.0))
    return rows


def hand_made_track() -> list[TrackPoint]:
    points = []
    for frame, (status, east, _) in LAYOUT.items():
        if east is None:
            points.append(TrackPoint(frame, 0.5 * frame, status))
            continue
        lat, lon = LOCAL.to_latlon(east, 5.0 * frame)
        points.append(TrackPoint(frame, 0.5 * frame, status, lat=lat, lon=lon, alt_m=60.0, heading_deg=0.0,
                                 matches=12, inliers=8, sigma_m=1.5, ve_mps=0.0, vn_mps=10.0))
    return points


def test_with_errors_and_track_summary_on_a_hand_made_example():
    points = with_errors(hand_made_track(), truth_rows())
    errors = [p.error_m for p in points]
    assert errors[:4] == pytest.approx([1.0, 2.0, 3.0, 4.0], abs=1e-3)
    assert errors[4] is None and errors[6] is None  # no position; no truth
    assert errors[5] == pytest.approx(10.0, abs=1e-3)
    s = track_summary(points)
    assert (s["frames"], s["locked_frames"], s["coast_frames"], s["nofix_frames"]) == (7, 4, 2, 1)
    assert s["lock_rate"] == pytest.approx(4 / 7)
    assert s["error_frames"] == 5
    assert s["mean_error_m"] == pytest.approx(4.0, abs=1e-3)
    assert s["median_error_m"] == pytest.approx(3.0, abs=1e-3)
    assert s["rmse_m"] == pytest.approx(math.sqrt(26.0), abs=1e-3)
    assert s["max_error_m"] == pytest.approx(10.0, abs=1e-3)
    assert s["p95_error_m"] == pytest.approx(8.8, abs=1e-3)  # linear interpolation between 4 and 10
    assert s["wrong_locks"] == 0   # the 10 m frame coasts


def test_a_locked_frame_over_ten_metres_off_is_a_wrong_lock():
    points = [dataclasses.replace(p, status="lock") if p.has_position else p
              for p in with_errors(hand_made_track(), truth_rows())]
    assert track_summary(points)["wrong_locks"] == 0   # exactly 10 m is not over it
    far = [dataclasses.replace(p, error_m=p.error_m + 0.5) if p.error_m == pytest.approx(10.0, abs=1e-3) else p
           for p in points]
    assert track_summary(far)["wrong_locks"] == 1


def test_summary_without_truth_has_no_error_keys():
    s = track_summary(hand_made_track())
    assert set(s) == {"frames", "locked_frames", "lock_rate", "coast_frames", "nofix_frames"}
    assert track_summary([])["lock_rate"] == 0.0


def test_track_csv_round_trips_exactly(tmp_path):
    points = [TrackPoint(0, 0.25, "lock", 40.12345678, -83.87654321, 61.5, 271.25, 14, 9, 1.234, 2.5, 0.125, -9.875,
                         sources="key-region+odometry"),
              TrackPoint(1, 1.3, "coast", 40.1234, -83.8765, None, None, 0, 0, None, 6.75, 0.125, -9.875,
                         sources="odometry", reason="the filter's gate: 16.2 m from its prediction"),
              TrackPoint(2, 2.333333, "nofix", reason="6 inliers < 12; similarity: 5 inliers < 8")]
    path = write_track_csv(tmp_path / "track.csv", points)
    lines = path.read_text().splitlines()
    assert lines[0] == ",".join(TRACK_COLUMNS)
    assert lines[1].endswith(",key-region+odometry,")
    assert lines[3] == "2,2.333333,,,,,nofix,0,0,,,,,,6 inliers < 12; similarity: 5 inliers < 8"
    assert read_track_csv(path) == points
    assert [p.name for p in tmp_path.iterdir()] == ["track.csv"]  # no temporary left behind


def test_track_csv_reads_the_contract_columns_alone(tmp_path):
    path = tmp_path / "t.csv"
    path.write_text("frame,time_s,lat,lon,alt_m,heading_deg,status,matches,inliers,error_m\n"
                    "3,1.5,40.1,-83.2,50,,lock,7,5,2.5\n")
    assert read_track_csv(path) == [TrackPoint(3, 1.5, "lock", 40.1, -83.2, 50.0, None, 7, 5, 2.5)]


def test_track_csv_reads_missing_trailing_cells_as_empty_and_ignores_extra_ones(tmp_path):
    path = tmp_path / "t.csv"
    path.write_text("frame,time_s,status,lat,lon,matches\n0,1.5,nofix\n1,2.0,lock,40.1,-83.2,4,surplus\n")
    assert read_track_csv(path) == [TrackPoint(0, 1.5, "nofix"), TrackPoint(1, 2.0, "lock", 40.1, -83.2, matches=4)]


@pytest.mark.parametrize("row, message", [
    ("1,0.5,abc,-83.2,,,lock,0,0,", "'lat' is not a number"),
    ("1,0.5,40.1,-83.2,,,locked,0,0,", "status 'locked'"),
    ("1,0.5,40.1,,,,lock,0,0,", "lat and lon"),
    ("1.5,0.5,,,,,nofix,0,0,", "'frame' is not an integer"),
    (",0.5,,,,,nofix,0,0,", "empty 'frame'"),
])
def test_bad_track_csv_row_names_file_and_line(tmp_path, row, message):
    path = tmp_path / "bad.csv"
    path.write_text("frame,time_s,lat,lon,alt_m,heading_deg,status,matches,inliers,error_m\n"
                    "0,0.0,,,,,nofix,0,0,\n" + row + "\n")
    with pytest.raises(InputError, match=rf"bad\.csv:3: .*{message}"):
        read_track_csv(path)


def test_track_csv_refuses_an_unknown_source(tmp_path):
    path = tmp_path / "bad.csv"
    path.write_text("frame,time_s,status,sources\n0,0.0,nofix,\n1,1.0,coast,odometry+gps\n")
    with pytest.raises(InputError, match=r"bad\.csv:3: sources 'odometry\+gps'"):
        read_track_csv(path)


def test_track_csv_without_required_columns_is_an_input_error(tmp_path):
    path = tmp_path / "t.csv"
    path.write_text("frame,lat,lon\n0,1,2\n")
    with pytest.raises(InputError, match="time_s, status"):
        read_track_csv(path)


def test_geojson_has_a_line_and_one_point_per_positioned_frame_in_lon_lat_order(tmp_path):
    points = with_errors(hand_made_track(), truth_rows())
    doc = json.loads(write_geojson(tmp_path / "track.geojson", points).read_text())
    assert doc["type"] == "FeatureCollection"
    line, *pts = doc["features"]
    assert line["geometry"]["type"] == "LineString" and len(line["geometry"]["coordinates"]) == 6
    assert len(pts) == 6 and all(f["geometry"]["type"] == "Point" for f in pts)
    lon, lat = pts[0]["geometry"]["coordinates"]
    assert lon == pytest.approx(points[0].lon, abs=1e-8) and lat == pytest.approx(points[0].lat, abs=1e-8)
    assert lon < -80 and 39 < lat < 41
    assert [f["properties"]["frame"] for f in pts] == [0, 1, 2, 3, 5, 6]
    assert pts[4]["properties"]["status"] == "coast" and pts[4]["properties"]["error_m"] == pytest.approx(10.0, abs=1e-3)
    assert {"time_s", "sigma_m", "alt_m"} <= set(pts[0]["properties"])


def test_geojson_of_a_single_fix_has_no_line(tmp_path):
    doc = json.loads(write_geojson(tmp_path / "t.geojson", hand_made_track()[:1]).read_text())
    assert [f["geometry"]["type"] for f in doc["features"]] == ["Point"]


def test_gpx_is_gpx_1_1_with_a_segment_per_positioned_run(tmp_path):
    start = datetime(2024, 5, 1, 12, 0, tzinfo=timezone.utc)
    root = ET.parse(write_gpx(tmp_path / "track.gpx", hand_made_track(), start=start)).getroot()
    assert root.tag == f"{GPX}gpx" and root.get("version") == "1.1"
    segments = root.findall(f"{GPX}trk/{GPX}trkseg")
    assert [len(s.findall(f"{GPX}trkpt")) for s in segments] == [4, 2]  # the nofix frame 4 splits the track
    first = segments[0].find(f"{GPX}trkpt")
    assert float(first.get("lat")) == pytest.approx(hand_made_track()[0].lat, abs=1e-8)
    assert float(first.get("lon")) == pytest.approx(-83.0, abs=1e-3)
    assert first.findtext(f"{GPX}ele") == "60.000"
    assert first.findtext(f"{GPX}time") == "2024-05-01T12:00:00.000Z"
    last = segments[1].findall(f"{GPX}trkpt")[-1]
    assert last.findtext(f"{GPX}time") == "2024-05-01T12:00:03.000Z"
    assert last.findtext(f"{GPX}extensions/{{{KR_GPX_NS}}}status") == "lock"
    assert last.findtext(f"{GPX}extensions/{{{KR_GPX_NS}}}frame") == "6"


def test_gpx_time_without_start_counts_from_the_unix_epoch(tmp_path):
    root = ET.parse(write_gpx(tmp_path / "t.gpx", hand_made_track()[1:2])).getroot()
    assert root.findtext(f"{GPX}trk/{GPX}trkseg/{GPX}trkpt/{GPX}time") == "1970-01-01T00:00:00.500Z"


def small_map() -> ReferenceMap:
    rng = np.random.default_rng(0)
    image = rng.integers(60, 200, (400, 400, 3), dtype=np.uint8)
    return ReferenceMap.from_array(image, Affine(0.25, 0.0, 500000.0, 0.0, -0.25, 4400100.0), "EPSG:32617")


def map_track(ref_map: ReferenceMap) -> tuple[list[TrackPoint], list[TruthRow]]:
    points, rows = [], []
    statuses = ["lock"] * 8 + ["coast"] * 3 + ["nofix"] * 2 + ["lock"] * 7
    for i, status in enumerate(statuses):
        lat, lon = ref_map.pixel_to_latlon(100.0 + 10 * i, 150.0 + 4 * i)
        rows.append(TruthRow(i, float(i), lat, lon, 60.0, 90.0))
        if status == "nofix":
            points.append(TrackPoint(i, float(i), status))
        else:
            lat, lon = ref_map.pixel_to_latlon(102.0 + 10 * i, 149.0 + 4 * i)
            points.append(TrackPoint(i, float(i), status, lat=lat, lon=lon, sigma_m=1.0 + 0.3 * (status == "coast")))
    return with_errors(points, rows), rows


def is_png(path) -> bool:
    data = path.read_bytes()
    return len(data) > 1000 and data.startswith(PNG_MAGIC)


def test_plot_track_over_a_reference_map(tmp_path):
    ref_map = small_map()
    points, rows = map_track(ref_map)
    ids = [ref_map.pixel_to_latlon(120.0, 170.0), ref_map.pixel_to_latlon(200.0, 190.0)]
    path = plot_track(tmp_path / "track.png", points, truth_rows=rows, ref_map=ref_map, identities_latlon=ids)
    assert is_png(path)
    assert [p.name for p in tmp_path.iterdir()] == ["track.png"]


def test_plot_track_on_lat_lon_axes_without_a_map(tmp_path):
    points, rows = map_track(small_map())
    assert is_png(plot_track(tmp_path / "track.png", points, truth_rows=rows))
    assert is_png(plot_track(tmp_path / "empty.png", [TrackPoint(0, 0.0, "nofix")]))


def test_plot_errors_with_and_without_truth(tmp_path):
    points, _ = map_track(small_map())
    assert is_png(plot_errors(tmp_path / "errors.png", points))
    assert is_png(plot_errors(tmp_path / "no_truth.png", hand_made_track()))
