"""MAVLink 2 output: wire format, leak-freedom, field values, and an independent client (MAVSDK).

Loopback only, bounded in packets and seconds; every receiver has a timeout.
"""

from __future__ import annotations

import json
import socket
import time

import pytest
from pymavlink.dialects.v20 import common as mav2

from keyregion.errors import InputError
from keyregion.geo import LocalFrame, ground_distance_m
from keyregion.mavlink import (
    DEFAULT_URL,
    Endpoint,
    MavlinkBridge,
    MavlinkConfig,
    Pacer,
    decode_gps_input,
    parse_url,
)
from keyregion.tracks import TrackPoint

TRUTH_ORIGIN = LocalFrame(48.1500, 11.6000)
DT = 0.1


def _point(frame: int, status: str, east: float, *, sigma: float = 2.0) -> TrackPoint:
    lat, lon = TRUTH_ORIGIN.to_latlon(east, 5.0)
    return TrackPoint(frame, frame * DT, status, lat=lat, lon=lon, alt_m=60.0, heading_deg=90.0,
                      sigma_m=sigma, ve_mps=10.0, vn_mps=0.0)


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


def _capture(config: MavlinkConfig, track: list[TrackPoint] = TRACK) -> tuple[list[bytes], list]:
    """Feed `track` to a bridge aimed at a raw UDP socket; the datagrams and pymavlink's parse of them."""
    with _receiver() as sock:
        with MavlinkBridge(f"udpout:127.0.0.1:{sock.getsockname()[1]}", config) as bridge:
            for point in track:
                bridge.send(point)
        packets = _datagrams(sock)
    parser = mav2.MAVLink(None)
    msgs = [m for pkt in packets for m in parser.parse_buffer(pkt) or []]
    assert msgs and all(m.get_type() != "BAD_DATA" for m in msgs)
    return packets, msgs


def _has_position(msg) -> bool:
    kind = msg.get_type()
    if kind in ("GLOBAL_POSITION_INT", "GPS_RAW_INT", "GPS_INPUT", "GPS_GLOBAL_ORIGIN", "HOME_POSITION"):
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
    packets, msgs = _capture(MavlinkConfig(profile=profile, vision_position=True))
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
        assert {m.get_type() for m in msgs} == {"HEARTBEAT", "GPS_INPUT", "VISION_POSITION_ESTIMATE"}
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
    assert locked["horiz_accuracy_m"] == pytest.approx(1.5) and locked["hdop"] == pytest.approx(1.5)
    assert locked["yaw_deg"] == pytest.approx(90.0)
    assert (locked["ve_mps"], locked["vn_mps"]) == (pytest.approx(10.0), pytest.approx(0.0))
    assert locked["alt_msl_m"] == pytest.approx(60.0) and locked["satellites"] == 10
    assert locked["vd_mps"] is None and locked["vert_accuracy_m"] is None and locked["speed_accuracy_mps"] is None

    assert coasting["fix_type"] == mav2.GPS_FIX_TYPE_2D_FIX
    assert coasting["horiz_accuracy_m"] == pytest.approx(7.0) and coasting["hdop"] == pytest.approx(7.0)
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
    with pytest.raises(RuntimeError):
        bridge.send(TRACK[2])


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
    for bad in ({"profile": "qgc"}, {"system_id": 0}, {"heartbeat_hz": 0.0}, {"satellites": 300}):
        with pytest.raises(InputError):
            MavlinkConfig(**bad)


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
