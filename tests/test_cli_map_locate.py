"""kr-map and kr-locate through their command lines, on a small simulated mapping flight and a
second flight over the same parking lot, with the simulator's labels as the detections file.

kr-map reuses the tiny encoder of the session's `mapped` dictionary (`--encoder-from`): fitting
the default Omni-Modeler takes most of a minute on two cores, and is tested in test_encoders.
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import shutil
import socket
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mav2

from keyregion.cli.dict import main as kr_dict
from keyregion.cli.locate import main as kr_locate
from keyregion.cli.map import main as kr_map
from keyregion.flight import read_truth
from tests.conftest import DETECTIONS

TRACK_CONTRACT = ["frame", "time_s", "lat", "lon", "alt_m", "heading_deg", "status", "matches", "inliers", "error_m"]
LOCATE_KEYS = {"frames", "locked_frames", "lock_rate", "fps"}
ERROR_KEYS = {"mean_error_m", "median_error_m", "rmse_m", "max_error_m"}


def run(main, argv) -> tuple[int, str, str]:
    """Run a command's entry point; (exit code, stdout, stderr). Works in fixtures of any scope."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err), pytest.raises(SystemExit) as exit_info:
        main([str(a) for a in argv])
    return exit_info.value.code, out.getvalue(), err.getvalue()


def summary_of(out: str) -> dict:
    return json.loads(out.strip().splitlines()[-1])


def one_line(err: str) -> str:
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1, err
    return lines[0]


def read_rows(path: Path) -> tuple[list[str], list[dict]]:
    with path.open(newline="") as fh:
        reader = csv.DictReader(fh)
        return list(reader.fieldnames), list(reader)


def locate_args(flight: Path, dictionary: Path, output: Path, *extra) -> list:
    return [flight, "--dictionary", dictionary, "--detections", flight / DETECTIONS, "-o", output, "-q", *extra]


# -- kr-map ------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def kr_mapped(mapping_flight, mapped, tmp_path_factory):
    """kr-map --georef telemetry --detections …: (exit code, summary, stderr, dictionary path)."""
    out = tmp_path_factory.mktemp("kr-map") / "dict.json"
    code, stdout, err = run(kr_map, [mapping_flight, "-o", out, "--georef", "telemetry", "--no-self-calibrate",
                                     "--detections", mapping_flight / DETECTIONS, "--encoder-from", mapped[1],
                                     "-q", "--json"])
    assert code == 0, err
    return summary_of(stdout), err, out


def test_kr_map_turns_a_flight_into_an_identity_dictionary(kr_mapped, mapping_flight, mapped):
    summary, err, out = kr_mapped
    assert {"identities", "avg_detections", "frames", "registered_frames", "seconds"} <= set(summary)
    frames = len(list((mapping_flight / "frames").iterdir()))
    assert summary["frames"] == summary["registered_frames"] == frames
    assert summary["identities"] == len(mapped[0].dictionary.identities)  # same detections, same encoder
    assert summary["avg_detections"] > 1.5
    assert out.is_file() and Path(summary["png"]).stat().st_size > 1000
    assert "identities" in err


def test_kr_maps_dictionary_passes_kr_dict_validate(kr_mapped):
    code, _, err = run(kr_dict, ["validate", kr_mapped[2]])
    assert code == 0, err


def test_kr_map_never_replaces_an_existing_dictionary_without_overwrite(kr_mapped, mapping_flight, tmp_path):
    existing = tmp_path / "dict.json"
    shutil.copy(kr_mapped[2], existing)
    before = existing.read_bytes()
    code, out, err = run(kr_map, [mapping_flight, "-o", existing, "--georef", "telemetry",
                                  "--detections", mapping_flight / DETECTIONS, "-q", "--json"])
    assert code == 2 and out == ""
    assert "already exists" in one_line(err) and "--overwrite" in err
    assert existing.read_bytes() == before


@pytest.mark.parametrize("args, message", [
    (["{missing}", "-o", "{out}", "--georef", "telemetry"], "not a flight folder"),
    (["{flight}", "-o", "{out}", "--georef", "keypoints"], "needs a reference map"),
    (["{flight}", "-o", "{out}", "--georef", "telemetry", "--iou-threshold", "0"], "iou-threshold"),
    (["{flight}", "-o", "{out}", "--georef", "telemetry", "--detections", "{missing}"], "not found"),
])
def test_kr_map_bad_input_exits_2_with_one_line(args, message, mapping_flight, tmp_path):
    fill = {"flight": mapping_flight, "out": tmp_path / "d.json", "missing": tmp_path / "nope"}
    code, _, err = run(kr_map, [a.format(**fill) for a in args])
    assert code == 2 and message in one_line(err), err
    assert not (tmp_path / "d.json").exists()


# -- kr-locate ---------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def kr_located(kr_mapped, locate_flight_folder, tmp_path_factory):
    """kr-locate --dictionary … --truth … --json on the second flight: (summary, track CSV path)."""
    track = tmp_path_factory.mktemp("kr-locate") / "track.csv"
    code, out, err = run(kr_locate, locate_args(locate_flight_folder, kr_mapped[2], track,
                                                "--truth", locate_flight_folder / "truth.csv", "--json"))
    assert code == 0, err
    return summary_of(out), track


def test_kr_locate_localizes_the_second_flight_and_scores_it_against_truth(kr_located, locate_flight_folder):
    summary = kr_located[0]
    assert LOCATE_KEYS | ERROR_KEYS <= set(summary)
    frames = len(read_truth(locate_flight_folder / "truth.csv"))
    assert summary["frames"] == frames
    assert 0 < summary["locked_frames"] <= frames
    assert summary["lock_rate"] == pytest.approx(summary["locked_frames"] / frames)
    assert summary["fps"] > 0
    assert summary["median_error_m"] < 5.0
    assert summary["median_error_m"] <= summary["max_error_m"] and summary["mean_error_m"] <= summary["rmse_m"]
    for key in ("geojson", "gpx", "png", "errors_png"):
        assert Path(summary[key]).is_file()


def test_kr_locate_track_csv_follows_the_contract(kr_located):
    summary, track = kr_located
    columns, rows = read_rows(track)
    assert columns[:len(TRACK_CONTRACT)] == TRACK_CONTRACT
    assert len(rows) == summary["frames"]
    assert [int(r["frame"]) for r in rows] == sorted(int(r["frame"]) for r in rows)
    assert {r["status"] for r in rows} <= {"lock", "coast", "nofix"}
    assert sum(r["status"] == "lock" for r in rows) == summary["locked_frames"]
    for r in rows:
        positioned = r["lat"] != "" and r["lon"] != ""
        assert positioned == (r["status"] != "nofix")
        assert (r["error_m"] != "") == positioned  # every positioned frame has a truth row


def _corrupt_csv(path: Path, change) -> None:
    columns, rows = read_rows(path)
    with path.open("w", newline="") as fh:
        writer = csv.DictWriter(fh, columns, lineterminator="\n")
        writer.writeheader()
        for row in rows:
            writer.writerow(change(row))


def _shifted(row: dict) -> dict:
    return {**row, "lat": f"{float(row['lat']) + 0.01:.8f}", "lon": f"{float(row['lon']) - 0.01:.8f}"}


def _blanked(row: dict) -> dict:
    return {**row, "lat": "", "lon": ""}


@pytest.mark.parametrize("telemetry_change", [_shifted, _blanked], ids=["gps-shifted", "gps-blanked"])
def test_kr_locate_never_reads_gps_or_truth(telemetry_change, kr_located, kr_mapped, locate_flight_folder,
                                            tmp_path):
    flight = tmp_path / "flight"
    shutil.copytree(locate_flight_folder, flight)
    _corrupt_csv(flight / "truth.csv", _shifted)       # a kilometre off
    _corrupt_csv(flight / "telemetry.csv", telemetry_change)
    track = tmp_path / "track.csv"
    code, out, err = run(kr_locate, locate_args(flight, kr_mapped[2], track, "--json"))
    assert code == 0, err
    assert not ERROR_KEYS & set(summary_of(out))
    _, clean = read_rows(kr_located[1])
    _, blind = read_rows(track)
    same = ["frame", "time_s", "lat", "lon", "alt_m", "heading_deg", "status", "matches", "inliers"]
    assert [[r[c] for c in same] for r in blind] == [[r[c] for c in same] for r in clean]
    assert all(r["error_m"] == "" for r in blind)


def test_kr_locate_streams_mavlink_2_to_a_udp_listener(kr_located, kr_mapped, locate_flight_folder, tmp_path):
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind(("127.0.0.1", 0))
        sock.settimeout(0.5)
        port = sock.getsockname()[1]
        code, _, err = run(kr_locate, locate_args(locate_flight_folder, kr_mapped[2], tmp_path / "track.csv",
                                                  "--mavlink", f"udpout:127.0.0.1:{port}", "--mavlink-profile", "both"))
        assert code == 0, err
        datagrams = []
        for _ in range(2000):  # bounded: the bridge is closed, what it sent is queued here
            try:
                datagrams.append(sock.recv(65535))
            except TimeoutError:
                break
    assert datagrams and all(d[0] == 0xFD for d in datagrams)
    parser = mav2.MAVLink(None)
    msgs = [msg for d in datagrams for msg in (parser.parse_buffer(d) or [])]
    assert kr_located[0]["locked_frames"] > 0  # so the stream must carry positions
    assert {"HEARTBEAT", "GLOBAL_POSITION_INT", "GPS_INPUT"} <= {msg.get_type() for msg in msgs}
    fixes = [m for m in msgs if m.get_type() == "GPS_INPUT" and m.fix_type == mav2.GPS_FIX_TYPE_3D_FIX]
    assert fixes and all(m.ignore_flags & mav2.GPS_INPUT_IGNORE_FLAG_SPEED_ACCURACY == 0 for m in fixes), \
        "the filter's velocity sigma reaches the autopilot as speed accuracy"


@pytest.mark.parametrize("args, message", [
    (["{flight}", "-o", "{out}"], "needs --dictionary"),
    (["{flight}", "-o", "{out}", "--dictionary", "{missing}"], "no such file"),
    (["{missing}", "-o", "{out}", "--dictionary", "{dictionary}"], "not a flight folder"),
    (["{flight}", "-o", "{out}", "--dictionary", "{dictionary}", "--prob-threshold", "0"], "prob-threshold"),
    (["{flight}", "-o", "{out}", "--dictionary", "{dictionary}", "--mavlink", "udp:nowhere"], "MAVLink URL"),
    (["{flight}", "-o", "{out}", "--dictionary", "{dictionary}", "--mavlink", "udpout:127.0.0.1:9",
      "--mavlink-rate", "0"], "MAVLink rate"),
    (["{flight}", "-o", "{out}", "--dictionary", "{dictionary}", "--mavlink", "udpout:127.0.0.1:9",
      "--mavlink-vision"], "profile autopilot or both"),
    (["{flight}", "-o", "{out}", "--dictionary", "{dictionary}", "--fallback", "sift"], "pass --map"),
    (["{flight}", "-o", "{out}", "--dictionary", "{dictionary}", "--mode", "fused"], "fused mode needs"),
    (["{flight}", "-o", "{out}", "--dictionary", "{dictionary}", "--gsd-factors", "1,x"], "separated by commas"),
    (["{flight}", "-o", "{out}", "--dictionary", "{dictionary}", "--gsd-factors", "1,0"], "0.2 to 5"),
    (["{flight}", "-o", "{out}", "--dictionary", "{dictionary}", "--track-mpx", "-1"], "--track-mpx"),
    (["{flight}", "-o", "{out}", "--dictionary", "{dictionary}", "--imu-tilt", "0"], "--imu-tilt"),
    (["{flight}", "-o", "{out}", "--dictionary", "{dictionary}", "--imu-tilt", "3"], "places no camera by keypoints"),
    (["{flight}", "-o", "{out}", "--dictionary", "{dictionary}", "--engine-option", "resize=0.5"],
     "key-region mode runs no keypoint engine"),
    (["{flight}", "-o", "{out}", "--dictionary", "{dictionary}", "--mode", "fused", "--map", "{flight}/frames/000000.jpg",
      "--engine-option", "ratio"], "give KEY=VALUE with a key of sift's"),
])
def test_kr_locate_bad_input_exits_2_with_one_line(args, message, kr_mapped, locate_flight_folder, tmp_path):
    fill = {"flight": locate_flight_folder, "out": tmp_path / "t.csv", "missing": tmp_path / "nope",
            "dictionary": kr_mapped[2]}
    code, _, err = run(kr_locate, [a.format(**fill) for a in args] + ["--detections", locate_flight_folder / DETECTIONS])
    assert code == 2 and message in one_line(err), err
    assert not (tmp_path / "t.csv").exists()


def test_kr_locate_falls_back_to_keypoints_where_no_cars_are_in_view(kr_mapped, locate_flight_folder, pipeline_world,
                                                                    tmp_path):
    # a detections file that lists every frame without a car: every key-region fix fails
    no_cars = tmp_path / "no-cars.json"
    no_cars.write_text(json.dumps({name: [] for name in json.loads((locate_flight_folder / DETECTIONS).read_text())}))
    argv = [locate_flight_folder, "--dictionary", kr_mapped[2], "--detections", no_cars, "-q", "--json",
            "--truth", locate_flight_folder / "truth.csv"]
    code, out, err = run(kr_locate, [*argv, "-o", tmp_path / "cars-only.csv"])
    assert code == 0, err  # a track that never locks is still a result, scored against nothing
    assert summary_of(out)["locked_frames"] == 0 and not ERROR_KEYS & set(summary_of(out))
    code, out, err = run(kr_locate, [*argv, "-o", tmp_path / "fallback.csv", "--fallback", "sift",
                                     "--map", pipeline_world / "map.tif"])
    assert code == 0, err
    summary = summary_of(out)
    assert LOCATE_KEYS <= set(summary) and summary["lock_rate"] > 0.25  # 10 of 18 frames when written
    assert summary["median_error_m"] < 5.0  # keypoint fixes, in the dictionary's frame
    assert "register" in summary["stage_seconds"]


def test_kr_locate_fuses_cars_keypoints_and_odometry_where_a_dictionary_and_a_map_are_given(
        kr_mapped, locate_flight_folder, pipeline_world, tmp_path):
    # no car in the first 9 frames: those fixes come from keypoints, and odometry joins every frame pair
    detections = json.loads((locate_flight_folder / DETECTIONS).read_text())
    few = tmp_path / "few-cars.json"
    few.write_text(json.dumps({name: [] if i < 9 else boxes
                               for i, (name, boxes) in enumerate(sorted(detections.items()))}))
    track = tmp_path / "fused.csv"
    code, out, err = run(kr_locate, [locate_flight_folder, "--dictionary", kr_mapped[2],
                                     "--map", pipeline_world / "map.tif", "--detections", few, "-o", track, "-q",
                                     "--json", "--truth", locate_flight_folder / "truth.csv"])
    assert code == 0, err
    summary = summary_of(out)
    assert summary["mode"] == "fused" and "odometry" in summary["stage_seconds"]
    sources = [row["sources"] for row in read_rows(track)[1]]
    assert any("keypoints" in s for s in sources[:9]) and any("key-region" in s for s in sources[9:])
    assert sum("odometry" in s for s in sources) >= len(sources) // 2, sources
    assert summary["median_error_m"] < 2.0


def test_kr_locate_refuses_the_truth_of_another_flight(kr_mapped, locate_flight_folder, tmp_path):
    truth = tmp_path / "truth.csv"
    shutil.copy(locate_flight_folder / "truth.csv", truth)
    _corrupt_csv(truth, lambda row: {**row, "frame": str(int(row["frame"]) + 1000)})
    code, _, err = run(kr_locate, locate_args(locate_flight_folder, kr_mapped[2], tmp_path / "t.csv", "--truth", truth))
    assert code == 2 and "no frame of it matches" in one_line(err), err
    assert not (tmp_path / "t.csv").exists()


def test_kr_locate_levels_an_unlogged_camera_tilt_from_the_frames_own_overlaps(kr_mapped, pipeline_world, tmp_path):
    from dataclasses import replace

    from keyregion.sim.fly import simulate_flight
    from keyregion.sim.world import load_world

    from .conftest import LOCATE_FLIGHT, labels_as_detections

    tilted = tmp_path / "tilted"
    simulate_flight(load_world(pipeline_world), replace(LOCATE_FLIGHT, camera_tilt_deg=15.0), tilted, progress=False)
    labels_as_detections(tilted)
    errors = {}
    for extra in ((), ("--level-from-overlaps",)):
        code, out, err = run(kr_locate, locate_args(tilted, kr_mapped[2], tmp_path / f"t{len(extra)}.csv",
                                                    "--truth", tilted / "truth.csv", "--json", *extra))
        assert code == 0, err
        errors[extra] = summary_of(out)["median_error_m"]
    assert errors[("--level-from-overlaps",)] < errors[()] / 2  # 15° at 35 m: ~12 m → ~3 m when measured


def test_kr_locate_runs_the_built_in_detector_when_given_no_detections_file(kr_mapped, detect_flight, tmp_path):
    # the detector's own flight (0.11 m/px, in CarNet's range); the dictionary is of another lot,
    # so what is checked is that kr-locate detects cars itself and goes on to match them
    track = tmp_path / "track.csv"
    code, out, err = run(kr_locate, [detect_flight, "--dictionary", kr_mapped[2], "-o", track, "-q", "--json"])
    assert code == 0, err
    summary = summary_of(out)
    assert summary["frames"] == len(read_rows(track)[1]) > 0
    # a frame is encoded only when its detector found at least three cars in it
    assert summary["stage_seconds"]["detect"] > 0 and "encode" in summary["stage_seconds"]


def _relogged_runs(source: Path, world: Path, tmp_path: Path, edit, flag: str) -> tuple[dict, dict, dict]:
    """kr-locate (SIFT) summaries of `source` with each telemetry row changed by `edit`, as logged and with
    `flag` (its track: tmp_path/flagged.csv), and of `source` itself with its log right."""
    flight = tmp_path / "flight"
    shutil.copytree(source, flight)
    rows = list(csv.DictReader((flight / "telemetry.csv").open()))
    for row in rows:
        edit(row)
    with (flight / "telemetry.csv").open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    argv = ["--mode", "sift", "--map", world / "map.tif", "-q", "--json", "--truth", source / "truth.csv"]
    summaries = []
    for folder, name, extra in ((flight, "logged", ()), (flight, "flagged", (flag,)), (source, "right", ())):
        code, out, err = run(kr_locate, [folder, *argv, "-o", tmp_path / f"{name}.csv", *extra])
        assert code == 0, err
        summaries.append(summary_of(out))
    return tuple(summaries)


def test_kr_locate_images_only_localizes_a_flight_whose_whole_log_is_wrong(locate_flight_folder, pipeline_world,
                                                                          tmp_path):
    # height logged twice too high, heading a quarter turn off, the attitude 20 deg off: kr-locate
    # believes the log and fails; --images-only searches the scale and finds the turn itself
    def wrong(row: dict) -> None:
        row.update(alt_m=f"{2 * float(row['alt_m']):.3f}", heading_deg=f"{(float(row['heading_deg']) + 90) % 360:.3f}",
                   pitch_deg="20.0", roll_deg="-20.0")

    believed, images, right = _relogged_runs(locate_flight_folder, pipeline_world, tmp_path, wrong, "--images-only")
    assert believed["lock_rate"] < 0.2 and images["lock_rate"] >= 0.6 * right["lock_rate"] > 0
    assert images["median_error_m"] < right["median_error_m"] + 1.0 and images["wrong_locks"] == 0
    _, track = read_rows(tmp_path / "flagged.csv")
    heights = [float(r["alt_m"]) for r in track if r["status"] == "lock"]
    truth_h = [float(r["alt_m"]) for r in csv.DictReader((locate_flight_folder / "truth.csv").open())]
    assert abs(np.median(heights) / np.median(truth_h) - 1) < 0.1  # the scale found, not the logged one


def test_kr_locate_no_compass_localizes_a_flight_whose_logged_heading_is_half_a_turn_off(
        locate_flight_folder, pipeline_world, tmp_path):
    # brighton-beach's reverse line: its yaw logged 180 deg off what its photos show
    def turned(row: dict) -> None:
        row["heading_deg"] = f"{(float(row['heading_deg']) + 180.0) % 360.0:.3f}"

    trusted, ignored, right = _relogged_runs(locate_flight_folder, pipeline_world, tmp_path, turned, "--no-compass")
    assert trusted["lock_rate"] < 0.2 and ignored["lock_rate"] >= max(0.8 * right["lock_rate"], 0.4)
    # the refused frames fitted half a turn from the log: kr-locate says so, and what to do
    assert any("half a turn from the logged heading" in w and "--no-compass" in w for w in trusted["warnings"])
    assert not any("half a turn" in w for w in ignored["warnings"] + right["warnings"])
    assert ignored["median_error_m"] < right["median_error_m"] + 1.0
