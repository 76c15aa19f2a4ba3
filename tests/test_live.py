"""Live input for kr-locate (`keyregion.live`): a simulated flight's frames written to a video
file as the source, a separate pymavlink process (tests/autopilot_player.py) playing that
flight's telemetry to the listener over UDP, kr-locate in SIFT mode against the flight's map.

Parts first (grabber on a real video file, listener fed real MAVLink messages), then the
command end to end.
"""

from __future__ import annotations

import contextlib
import csv
import json
import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mav2

from keyregion.cli.locate import main as kr_locate
from keyregion.flight import Flight, read_truth
from keyregion.errors import InputError
from keyregion.live import FrameGrabber, LiveConfig, TelemetryListener, interpolate, read_camera, unwrap_deg
from keyregion.sim.fly import FlightConfig, simulate_flight
from keyregion.sim.world import load_world
from tests.test_cli_map_locate import TRACK_CONTRACT, one_line, read_rows, run, summary_of

PLAYER = Path(__file__).with_name("autopilot_player.py")
LIVE_FLIGHT = FlightConfig(path="loop", altitude_m=45.0, width=320, height=180, fps=10.0, speed_mps=20.0, area_m=50.0,
                           seed=2)  # 0.1 s between frames, 2 m apart: SIFT against the map locks most of them
VIDEO_FRAMES = 24                   # 2.4 s of video, over the part of the flight SIFT locks best


def write_video(path: Path, images, fps: float) -> None:
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, images[0].shape[1::-1])
    assert writer.isOpened(), "this OpenCV cannot write MJPG .avi"
    for image in images:
        writer.write(cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
    writer.release()


def free_ports(n: int) -> list[int]:
    """n distinct free UDP ports: the sockets are held open together while the ports are picked, so
    two calls in a row cannot be handed the same port (the kernel may reuse one just closed)."""
    with contextlib.ExitStack() as stack:
        sockets = [stack.enter_context(socket.socket(socket.AF_INET, socket.SOCK_DGRAM)) for _ in range(n)]
        for s in sockets:
            s.bind(("127.0.0.1", 0))
        return [s.getsockname()[1] for s in sockets]


@pytest.fixture(scope="module")
def live_flight(pipeline_world, tmp_path_factory):
    """(video, its telemetry CSV on the video's clock, truth by video frame, flight.json): the
    first VIDEO_FRAMES frames of a simulated flight, frame k of the video at k / fps."""
    root = tmp_path_factory.mktemp("live")
    simulate_flight(load_world(pipeline_world), LIVE_FLIGHT, root / "flight", progress=False)
    flight = Flight.open(root / "flight")
    rows = flight.telemetry[:VIDEO_FRAMES]
    write_video(root / "flight.avi", [flight.read_frame(r.frame) for r in rows], flight.fps)
    with (root / "telemetry.csv").open("w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(["time_s", "alt_m", "heading_deg", "roll_deg", "pitch_deg"])
        for k, r in enumerate(rows):
            writer.writerow([k / flight.fps, r.alt_m, r.heading_deg, r.roll_deg, r.pitch_deg])
    truth = {t.frame: t for t in read_truth(root / "flight" / "truth.csv")}
    with (root / "truth.csv").open("w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(["frame", "time_s", "lat", "lon", "alt_m", "heading_deg"])
        for k, r in enumerate(rows):
            t = truth[r.frame]
            writer.writerow([k, k / flight.fps, t.lat, t.lon, t.alt_m, t.heading_deg])
    return root / "flight.avi", root / "telemetry.csv", root / "truth.csv", root / "flight" / "flight.json"


@contextlib.contextmanager
def autopilot(telemetry_csv: Path, port: int):
    """The player process streaming to udpin:127.0.0.1:port, stopped when the block ends."""
    player = subprocess.Popen([sys.executable, str(PLAYER), f"udpout:127.0.0.1:{port}", str(telemetry_csv),
                               "--wait-s", "30"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        yield player
    finally:
        player.kill()
        player.wait(timeout=10)
        player.stderr.close()


def live_args(live_flight, pipeline_world, port: int, out: Path, *extra) -> list:
    video, _, truth, camera = live_flight
    return ["--live", video, "--telemetry", f"udpin:127.0.0.1:{port}", "--camera", camera, "--mode", "sift",
            "--map", pipeline_world / "map.tif", "--truth", truth, "-o", out, "-q", "--json", *extra]


# -- the frame grabber -------------------------------------------------------------------------


def test_grabber_drops_frames_a_slow_consumer_cannot_take_and_keeps_the_newest(tmp_path):
    fps, n = 50.0, 30
    write_video(tmp_path / "v.avi", [np.full((48, 64, 3), 8 * i, np.uint8) for i in range(n)], fps)
    taken = []
    with FrameGrabber(str(tmp_path / "v.avi")).start() as grabber:
        while (frame := grabber.take()) is not None:
            taken.append(frame)
            time.sleep(0.05)   # 2.5 frame intervals of work per frame
    indices = [f.index for f in taken]
    assert grabber.grabbed == n and grabber.dropped == n - len(taken) > 0
    assert indices == sorted(set(indices)) and indices[-1] == n - 1   # in order; the last one is never lost
    # capture times are the file's own frame times, against the clock of its first frame
    times = np.array([f.time_s for f in taken])
    assert np.allclose(times - times[0], (np.array(indices) - indices[0]) / fps, atol=1e-6)
    assert grabber.ended == "the source ended"


def test_grabber_stamps_a_stream_by_arrival_and_never_waits_for_it(tmp_path):
    fps, n = 2.0, 20   # 10 s of video, were it paced
    write_video(tmp_path / "v.avi", [np.full((48, 64, 3), 8 * i, np.uint8) for i in range(n)], fps)
    source = (tmp_path / "v.avi").as_uri()   # file://…: opened as a stream, through FFmpeg
    taken = []
    with FrameGrabber(source).start() as grabber:
        while (frame := grabber.take()) is not None:
            taken.append(frame)
    assert grabber.kind == "stream" and grabber.grabbed == n
    assert taken[-1].time_s - taken[0].time_s < (n - 1) / fps / 2   # arrival times, not the file's


def test_grabber_refuses_a_file_that_is_not_there_or_not_a_video(tmp_path):
    with pytest.raises(InputError, match="no such video file"):
        FrameGrabber(str(tmp_path / "missing.avi"))
    (tmp_path / "text.avi").write_text("not a video\n")
    with pytest.raises(InputError, match="cannot be opened as a file"):
        FrameGrabber(str(tmp_path / "text.avi"))


# -- the telemetry listener --------------------------------------------------------------------


def _messages(system: int = 1, component: int = 1):
    """A MAVLink 2 encoder and a parser: messages as they come off a link (with their headers)."""
    sender, parser = mav2.MAVLink(None, srcSystem=system, srcComponent=component), mav2.MAVLink(None)
    sender.WIRE_PROTOCOL_VERSION = "2.0"

    def decoded(msg):
        return parser.decode(bytearray(msg.pack(sender)))

    return sender, decoded


def _feed(listener, boot_s: float, arrival: float, roll=0.0, pitch=0.0, yaw_deg=0.0, alt_m=40.0, hdg_deg=None,
          system=1, component=1) -> None:
    sender, decoded = _messages(system, component)
    ms = int(round(boot_s * 1000))
    listener.add(decoded(sender.attitude_encode(ms, math.radians(roll), math.radians(pitch), math.radians(yaw_deg),
                                                0, 0, 0)), arrival)
    hdg = 65535 if hdg_deg is None else int(round(hdg_deg * 100)) % 36000
    listener.add(decoded(sender.global_position_int_encode(ms, 0, 0, 0, int(alt_m * 1000), 0, 0, 0, hdg)), arrival)


def test_listener_interpolates_at_the_frame_time_on_the_least_delayed_clock():
    listener = TelemetryListener("udpin:127.0.0.1:1", LiveConfig(), connect=False)
    _feed(listener, 10.0, 100.03, roll=1.0, pitch=-2.0, yaw_deg=359.0, alt_m=40.0, hdg_deg=358.0)
    _feed(listener, 10.1, 100.18, roll=3.0, pitch=-4.0, yaw_deg=1.0, alt_m=42.0, hdg_deg=2.0)   # 50 ms late
    _feed(listener, 10.2, 100.23, roll=3.0, pitch=-4.0, yaw_deg=3.0, alt_m=42.0, hdg_deg=4.0)
    # the least delay (30 ms) maps boot time 10.05 to local 100.08
    row, why = listener.row_at(100.08, frame=7, time_s=1.5)
    assert why is None and (row.frame, row.time_s, row.lat, row.lon) == (7, 1.5, None, None)
    assert row.roll_deg == pytest.approx(2.0) and row.pitch_deg == pytest.approx(-3.0)
    assert row.alt_m == pytest.approx(41.0)
    assert min(row.heading_deg, 360 - row.heading_deg) == pytest.approx(0.0, abs=1e-6)  # hdg 358 → 2 across north


def test_listener_takes_the_attitude_yaw_where_the_autopilot_sends_no_heading():
    listener = TelemetryListener("udpin:127.0.0.1:1", LiveConfig(), connect=False)
    _feed(listener, 5.0, 50.0, yaw_deg=170.0)
    _feed(listener, 5.1, 50.1, yaw_deg=-170.0)   # ATTITUDE yaw is ±180
    row, _ = listener.row_at(50.05, 0, 0.0)
    assert row.heading_deg == pytest.approx(180.0)


def test_listener_without_compass_gives_rows_without_a_heading():
    listener = TelemetryListener("udpin:127.0.0.1:1", LiveConfig(compass=False), connect=False)
    _feed(listener, 5.0, 50.0, yaw_deg=170.0)
    _feed(listener, 5.1, 50.1, yaw_deg=172.0)
    row, _ = listener.row_at(50.05, 0, 0.0)
    assert row is not None and row.heading_deg is None and row.alt_m > 0


def test_listener_skips_a_frame_without_telemetry_on_both_sides_close_enough():
    listener = TelemetryListener("udpin:127.0.0.1:1", LiveConfig(max_gap_s=0.5), connect=False)
    assert listener.row_at(0.0, 0, 0.0) == (None, "no telemetry yet")
    _feed(listener, 1.0, 11.0)
    _feed(listener, 2.0, 12.0)   # a one-second hole in the stream
    _feed(listener, 2.1, 12.1)
    assert listener.row_at(11.5, 0, 0.0) == (None, "no attitude around the frame's time")
    assert listener.row_at(12.2, 0, 0.0) == (None, "no attitude around the frame's time")  # after the newest
    assert listener.row_at(12.05, 0, 0.0)[0] is not None
    _feed(listener, 2.2, 12.2, alt_m=-1.0)
    assert listener.row_at(12.2, 0, 0.0) == (None, "height at or below the ground")


def test_listener_ignores_other_components_and_systems_and_restarts_with_the_autopilot():
    listener = TelemetryListener("udpin:127.0.0.1:1", LiveConfig(), connect=False)
    _feed(listener, 5.0, 15.0, roll=5.0, component=154)   # a gimbal's attitude is not the vehicle's
    assert not listener.has_telemetry()
    _feed(listener, 5.0, 15.0, roll=1.0)
    _feed(listener, 5.1, 15.1, roll=1.0)
    _feed(listener, 5.05, 15.05, roll=30.0, system=2)     # another vehicle on the link
    assert listener.row_at(15.05, 0, 0.0)[0].roll_deg == pytest.approx(1.0)
    _feed(listener, 0.2, 20.0)                             # its boot clock went back: it rebooted
    _feed(listener, 0.3, 20.1)
    assert listener.reboots == 1 and listener.row_at(15.05, 0, 0.0)[0] is None
    assert listener.row_at(20.05, 0, 0.0)[0] is not None


def test_listener_takes_the_barometric_height_where_no_global_position_comes():
    listener = TelemetryListener("udpin:127.0.0.1:1", LiveConfig(), connect=False)
    sender, decoded = _messages()
    for boot_s, alt_m in ((3.0, 30.0), (3.1, 31.0)):
        listener.add(decoded(sender.attitude_encode(int(boot_s * 1000), 0, 0, 0, 0, 0, 0)), 10.0 + boot_s)
        listener.add(decoded(sender.altitude_encode(int(boot_s * 1e6), 0, 0, 0, alt_m, 0, 0)), 10.0 + boot_s)
    listener.add(decoded(sender.altitude_encode(1_765_000_000_000_000, 0, 0, 0, 99.0, 0, 0)), 13.15)  # UNIX time
    assert listener.row_at(13.05, 0, 0.0)[0].alt_m == pytest.approx(30.5)


def test_the_camera_is_read_from_a_flight_json_or_alone(live_flight, tmp_path):
    camera = read_camera(live_flight[3])
    alone = tmp_path / "camera.json"
    alone.write_text(json.dumps(camera.to_json()))
    assert read_camera(alone) == camera
    alone.write_text(json.dumps({"width": 320}))
    with pytest.raises(InputError, match="not a camera .*missing key"):
        read_camera(alone)


def test_interpolation_and_unwrapping_are_plain_functions():
    samples = [(0.0, (0.0, 10.0)), (1.0, (2.0, 20.0))]
    assert interpolate(samples, 0.25, 2.0) == pytest.approx((0.5, 12.5))
    assert interpolate(samples, 1.0, 2.0) == (2.0, 20.0)
    assert interpolate(samples, 0.5, 0.9) is None and interpolate(samples, -0.1, 2.0) is None
    assert unwrap_deg(350.0, 5.0) == pytest.approx(365.0) and unwrap_deg(10.0, 355.0) == pytest.approx(-5.0)
    assert unwrap_deg(None, -90.0) == pytest.approx(270.0)


# -- kr-locate --live end to end ---------------------------------------------------------------


@pytest.mark.parametrize("compass", [(), ("--no-compass",)], ids=["compass", "no-compass"])
def test_kr_locate_localizes_a_video_stream_with_live_autopilot_telemetry(compass, live_flight, pipeline_world,
                                                                          tmp_path):
    (port, out_port), out = free_ports(2), tmp_path / "live.csv"
    with autopilot(live_flight[1], port):
        code, stdout, err = run(kr_locate, live_args(live_flight, pipeline_world, port, out,
                                                     "--mavlink", f"udpout:127.0.0.1:{out_port}", *compass))
    assert code == 0, err
    summary, live = summary_of(stdout), summary_of(stdout)["live"]
    assert live["frames_grabbed"] == VIDEO_FRAMES and live["ended"] == "the source ended"
    assert live["frames_grabbed"] == summary["frames"] + live["frames_dropped"] + live["frames_without_telemetry"]
    assert summary["lock_rate"] > 0.8 and summary["median_error_m"] < 3.0, summary
    latency = live["latency_s"]
    assert 0 < latency["median"] <= latency["p90"] <= latency["max"]
    columns, rows = read_rows(out)
    assert columns[:len(TRACK_CONTRACT)] == TRACK_CONTRACT
    frames = [int(r["frame"]) for r in rows]   # the video's own frame numbers, in time order
    assert frames == sorted(set(frames)) and frames[-1] < VIDEO_FRAMES
    assert all(float(a["time_s"]) < float(b["time_s"]) for a, b in zip(rows, rows[1:]))


def _interrupt_after_first_position(port: int, stop: threading.Event) -> None:
    """Ctrl-C to this process once the MAVLink output carries a position (a frame was located)."""
    parser = mav2.MAVLink(None)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", port))
        s.settimeout(0.1)
        while not stop.is_set():
            with contextlib.suppress(socket.timeout):
                for msg in parser.parse_buffer(s.recv(4096)) or []:
                    if msg.get_type() == "GLOBAL_POSITION_INT" and signal.getsignal(signal.SIGINT) is not \
                            signal.default_int_handler:
                        os.kill(os.getpid(), signal.SIGINT)
                        return


def test_ctrl_c_ends_a_live_run_with_its_track_written(live_flight, pipeline_world, tmp_path):
    (port, out_port), out = free_ports(2), tmp_path / "stopped.csv"
    stop = threading.Event()
    watcher = threading.Thread(target=_interrupt_after_first_position, args=(out_port, stop), daemon=True)
    watcher.start()
    try:
        with autopilot(live_flight[1], port):
            code, stdout, err = run(kr_locate, live_args(live_flight, pipeline_world, port, out,
                                                         "--mavlink", f"udpout:127.0.0.1:{out_port}"))
    finally:
        stop.set()
        watcher.join(timeout=5)
    assert code == 130 and err.strip().splitlines()[-1] == "kr-locate: interrupted", err
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler   # the handlers from before are back
    summary = summary_of(stdout)
    assert summary["live"]["ended"] == "SIGINT" and summary["live"]["frames_grabbed"] < VIDEO_FRAMES
    _, rows = read_rows(out)
    assert len(rows) == summary["frames"] >= 1
    assert not list(tmp_path.glob("*.kr-tmp-*"))


@pytest.mark.parametrize("args, message", [
    (["--live", "{video}", "--camera", "{camera}"], "--live needs --telemetry URL"),
    (["{flight}", "--live", "{video}", "--telemetry", "udpin:127.0.0.1:9", "--camera", "{camera}"], "one of them"),
    ([], "give a FLIGHT folder or --live SOURCE"),
    (["--telemetry", "udpin:127.0.0.1:9"], "go with --live SOURCE"),
    (["--live", "{missing}", "--telemetry", "udpin:127.0.0.1:9", "--camera", "{camera}"], "no such video file"),
    (["--live", "{video}", "--telemetry", "udp:14550", "--camera", "{camera}"], "bad MAVLink URL"),
    (["--live", "{video}", "--telemetry", "udpin:127.0.0.1:9", "--camera", "{video}"], "{video}"),
    (["--live", "{video}", "--telemetry", "udpin:127.0.0.1:9", "--camera", "{camera}", "--realtime"],
     "--realtime: only with a FLIGHT folder"),
    (["--live", "{video}", "--telemetry", "udpin:127.0.0.1:9", "--camera", "{camera}", "--images-only"],
     "--images-only: only with a FLIGHT folder"),
    (["--live", "{video}", "--telemetry", "udpin:127.0.0.1:{port}", "--camera", "{camera}",
      "--telemetry-timeout", "0.3"], "no telemetry from udpin:127.0.0.1:"),
])
def test_kr_locate_bad_live_input_exits_2_with_one_line(args, message, live_flight, pipeline_world, tmp_path):
    video, _, _, camera = live_flight
    values = {"video": video, "camera": camera, "flight": camera.parent, "missing": tmp_path / "none.avi",
              "port": free_ports(1)[0]}
    argv = [a.format(**values) for a in args] + ["--mode", "sift", "--map", str(pipeline_world / "map.tif"),
                                                 "-o", str(tmp_path / "t.csv"), "-q"]
    code, _, err = run(kr_locate, argv)
    assert code == 2 and message.format(**values) in one_line(err), err
    assert not (tmp_path / "t.csv").exists()
