"""The table of the cross-line keypoint benchmark on fabricated runs: a row per engine and split, each
engine's splits pooled, wrong locks counted apart (the real run is a benchmark:
`kr-eval real OUT --only ilkeston-keypoints`)."""

from __future__ import annotations

from pathlib import Path

import pytest

from keyregion.bench.crossline import EngineRun, engine_rows, track_offsets, truth_of
from keyregion.bench.flights import Split
from keyregion.camera import Intrinsics
from keyregion.flight import Flight, TelemetryRow, TruthRow
from keyregion.geo import LocalFrame
from keyregion.tracks import TrackPoint
from tests.test_bench_real_flights import _point


def test_rows_give_each_engine_per_split_then_pooled_with_wrong_locks_apart():
    a, b = Split((2, 3), 1), Split((1, 2), 3)
    runs = [EngineRun("sift", a, [_point(0, "lock", 1.0), _point(1, "lock", 30.0)], 2.0, 5.0, Path("a.png")),
            EngineRun("sift", b, [_point(2, "lock", 3.0), _point(3, "nofix")], 4.0, 6.0, Path("b.png")),
            EngineRun("xfeat", a, [_point(0, "coast", 2.0), _point(1, "lock", 4.0)], 0.5, 1.0, Path("c.png"))]
    rows = engine_rows(runs)
    assert [r[:3] for r in rows] == [["sift", "2 + 3", "1"], ["sift", "1 + 2", "3"], ["sift", "all splits", "1, 3"],
                                     ["xfeat", "2 + 3", "1"]]
    pooled = rows[2]
    assert pooled[3:6] == [4, 0.75, "1 / 3"]                     # frames, lock rate, wrong locks / locks
    assert pooled[6] == pytest.approx(1 / 3)                       # wrong-lock rate: over the locks
    assert pooled[7] == pytest.approx(3.0) and pooled[12] == pytest.approx(3.0)  # median error, s / frame
    assert rows[3][4:6] == [0.5, "0 / 1"]                         # a coasting frame is no lock, but has an error


def test_truth_is_the_logged_gps_of_the_localized_frames_only(tmp_path):
    rows = [TelemetryRow(f, float(f), 52.9 + f * 1e-4, -1.3, 110.0, 180.0, None, None) for f in range(4)]
    flight = Flight(tmp_path, Intrinsics(64, 36, 50.0, 50.0, 32.0, 18.0), 1.0, "test", "", tuple(rows))
    truth = truth_of(flight, [1, 3])
    assert [(t.frame, t.lat) for t in truth] == [(1, rows[1].lat), (3, rows[3].lat)]


def test_errors_split_along_and_across_the_way_the_truth_travels():
    """A line flown north-east at 5 m/s, each fix 3 m ahead of its GPS and 1 m to the right: the
    logged heading (here south-west, as brighton-beach's line 2 logs it) plays no part."""
    origin = LocalFrame(52.9, -1.3)
    way = [2 ** -0.5, 2 ** -0.5]
    truth = [TruthRow(f, 2.0 * f, *origin.to_latlon(10.0 * f * way[0], 10.0 * f * way[1]), 40.0, 225.0)
             for f in range(4)]
    fixes = [origin.to_latlon((10.0 * f + 3.0) * way[0] + way[1], (10.0 * f + 3.0) * way[1] - way[0])
             for f in range(3)]
    points = [TrackPoint(f, 2.0 * f, "lock", lat, lon, 40.0) for f, (lat, lon) in enumerate(fixes)]
    offsets = track_offsets([*points, TrackPoint(3, 6.0, "nofix")], truth)
    assert offsets.along_m == pytest.approx((3.0,) * 3, abs=1e-3)
    assert offsets.across_m == pytest.approx((1.0,) * 3, abs=1e-3)
    assert offsets.speed_mps == pytest.approx(5.0, rel=1e-4) and offsets.median_along_m == pytest.approx(3.0, abs=1e-3)
    assert track_offsets(points, truth[:1]).along_m == ()          # one truth row has no way of travel
