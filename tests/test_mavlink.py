"""MAVLink 2 output: wire format, leak-freedom, field values, the live stream's rate and predictions,
and an independent client (MAVSDK). What was sent is decoded with pymavlink's own parser.

Loopback only, bounded in packets and seconds; every receiver has a timeout.
"""

from __future__ import annotations

import json
import math
import socket
import time
from datetime import datetime, timezone

import pytest
from pymavlink.dialects.v20 import common as mav2

from keyregion.errors import InputError
from keyregion.filtering import FilterConfig
from keyregion.geo import LocalFrame, ground_distance_m
from keyregion.mavlink import (
    DEFAULT_URL,
    NOMINAL_UERE_M,
    Endpoint,
    Estimate,
    MavlinkBridge,
    MavlinkConfig,
    Pacer,
    decode_gps_input,
    gps_input_ignore_flags,
    gps_week_time,
    parse_url,
)
from keyregion.tracks import TrackPoint

TRUTH_ORIGIN = LocalFrame(48.1500, 11.6000)
DT = 0.1


ROLLOVER_UTC = datetime(2019, 4, 6, 23, 59, 42, tzinfo=timezone.utc)
"""GPS week 2048 began here (the second 10-bit week rollover; GPS was 18 s ahead of UTC)."""


def _point(frame: int, status: str, east: float, *, sigma: float = 2.0, time_s: float | None = None,
           alt: float | None = 60.0) -> TrackPoint:
    lat, lon = TRUTH_ORIGIN.to_latlon(east, 5.0)
    return TrackPoint(frame, frame * DT if time_s is None else time_s, status, lat=lat, lon=lon, alt_m=alt,
                      heading_deg=90.0, sigma_m=sigma, ve_mps=10.0, vn_mps=0.0, speed_sigma_mps=0.8)


# Frames 0 and 1 carry a position that must never go out (a careless caller passing the truth
# with `nofix`, a coast before any lock); 2-3 lock, 4-5 coast with growing sigma, 6 loses it, 7 locks.
TRACK = [
    _point(0, "nofix", 0.0),
    _point(1, "coast", 1.0),
    _point(2, "lock", 2.0, sigma=1.5),
    _point(3, "lock", 3.0, sigma=1.5),
    _point(4, "coast", 4.0, sigma=4.0),
    _point(5, "coast", 5.0, sigma=7.0),
    TrackPoint(6, 6 * DT, "nofix"),
    _point(7, "lock", 7.0, sigma=1.5),
]
FIRST_LOCK = TRACK[2]
WITH_POSITION = [p for p in TRACK if p.frame >= FIRST_LOCK.frame and p.status != "nofix"]
BY_TIME_MS = {round(p.time_s * 1000): p for p in TRACK}


def _receiver() -> socket.socket:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.settimeout(0.3)
    return sock


def _free_port(kind: int = socket.SOCK_DGRAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _datagrams(sock: socket.socket, limit: int = 500) -> list[bytes]:
    out = []
    for _ in range(limit):
        try:
            out.append(sock.recv(65535))
        except TimeoutError:
            break
    return out


def _parse(packets: list[bytes]) -> list:
    parser = mav2.MAVLink(None)
    msgs = [m for pkt in packets for m in parser.parse_buffer(pkt) or []]
    assert msgs and all(m.get_type() != "BAD_DATA" for m in msgs)
    return msgs


def _capture(config: MavlinkConfig, track: list[TrackPoint] = TRACK) -> tuple[list[bytes], list]:
    """Feed `track` to a bridge aimed at a raw UDP socket; the datagrams and pymavlink's parse of them."""
    with _receiver() as sock:
        with MavlinkBridge(f"udpout:127.0.0.1:{sock.getsockname()[1]}", config) as bridge:
            for point in track:
                bridge.send(point)
        packets = _datagrams(sock)
    return packets, _parse(packets)


def _has_position(msg) -> bool:
    kind = msg.get_type()
    if kind in ("GLOBAL_POSITION_INT", "GPS_RAW_INT", "GPS_INPUT", "GPS_GLOBAL_ORIGIN", "HOME_POSITION",
                "SET_GPS_GLOBAL_ORIGIN"):
        lat = getattr(msg, "lat", getattr(msg, "latitude", 0))
        lon = getattr(msg, "lon", getattr(msg, "longitude", 0))
        return (lat, lon) != (0, 0)
    return kind in ("VISION_POSITION_ESTIMATE", "ATTITUDE", "VFR_HUD")


def _time_ms(msg) -> int:
    if hasattr(msg, "time_boot_ms"):
        return msg.time_boot_ms
    return round((msg.time_usec if hasattr(msg, "time_usec") else msg.usec) / 1000)


@pytest.mark.parametrize("profile", ["gcs", "autopilot", "both"])
def test_stream_is_mavlink2_and_leak_free(profile):
    packets, msgs = _capture(MavlinkConfig(profile=profile, vision_position=profile != "gcs"))
    assert all(pkt[0] == 0xFD for pkt in packets), "every frame must be MAVLink 2 (0xFD)"

    first = next(i for i, m in enumerate(msgs) if _has_position(m))
    assert {m.get_type() for m in msgs[:first]} <= {"HEARTBEAT", "SYS_STATUS", "GPS_RAW_INT", "GPS_INPUT"}
    for m in msgs:
        if m.get_type() in ("GPS_RAW_INT", "GPS_INPUT") and not _has_position(m):
            assert m.fix_type == mav2.GPS_FIX_TYPE_NO_FIX
    timed = [m for m in msgs if _has_position(m) and m.get_type() != "VFR_HUD"]
    assert {BY_TIME_MS[_time_ms(m)].frame for m in timed} == {p.frame for p in WITH_POSITION}

    heartbeats = [m for m in msgs if m.get_type() == "HEARTBEAT"]
    assert heartbeats and {m.get_srcComponent() for m in heartbeats} == {1 if profile != "autopilot" else 191}
    if profile == "autopilot":
        assert {m.get_type() for m in msgs} == {"HEARTBEAT", "GPS_INPUT", "VISION_POSITION_ESTIMATE",
                                                "SET_GPS_GLOBAL_ORIGIN"}
        assert heartbeats[0].type == mav2.MAV_TYPE_ONBOARD_CONTROLLER
    else:
        assert heartbeats[0].type == mav2.MAV_TYPE_QUADROTOR
        assert heartbeats[0].autopilot == mav2.MAV_AUTOPILOT_GENERIC
        once = [m for m in msgs if m.get_type() in ("GPS_GLOBAL_ORIGIN", "HOME_POSITION")]
        assert sorted(m.get_type() for m in once) == ["GPS_GLOBAL_ORIGIN", "HOME_POSITION"]
        assert all(_time_ms(m) == round(FIRST_LOCK.time_s * 1000) for m in once)


def test_positions_agree_with_track_within_10_cm():
    _, msgs = _capture(MavlinkConfig(profile="both", vision_position=True))
    checked = set()
    for m in msgs:
        kind = m.get_type()
        if kind in ("GLOBAL_POSITION_INT", "GPS_RAW_INT", "GPS_INPUT") and _has_position(m):
            p = BY_TIME_MS[_time_ms(m)]
            assert ground_distance_m(m.lat / 1e7, m.lon / 1e7, p.lat, p.lon) < 0.1, (kind, p.frame)
            checked.add(kind)
        if kind == "GLOBAL_POSITION_INT":
            assert m.relative_alt == 60_000 and m.vy == 1000 and m.vx == 0 and m.hdg == 9000
        if kind == "VISION_POSITION_ESTIMATE":  # NED about the first lock
            p = BY_TIME_MS[_time_ms(m)]
            east, north = LocalFrame(FIRST_LOCK.lat, FIRST_LOCK.lon).to_enu(p.lat, p.lon)
            assert p.status == "lock"
            assert abs(m.x - north) < 0.01 and abs(m.y - east) < 0.01 and m.z == pytest.approx(-60.0)
            assert m.covariance[0] == pytest.approx(p.sigma_m ** 2)
            checked.add(kind)
        if kind == "HOME_POSITION":
            assert ground_distance_m(m.latitude / 1e7, m.longitude / 1e7, FIRST_LOCK.lat, FIRST_LOCK.lon) < 0.1
    assert checked == {"GLOBAL_POSITION_INT", "GPS_RAW_INT", "GPS_INPUT", "VISION_POSITION_ESTIMATE"}


def test_gps_input_lock_then_coast_degrades_honestly():
    _, msgs = _capture(MavlinkConfig(profile="autopilot"))
    decoded = [decode_gps_input(m) for m in msgs if m.get_type() == "GPS_INPUT"]
    gps = {round(d["time_s"] * 1000): d for d in decoded}
    locked, coasting, lost = gps[300], gps[500], gps[600]

    assert locked["fix_type"] == mav2.GPS_FIX_TYPE_3D_FIX
    assert locked["horiz_accuracy_m"] == pytest.approx(1.5) and locked["hdop"] == pytest.approx(1.5 / NOMINAL_UERE_M)
    assert locked["yaw_deg"] == pytest.approx(90.0)
    assert (locked["ve_mps"], locked["vn_mps"], locked["vd_mps"]) == (pytest.approx(10.0), 0.0, 0.0)
    assert locked["alt_msl_m"] == pytest.approx(60.0) and locked["satellites"] == 10
    assert locked["vert_accuracy_m"] == pytest.approx(1.5) and locked["speed_accuracy_mps"] == pytest.approx(0.8)

    assert coasting["fix_type"] == mav2.GPS_FIX_TYPE_2D_FIX
    assert coasting["horiz_accuracy_m"] == pytest.approx(7.0) and coasting["hdop"] == pytest.approx(3.5)
    assert locked["horiz_accuracy_m"] < gps[400]["horiz_accuracy_m"] < coasting["horiz_accuracy_m"]
    assert coasting["yaw_deg"] is None, "a coasting heading is a prediction, not a yaw measurement"

    for no_fix in (gps[0], gps[100], lost):  # before the first lock, and after losing it
        assert no_fix["fix_type"] == mav2.GPS_FIX_TYPE_NO_FIX and no_fix["lat"] is None
        assert no_fix["horiz_accuracy_m"] is None


def test_mavsdk_ground_station_sees_the_track():
    """MAVSDK (its own C++ MAVLink stack, libmav for raw messages) as an independent receiver."""
    from mavsdk import ComponentType, Configuration, ConnectionResult, Mavsdk
    from mavsdk.plugins.mavlink_direct import MavlinkDirect
    from mavsdk.plugins.telemetry import FixType, Telemetry

    port = _free_port()
    gcs = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    try:
        assert gcs.add_any_connection(f"udpin://127.0.0.1:{port}") == ConnectionResult.SUCCESS
        with MavlinkBridge(f"udpout:127.0.0.1:{port}", MavlinkConfig(profile="both")) as bridge:
            vehicle = gcs.first_autopilot(8.0)
            assert vehicle is not None, "MAVSDK saw no autopilot heartbeat on component 1"
            telemetry, direct = Telemetry(vehicle), MavlinkDirect(vehicle)
            positions, gps_inputs = [], []
            telemetry.subscribe_position(lambda pos, _: positions.append(pos))
            direct.subscribe_message("GPS_INPUT", lambda msg, _: gps_inputs.append(msg.fields_json))
            for point in TRACK:
                bridge.send(point)
                time.sleep(0.02)
            deadline = time.monotonic() + 5.0
            while (len(positions) < len(WITH_POSITION) or len(gps_inputs) < len(TRACK)) and time.monotonic() < deadline:
                time.sleep(0.05)
            home, fix = telemetry.home(), telemetry.gps_info().fix_type

        assert len(positions) == len(WITH_POSITION), "MAVSDK got a position it should not, or missed one"
        for pos, sent in zip(positions, WITH_POSITION):
            assert ground_distance_m(pos.latitude_deg, pos.longitude_deg, sent.lat, sent.lon) < 0.1
            assert pos.relative_altitude_m == pytest.approx(60.0, abs=0.01)
        assert ground_distance_m(home.latitude_deg, home.longitude_deg, FIRST_LOCK.lat, FIRST_LOCK.lon) < 0.1
        assert fix == FixType.FIX_3D  # the last frame is a lock

        decoded = [json.loads(j) for j in gps_inputs]
        assert [d["fix_type"] for d in decoded] == [1, 1, 3, 3, 2, 2, 1, 3]
        assert [d["horiz_accuracy"] for d in decoded if d["fix_type"] >= 2] == [1.5, 1.5, 4.0, 7.0, 1.5]
    finally:
        gcs.destroy()


def test_heartbeat_keeps_its_rate_without_frames_and_stops_on_close():
    with _receiver() as sock:
        bridge = MavlinkBridge(f"udpout:127.0.0.1:{sock.getsockname()[1]}", MavlinkConfig(heartbeat_hz=10.0))
        time.sleep(0.55)
        bridge.close()
        bridge.close()  # idempotent
        parser = mav2.MAVLink(None)
        got = [m.get_type() for pkt in _datagrams(sock) for m in parser.parse_buffer(pkt) or []]
        assert 4 <= got.count("HEARTBEAT") <= 8 and got.count("SYS_STATUS") == got.count("HEARTBEAT")
        time.sleep(0.3)
        assert _datagrams(sock) == []
    for call in (bridge.send, bridge.update):
        with pytest.raises(RuntimeError):
            call(TRACK[2])


def test_udpin_and_tcpin_answer_once_the_peer_speaks():
    """Listening links learn their peer by reading, which the heartbeat thread does."""
    port = _free_port()
    with MavlinkBridge(f"udpin:127.0.0.1:{port}", MavlinkConfig(heartbeat_hz=10.0)), _receiver() as peer:
        gcs = mav2.MAVLink(None, srcSystem=255, srcComponent=190)
        hello = gcs.heartbeat_encode(mav2.MAV_TYPE_GCS, mav2.MAV_AUTOPILOT_INVALID, 0, 0, mav2.MAV_STATE_ACTIVE)
        peer.sendto(hello.pack(gcs), ("127.0.0.1", port))
        assert peer.recv(65535)[0] == 0xFD

    port = _free_port(socket.SOCK_STREAM)
    with (MavlinkBridge(f"tcpin:127.0.0.1:{port}", MavlinkConfig(heartbeat_hz=10.0)),
          socket.create_connection(("127.0.0.1", port), timeout=2.0) as peer):
        assert peer.recv(1)[0] == 0xFD


@pytest.mark.parametrize("url", ["", "udp:127.0.0.1:14550", "udpout:127.0.0.1", "udpout:127.0.0.1:70000",
                                 "tcp::5760", "udpin://127.0.0.1:14550", "/dev/ttyUSB0", "/dev/ttyUSB0:fast",
                                 "COM3:57600", "127.0.0.1:14550"])
def test_bad_url_is_one_line_input_error(url):
    with pytest.raises(InputError, match="udpout:HOST:PORT") as err:
        MavlinkBridge(url)
    assert "\n" not in str(err.value)


def test_url_forms():
    assert parse_url(DEFAULT_URL) == Endpoint("udpout:127.0.0.1:14550")
    assert parse_url("tcp:localhost:5760") == Endpoint("tcp:localhost:5760")
    assert parse_url("tcpin:0.0.0.0:5760") == Endpoint("tcpin:0.0.0.0:5760")
    assert parse_url("/dev/ttyUSB0:57600") == parse_url("/dev/ttyUSB0,57600") == Endpoint("/dev/ttyUSB0", 57600)


def test_unreachable_link_is_input_error():
    port = _free_port(socket.SOCK_STREAM)  # nobody listens
    with pytest.raises(InputError, match="cannot open MAVLink URL"):
        MavlinkBridge(f"tcp:127.0.0.1:{port}")


def test_config_checks_and_component_defaults():
    assert MavlinkConfig().component_id == 1
    assert MavlinkConfig(profile="autopilot").component_id == mav2.MAV_COMP_ID_ONBOARD_COMPUTER
    assert MavlinkConfig(profile="autopilot", component_id=1).component_id == 1
    for bad in ({"profile": "qgc"}, {"system_id": 0}, {"heartbeat_hz": 0.0}, {"satellites": 300},
                {"rate_hz": 0.0}, {"rate_hz": float("nan")}, {"rate_hz": 100.0}, {"home_period_s": -1.0},
                {"lock_hold_s": float("inf")}, {"start_utc": datetime(2026, 1, 1)}, {"vision_position": True}):
        with pytest.raises(InputError) as err:
            MavlinkConfig(**bad)
        assert "\n" not in str(err.value)


def test_mavlink1_link_is_refused(monkeypatch):
    from pymavlink import mavutil
    from pymavlink.dialects.v10 import common as mav1

    class V1Link:
        WIRE_PROTOCOL_VERSION = "1.0"
        mav = mav1.MAVLink(None)
        closed = False

        def close(self):
            V1Link.closed = True

    monkeypatch.setattr(mavutil, "mavlink_connection", lambda *a, **k: V1Link())
    with pytest.raises(RuntimeError, match="not 2.0"):
        MavlinkBridge(DEFAULT_URL)
    assert V1Link.closed


class FakeClock:
    def __init__(self) -> None:
        self.now = 100.0
        self.slept: list[float] = []

    def __call__(self) -> float:
        return self.now

    def sleep(self, seconds: float) -> None:
        self.slept.append(seconds)
        self.now += seconds


def test_pacer_replays_track_time_on_a_monotonic_schedule():
    clock = FakeClock()
    pacer = Pacer(clock=clock, sleep=clock.sleep)
    assert pacer.wait(5.0) == 0.0  # the first frame anchors the schedule
    clock.now += 0.1  # 0.1 s of processing
    assert pacer.wait(5.5) == pytest.approx(0.4)
    clock.now += 1.0  # a slow frame: behind schedule, no sleep, no re-anchoring
    assert pacer.wait(6.0) == 0.0
    assert pacer.wait(7.0) == pytest.approx(0.5)
    assert clock.now == pytest.approx(102.0)

    fast = Pacer(speed=2.0, clock=clock, sleep=clock.sleep)
    fast.wait(0.0)
    assert fast.wait(1.0) == pytest.approx(0.5)
    with pytest.raises(InputError):
        Pacer(speed=0.0)


def test_pacer_really_sleeps_briefly():
    pacer = Pacer()
    start = time.monotonic()
    for t in (0.0, 0.05, 0.1):
        pacer.wait(t)
    assert 0.09 <= time.monotonic() - start < 0.5


# -- GPS_INPUT field by field ----------------------------------------------------------------


def test_gps_week_time_counts_from_the_gps_epoch_with_leap_seconds():
    assert gps_week_time(ROLLOVER_UTC) == (2048, 0)
    assert gps_week_time(datetime(2019, 4, 6, 23, 59, 43, 250000, tzinfo=timezone.utc)) == (2048, 1250)
    assert gps_week_time(datetime(2019, 4, 6, 23, 59, 41, tzinfo=timezone.utc)) == (2047, 604_799_000)


def test_gps_input_carries_every_field_of_the_filter():
    config = MavlinkConfig(profile="autopilot", gps_id=2, satellites=12, ground_alt_msl_m=200.0, start_utc=ROLLOVER_UTC)
    first = _point(1, "lock", 0.0, sigma=1.2, time_s=10.0, alt=60.0)
    climbing = _point(2, "lock", 5.0, sigma=1.2, time_s=10.5, alt=61.0)  # +1 m in 0.5 s: 2 m/s up
    _, msgs = _capture(config, [first, climbing])
    sent = [m for m in msgs if m.get_type() == "GPS_INPUT"][-1]
    assert sent.ignore_flags == 0, "every field is provided, none may be flagged"
    assert (sent.time_usec, sent.gps_id, sent.time_week, sent.time_week_ms) == (10_500_000, 2, 2048, 10_500)
    assert sent.fix_type == mav2.GPS_FIX_TYPE_3D_FIX and sent.satellites_visible == 12
    assert ground_distance_m(sent.lat / 1e7, sent.lon / 1e7, climbing.lat, climbing.lon) < 0.02
    assert sent.alt == pytest.approx(261.0)
    assert (sent.vn, sent.ve, sent.vd) == (pytest.approx(0.0), pytest.approx(10.0), pytest.approx(-2.0))
    assert (sent.horiz_accuracy, sent.vert_accuracy, sent.speed_accuracy) == (
        pytest.approx(1.2), pytest.approx(1.2), pytest.approx(0.8))
    assert sent.hdop == pytest.approx(1.2 / NOMINAL_UERE_M) and sent.vdop == pytest.approx(1.2 / NOMINAL_UERE_M)
    assert sent.yaw == 9000


F = mav2


@pytest.mark.parametrize("change, flags", [
    ({}, 0),
    ({"alt_agl_m": None}, F.GPS_INPUT_IGNORE_FLAG_ALT | F.GPS_INPUT_IGNORE_FLAG_VDOP
     | F.GPS_INPUT_IGNORE_FLAG_VERTICAL_ACCURACY),
    ({"sigma_m": None}, F.GPS_INPUT_IGNORE_FLAG_HDOP | F.GPS_INPUT_IGNORE_FLAG_HORIZONTAL_ACCURACY
     | F.GPS_INPUT_IGNORE_FLAG_VDOP | F.GPS_INPUT_IGNORE_FLAG_VERTICAL_ACCURACY),
    ({"vd_mps": None}, F.GPS_INPUT_IGNORE_FLAG_VEL_VERT),
    ({"speed_sigma_mps": None}, F.GPS_INPUT_IGNORE_FLAG_SPEED_ACCURACY),
    ({"ve_mps": None}, F.GPS_INPUT_IGNORE_FLAG_VEL_HORIZ | F.GPS_INPUT_IGNORE_FLAG_VEL_VERT
     | F.GPS_INPUT_IGNORE_FLAG_SPEED_ACCURACY),
    ({"status": "nofix"}, 255),
])
def test_ignore_flags_name_exactly_the_fields_not_provided(change, flags):
    full = Estimate(1.0, "lock", 48.15, 11.6, 60.0, 1.5, 0.8, 0.0, 10.0, -0.5, 90.0)
    assert gps_input_ignore_flags(Estimate(**{**full.__dict__, **change})) == flags


def test_prediction_follows_the_filter_model():
    frame = LocalFrame(48.15, 11.6)
    now = Estimate(1.0, "lock", 48.15, 11.6, 60.0, 1.5, 0.8, 0.0, 10.0, -2.0, 90.0, yaw_deg=90.0)
    later = now.predicted(0.5, frame, accel_sigma_mps2=2.0)
    east, north = frame.to_enu(later.lat, later.lon)
    assert (east, north) == (pytest.approx(5.0, abs=1e-3), pytest.approx(0.0, abs=1e-3))
    assert later.time_s == 1.5 and later.alt_agl_m == pytest.approx(61.0)  # 2 m/s up
    assert later.sigma_m == pytest.approx(math.sqrt(1.5 ** 2 + 0.25 * 0.8 ** 2 + 4.0 * 0.5 ** 4 / 4))
    assert later.speed_sigma_mps == pytest.approx(math.sqrt(0.8 ** 2 + 4.0 * 0.25))
    assert later.yaw_deg is None and later.status == "lock"


# -- the live stream -------------------------------------------------------------------------


def test_live_stream_predicts_at_5_hz_between_1_hz_frames_and_never_leaks():
    """Frames at 1 Hz: a nofix (carrying a position a careless caller left in), then two locks.

    The filter's coast_s is 0.8 s and a lock holds 0.4 s, so between the locks the stream goes
    3D (predicted lock), 2D (predicted coast), then no fix, all inside one second; home repeats
    every 0.5 s. Every check reads the decoded messages' own timestamps, so it is exact whatever
    the machine's load."""
    hold, coast, east_speed = 0.4, 0.8, 10.0
    config = MavlinkConfig(profile="both", vision_position=True, rate_hz=5.0, home_period_s=0.5, lock_hold_s=hold,
                           start_utc=ROLLOVER_UTC, filter_config=FilterConfig(coast_s=coast))
    careless = _point(0, "nofix", 0.0, time_s=0.0)
    locks = [_point(1, "lock", 0.0, sigma=1.0, time_s=1.0), _point(2, "lock", 10.0, sigma=1.0, time_s=2.0)]
    with _receiver() as sock:
        with MavlinkBridge(f"udpout:127.0.0.1:{sock.getsockname()[1]}", config) as bridge:
            start = time.monotonic()
            for point in (careless, *locks):
                time.sleep(max(0.0, start + point.time_s - time.monotonic()))
                bridge.update(point)
            time.sleep(max(0.0, start + 2.5 - time.monotonic()))
        packets = _datagrams(sock, limit=2000)
    msgs = _parse(packets)
    assert all(pkt[0] == 0xFD for pkt in packets)

    gps = [m for m in msgs if m.get_type() == "GPS_INPUT"]
    times = [m.time_usec / 1e6 for m in gps]
    assert times == sorted(times) and len(set(times)) == len(times), "timestamps only go forward"
    span = times[-1] - times[0]
    assert span > 2.3 and (len(times) - 1) / span >= 5.0 * 0.98, f"{len(times)} GPS_INPUT over {span:.2f} s"
    assert max(b - a for a, b in zip(times, times[1:])) < 0.245, "ArduPilot: two gaps over 245 ms = unhealthy GPS"
    assert {m.time_week for m in gps} == {2048}
    assert all(abs(m.time_week_ms - m.time_usec / 1000) <= 1 for m in gps)

    # A lock is known from its first report on (sent by update(), the only one with a yaw); a tick
    # of the thread between the frame's time and that call still speaks of what came before.
    firsts = [i for i, m in enumerate(gps) if m.yaw != 0]
    assert len(firsts) == 2 and all(0 <= times[i] - lock.time_s < 0.1 for i, lock in zip(firsts, locks))
    seen = {1: 0, 2: 0, 3: 0}
    for i, (m, t) in enumerate(zip(gps, times)):
        known = [lock for first, lock in zip(firsts, locks) if first <= i]
        if not known:
            assert m.fix_type == mav2.GPS_FIX_TYPE_NO_FIX and (m.lat, m.lon) == (0, 0) and m.ignore_flags == 255
            continue
        lock = known[-1]
        age = t - lock.time_s
        expected = 3 if age <= hold else 2 if age <= coast else 1
        assert m.fix_type == expected, (t, age)
        seen[expected] += 1
        if expected == 1:
            assert (m.lat, m.lon) == (0, 0)
            continue
        east, north = TRUTH_ORIGIN.to_enu(m.lat / 1e7, m.lon / 1e7)
        lock_east, _ = TRUTH_ORIGIN.to_enu(lock.lat, lock.lon)
        assert east == pytest.approx(lock_east + east_speed * age, abs=0.05) and north == pytest.approx(5.0, abs=0.05)
        grown = math.sqrt(1.0 + age ** 2 * 0.8 ** 2 + 4.0 * age ** 4 / 4)
        assert m.horiz_accuracy == pytest.approx(grown, rel=1e-4)
        assert m.speed_accuracy == pytest.approx(math.sqrt(0.8 ** 2 + 4.0 * age ** 2), rel=1e-4)
        assert (m.yaw != 0) == (i in firsts)
    assert all(seen.values()), seen

    vision = [m for m in msgs if m.get_type() == "VISION_POSITION_ESTIMATE"]
    assert vision and all(m.usec / 1e6 >= 1.0 for m in vision)
    accuracy = {m.time_usec: m.horiz_accuracy for m in gps}
    for m in vision:
        assert m.covariance[0] == pytest.approx(accuracy[m.usec] ** 2, rel=1e-5), "the same sigma as GPS_INPUT"
        t = m.usec / 1e6
        assert (t - (1.0 if t < 2.0 else 2.0)) <= hold, "vision positions only from a fresh lock"
        assert m.reset_counter == (0 if t < 2.0 else 1), "the second lock starts a new track"
        assert [i for i, v in enumerate(m.covariance) if v] == [0, 6, 11, 15, 18, 20], "diagonal of the triangle"
        assert m.covariance[0] == m.covariance[6] == m.covariance[11]
        assert m.covariance[15] == m.covariance[18] == m.covariance[20] == pytest.approx(math.pi ** 2)

    for kind in ("HOME_POSITION", "GPS_GLOBAL_ORIGIN", "SET_GPS_GLOBAL_ORIGIN"):
        repeats = [m for m in msgs if m.get_type() == kind]
        assert len(repeats) >= 3, f"{kind} is repeated for late joiners"
        lat, lon = (getattr(repeats[0], "latitude"), getattr(repeats[0], "longitude"))
        assert all((m.latitude, m.longitude) == (lat, lon) for m in repeats)
        assert ground_distance_m(lat / 1e7, lon / 1e7, locks[0].lat, locks[0].lon) < 0.05
    first_lock_index = next(i for i, m in enumerate(msgs) if _has_position(m))
    assert not any(_has_position(m) for m in msgs[:first_lock_index])
    assert {m.get_type() for m in msgs[:first_lock_index]} <= {"HEARTBEAT", "SYS_STATUS", "GPS_RAW_INT", "GPS_INPUT"}
    positions = [m for m in msgs if m.get_type() == "GLOBAL_POSITION_INT"]
    assert len(positions) >= 5 * 0.9 and all(m.time_boot_ms >= 1000 for m in positions)


def test_update_refuses_points_out_of_time_order():
    with _receiver() as sock, MavlinkBridge(f"udpout:127.0.0.1:{sock.getsockname()[1]}") as bridge:
        bridge.update(_point(1, "lock", 0.0, time_s=5.0))
        with pytest.raises(InputError, match="time order"):
            bridge.update(_point(2, "lock", 1.0, time_s=4.0))
