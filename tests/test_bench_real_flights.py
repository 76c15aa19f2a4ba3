"""The pure pieces of the real-flight benchmark (ilkeston, brighton-beach) on tiny fabricated inputs:
line splitting (photo-name order, whatever the clock says), the splits, scoring with wrong locks
counted, the table rows, the import width, one split's protocol with the commands faked
(the real run is a benchmark: `kr-eval real OUT --only ilkeston,brighton-beach`)."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
from PIL import Image

from keyregion.bench import flights, real
from keyregion.bench.flights import (
    LineRun,
    Split,
    cross_line_splits,
    exif_max_width,
    flight_photo_lines,
    localization_table,
    max_width_for,
    photo_lines,
    score_track,
    table_rows,
)
from keyregion.camera import Intrinsics
from keyregion.flight import TELEMETRY_COLUMNS, Flight, TelemetryRow, read_truth, write_metadata, write_rows
from keyregion.importers import import_photos
from keyregion.tracks import TrackPoint, read_track_csv, write_track_csv
from tests.test_importers import make_photo

# brighton-beach as a wrong clock would number it: the reverse line (0024-0025) imported last
NAMES = {0: "DJI_0018.JPG", 1: "DJI_0019.JPG", 2: "DJI_0030.JPG", 3: "DJI_0031.JPG", 4: "DJI_0024.JPG",
         5: "DJI_0025.JPG"}
HEADINGS = {0: 45.0, 1: 43.0, 2: 46.0, 3: 38.0, 4: 220.0, 5: 228.0}


def test_lines_follow_the_photo_names_not_the_frame_order_of_the_clock():
    assert photo_lines(NAMES, HEADINGS) == {1: [0, 1], 2: [4, 5], 3: [2, 3]}
    # in frame (clock) order the two outer lines would have been one line, and the reverse line the second
    assert photo_lines({f: f"{f:04d}" for f in NAMES}, HEADINGS) == {1: [0, 1, 2, 3], 2: [4, 5]}


def test_every_line_of_two_photos_is_localized_from_all_the_others_a_lone_photo_only_mapped():
    lines = {1: [0, 1, 2, 3], 2: [4], 3: [5, 6, 7], 4: [8, 9]}  # ilkeston's shape: line 2 is one photo
    assert cross_line_splits(lines) == [Split((2, 3, 4), 1), Split((1, 2, 4), 3), Split((1, 2, 3), 4)]
    assert cross_line_splits({1: [0, 1], 2: [2, 3], 3: [4, 5]}, targets=(2,)) == [Split((1, 3), 2)]
    assert Split((2, 3, 4), 1).tag == "map234_loc1"


def _point(frame: int, status: str, error: float | None = None) -> TrackPoint:
    if status == "nofix":
        return TrackPoint(frame, float(frame), status)
    return TrackPoint(frame, float(frame), status, 52.9, -1.3, 110.0, 0.0, 9, 5, error)


def test_wrong_locks_are_counted_among_the_locks_and_errors_cover_coasting_frames():
    points = [_point(0, "lock", 2.0), _point(1, "lock", 25.0), _point(2, "coast", 12.0), _point(3, "nofix"),
              _point(4, "lock", 4.0)]
    s = score_track(points)
    assert (s.frames, s.locked, s.wrong_locks) == (5, 3, 1)  # the 12 m coast is no lock, so no wrong lock
    assert s.lock_rate == 0.6 and s.wrong_lock_rate == 1 / 3
    assert s.median_m == 8.0 and s.mean_m == 43.0 / 4 and math.isclose(s.p90_m, np.percentile([2, 25, 12, 4], 90))
    assert score_track(points, wrong_m=30.0).wrong_locks == 0
    none = score_track([_point(0, "nofix"), _point(1, "nofix")])
    assert none.lock_rate == 0.0 and math.isnan(none.wrong_lock_rate) and math.isnan(none.median_m)


def _run(split: Split, points: list[TrackPoint], identities: int = 40) -> LineRun:
    return LineRun(split, 12, identities, points, {p.frame: f"DJI_{p.frame:04d}.JPG" for p in points},
                   Path(f"/w/{split.tag}_track.csv"), ["sparse dictionary"])


def test_rows_per_split_then_every_localized_frame_pooled():
    a = _run(Split((2, 3), 1), [_point(0, "lock", 3.0), _point(1, "lock", 30.0)])
    b = _run(Split((1, 3), 2), [_point(5, "nofix"), _point(6, "lock", 1.0)], identities=50)
    rows = table_rows([a, b])
    assert rows[0][:7] == ["2 + 3", "1", 1, "12 / 2", 40, 1.0, "1 / 2"] and rows[0][7] == 0.5
    assert rows[1][:7] == ["1 + 3", "2", 1, "12 / 2", 50, 0.5, "0 / 1"]
    assert rows[2][:7] == ["all splits", "1, 2", 1, "— / 4", None, 0.75, "1 / 3"] and rows[2][8] == 3.0
    assert len(table_rows([a])) == 1  # one split: no pooled row
    chained = replace(a, chain_frames=3)
    assert [r[:3] for r in table_rows([a, chained])] == [["2 + 3", "1", 1], ["2 + 3", "1", 3]]  # pooled per chain only
    table = localization_table("x_localization", "Real flight: x", "kr-eval real OUT --only x", [a, b], ["a note"])
    md = "\n".join(table.markdown("test machine"))
    assert "Command: `kr-eval real OUT --only x`. Machine: test machine." in md
    assert "| all splits | 1, 2 | 1 | — / 4 | — | 75% | 1 / 3 | 33% | 3.0 |" in md
    assert ("Line 1 photo by photo (status, matches/inliers, error): DJI_0000 lock 9/5 3.0 m; "
            "DJI_0001 lock 9/5 30.0 m.") in md
    assert "Warned: sparse dictionary" in md and "a note" in md
    assert a.pictures == {"track": Path("/w/map23_loc1_track.png"), "errors": Path("/w/map23_loc1_track_errors.png")}


def test_import_width_puts_the_ground_at_a_tenth_of_a_metre_per_pixel():
    assert max_width_for(4000, 20 / 36 * 4000, 40.05) == 720  # brighton-beach: 35 mm equivalent 20 mm at 40 m
    assert max_width_for(4000, 24 / 36 * 4000, 110.1) == 1650  # ilkeston at 110 m (it keeps the README's 1600)


def test_import_width_from_the_exif_focal_length_and_height(tmp_path):
    for i in range(3):  # brighton-beach's lens and height (35 mm equivalent 20 mm, 40 m), on 64 px photos
        make_photo(tmp_path / f"DJI_00{18 + i}.JPG", focal_35mm=20, rel_alt=40.0 + 0.05 * i, model="FC300S")
    width, how = exif_max_width(tmp_path)
    assert width == 720 and "35 mm equivalent 20 mm" in how and "`--max-width 720`" in how


def test_imported_photos_keep_their_lines_when_the_clock_of_one_line_is_wrong(tmp_path):
    src = tmp_path / "photos"
    src.mkdir()
    clock = {18: "16:31:59", 19: "16:32:06", 24: "19:24:38", 25: "19:24:40", 30: "16:33:27", 31: "16:33:34"}
    for n, t in clock.items():
        make_photo(src / f"DJI_00{n}.JPG", taken=f"2016:06:23 {t}", flight_yaw=-130.0 if n in (24, 25) else 45.0,
                   lat=46.8426 + 1e-4 * n, lon=-91.99)
    import_photos(src, tmp_path / "flight")
    flight = Flight.open(tmp_path / "flight")
    names = flights.photo_names(flight)
    lines = {line: [names[f] for f in frames] for line, frames in flight_photo_lines(flight).items()}
    assert lines == {1: ["DJI_0018.JPG", "DJI_0019.JPG"], 2: ["DJI_0024.JPG", "DJI_0025.JPG"],
                     3: ["DJI_0030.JPG", "DJI_0031.JPG"]}


def _flight(root: Path) -> Flight:
    """Six frames in clock order, the photo names as kr-import photos writes them into flight.json."""
    (root / "frames").mkdir(parents=True)
    rows = []
    for frame in NAMES:
        Image.fromarray(np.full((8, 16, 3), 20 * frame, np.uint8)).save(root / "frames" / f"{frame:06d}.jpg")
        rows.append(TelemetryRow(frame, 7.0 * frame, 46.8426 + 1e-4 * frame, -91.9945, 40.0, HEADINGS[frame], 0.0, 0.0))
    write_rows(root / "telemetry.csv", rows, TELEMETRY_COLUMNS)
    write_metadata(root, Intrinsics(16, 8, 9.0, 9.0, 8.0, 4.0), 1 / 7, "photos:test", "",
                   frames=[{"frame": f, "file": n, "taken": None} for f, n in NAMES.items()])
    return Flight.open(root)


def test_a_split_maps_its_lines_and_locates_the_other_with_its_gps_blanked(tmp_path, monkeypatch):
    flight = _flight(tmp_path / "flight")
    lines = flight_photo_lines(flight)
    asked = []

    def fake_kr(*args: str) -> dict:
        asked.append(args)
        if args[0] == "kr-map":
            return {"identities": 7, "warnings": []}
        out = Path(args[args.index("-o") + 1])
        truth = read_truth(args[args.index("--truth") + 1])
        write_track_csv(out, [_point(r.frame, "lock", 1.0 + r.frame) for r in truth])
        return {"warnings": ["sparse"]}

    monkeypatch.setattr(flights, "kr", fake_kr)
    run, chained, ignored = flights.run_split(flight, lines, Split((1, 3), 2), tmp_path / "work", no_compass=True)
    kr_map, kr_locate, kr_chained, kr_ignored = asked
    assert "--no-compass" in kr_ignored and "--no-compass" not in kr_locate and not ignored.compass
    assert ignored.line == "2 (--no-compass)" and ignored.track not in (run.track, chained.track)
    assert [r[1] for r in flights.table_rows([run, ignored])] == ["2", "2 (--no-compass)"]  # never pooled together
    assert kr_map[:4] == ("kr-map", str(tmp_path / "work" / "map13_loc2_map"), "--georef", "telemetry")
    assert {"--k", "1", "--level-from-overlaps", "--truth"} <= set(kr_locate)
    assert kr_locate[kr_locate.index("--chain-frames") + 1] == "1" and kr_chained[kr_chained.index("--chain-frames") + 1] == "3"
    assert (run.chain_frames, chained.chain_frames) == (1, 3) and chained.track != run.track
    assert Flight.open(kr_map[1]).frames == [0, 1, 2, 3]
    located = Flight.open(kr_locate[1])
    assert located.frames == [4, 5] and all(r.lat is None and r.lon is None for r in located.telemetry)
    assert [f["file"] for f in located.meta["frames"]] == ["DJI_0024.JPG", "DJI_0025.JPG"]  # names kept
    assert [r.frame for r in read_truth(tmp_path / "work" / "map13_loc2_truth.csv")] == [4, 5]
    assert (run.mapped_photos, run.identities, run.warnings) == (4, 7, ["sparse"])
    assert [p.error_m for p in run.points] == [5.0, 6.0] == [p.error_m for p in read_track_csv(run.track)]


def test_without_photo_names_the_frame_order_is_used(tmp_path):
    flight = _flight(tmp_path / "flight")
    write_metadata(flight.root, flight.camera, flight.fps, flight.source, "")  # no `frames` list
    assert flight_photo_lines(Flight.open(flight.root)) == {1: [0, 1, 2, 3], 2: [4, 5]}


def test_the_real_flight_checks_are_in_the_list():
    names = [c.name for c in real.CHECKS]
    assert {"ilkeston", "brighton-beach"} <= set(names)
    assert {c.name: c.folder for c in real.CHECKS}["brighton-beach"] == "brighton-beach"
