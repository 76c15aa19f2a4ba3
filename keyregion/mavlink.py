"""MAVLink 2 output of kr-locate: the estimated track as telemetry for a ground station or an autopilot.

Profiles (`MavlinkConfig.profile`):

- ``gcs``: the bridge poses as the vehicle (HEARTBEAT from component 1, a quadrotor with a
  generic autopilot) and streams GLOBAL_POSITION_INT, GPS_RAW_INT, ATTITUDE, VFR_HUD and
  SYS_STATUS, plus GPS_GLOBAL_ORIGIN and HOME_POSITION once at the first lock, so that
  QGroundControl (or MAVSDK) draws the aircraft on its map.
- ``autopilot``: the bridge is a companion computer feeding a flight controller: GPS_INPUT
  (ArduPilot ``GPS_TYPE = 14``, "MAV") and, if asked, VISION_POSITION_ESTIMATE. Its HEARTBEAT
  says onboard controller from component 191, so it is never mistaken for the autopilot.
- ``both``: everything, as the vehicle; for a link with no real autopilot on it (demos, logs).

Leak-free by construction: no message carries a position before the first ``lock`` point, and
``nofix`` points carry none. While coasting the fix is reported as 2D (degraded) with accuracy
fields that grow with the filter's sigma, so nobody mistakes a prediction for a measurement.
"""

from __future__ import annotations

import math
import os
import re
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from types import ModuleType
from typing import Any

from pymavlink.dialects.v20 import common as mav2  # message definitions only: no mavutil, no environment

from .errors import InputError
from .geo import LocalFrame
from .tracks import TrackPoint

DEFAULT_URL = "udpout:127.0.0.1:14550"
"""QGroundControl listens on UDP 14550 by default."""
PROFILES = ("gcs", "autopilot", "both")
URL_FORMS = "udpout:HOST:PORT, udpin:HOST:PORT, tcp:HOST:PORT, tcpin:HOST:PORT or /dev/DEVICE:BAUD (or ,BAUD)"

_NET_URL = re.compile(r"(?P<scheme>udpout|udpin|tcp|tcpin):(?P<host>[^:/\s]+):(?P<port>\d{1,5})")
_SERIAL_URL = re.compile(r"(?P<device>/dev/[^:,\s]+)[:,](?P<baud>\d{1,8})")
_POLL_S = 0.1
"""How often the background thread reads the link: udpin/tcpin only learn their peer by reading."""
_U16_UNKNOWN = 65535
_NOT_MEASURED_RAD2 = math.pi ** 2
"""VISION_POSITION_ESTIMATE angle variance: roll, pitch and yaw come from no measured covariance."""
_SENSORS = mav2.MAV_SYS_STATUS_SENSOR_GPS | mav2.MAV_SYS_STATUS_SENSOR_VISION_POSITION


@dataclass(frozen=True)
class Endpoint:
    """A parsed `--mavlink` URL: the pymavlink device string, and the baud rate for serial."""

    device: str
    baud: int | None = None


def parse_url(url: str) -> Endpoint:
    """Check a MAVLink URL early (the CLI can call this before any frame is processed)."""
    text = url.strip()
    if m := _NET_URL.fullmatch(text):
        if 1 <= int(m["port"]) <= 65535:
            return Endpoint(f"{m['scheme']}:{m['host']}:{int(m['port'])}")
    elif (m := _SERIAL_URL.fullmatch(text)) and int(m["baud"]) > 0:
        return Endpoint(m["device"], int(m["baud"]))
    raise InputError(f"bad MAVLink URL {url!r}: use {URL_FORMS} (default {DEFAULT_URL})")


@dataclass(frozen=True)
class MavlinkConfig:
    """What the bridge sends and as whom.

    `component_id` None means 1 for ``gcs``/``both`` (MAVSDK and QGroundControl only take an
    autopilot on component 1) and 191 (onboard computer) for ``autopilot``, where component 1
    of the same system is the real flight controller. `ground_alt_msl_m` is the ground's height
    above mean sea level: track altitudes are above ground, MAVLink's `alt` fields are MSL.
    `satellites` is a stand-in count reported while there is a fix; no satellites are involved,
    but ArduPilot's EKF GPS checks (EK3_GPS_CHECK) refuse fewer than 6. `speed_accuracy_mps`
    is sent when given; the track carries no velocity sigma, so it is flagged unknown otherwise.
    """

    profile: str = "gcs"
    system_id: int = 1
    component_id: int | None = None
    heartbeat_hz: float = 1.0
    ground_alt_msl_m: float = 0.0
    gps_id: int = 0
    satellites: int = 10
    speed_accuracy_mps: float | None = None
    vision_position: bool = False

    def __post_init__(self) -> None:
        if self.profile not in PROFILES:
            raise InputError(f"MAVLink profile {self.profile!r} is not one of {', '.join(PROFILES)}")
        if self.component_id is None:
            default = mav2.MAV_COMP_ID_ONBOARD_COMPUTER if self.profile == "autopilot" else mav2.MAV_COMP_ID_AUTOPILOT1
            object.__setattr__(self, "component_id", default)
        for name, lo, hi in (("system_id", 1, 255), ("component_id", 1, 255), ("gps_id", 0, 255),
                             ("satellites", 0, 254)):
            value = getattr(self, name)
            if not (isinstance(value, int) and lo <= value <= hi):
                raise InputError(f"MAVLink {name} must be an integer in {lo}..{hi}, not {value!r}")
        if not (self.heartbeat_hz > 0 and math.isfinite(self.heartbeat_hz)):
            raise InputError(f"MAVLink heartbeat_hz must be a positive number, not {self.heartbeat_hz!r}")
        if self.speed_accuracy_mps is not None and not self.speed_accuracy_mps > 0:
            raise InputError(f"MAVLink speed_accuracy_mps must be positive, not {self.speed_accuracy_mps!r}")

    @property
    def to_gcs(self) -> bool:
        return self.profile in ("gcs", "both")

    @property
    def to_autopilot(self) -> bool:
        return self.profile in ("autopilot", "both")


@dataclass(frozen=True)
class _Fix:
    """One point's position in MAVLink units, only built where a position may be sent."""

    point: TrackPoint
    fix_type: int
    lat_e7: int
    lon_e7: int
    alt_msl_m: float

    @property
    def speed_mps(self) -> float | None:
        p = self.point
        return None if p.ve_mps is None or p.vn_mps is None else math.hypot(p.ve_mps, p.vn_mps)


def _time_usec(time_s: float) -> int:
    return max(0, round(time_s * 1e6))


def _time_ms(time_s: float) -> int:
    return max(0, round(time_s * 1e3)) & 0xFFFFFFFF


def _cdeg(deg: float) -> int:
    """Heading in centidegrees, 0..35999."""
    return round(deg * 100.0) % 36000


def _u16(value: float) -> int:
    """A non-negative 16-bit field; 65535 means unknown, so larger values stop at 65534."""
    return min(max(0, round(value)), _U16_UNKNOWN - 1)


class MavlinkBridge:
    """Streams one TrackPoint per frame over MAVLink 2; a background thread keeps the heartbeat.

    The HEARTBEAT (and SYS_STATUS) goes out at `heartbeat_hz` from its own thread, so a slow
    frame never makes a ground station drop the vehicle. The thread also reads and discards
    whatever the peer sends: that is how udpin/tcpin learn where to send, and it keeps the
    socket from filling. All sends share one lock (pymavlink's sequence numbers are not
    thread-safe). Opening the link raises InputError for a bad URL or a link that cannot open.
    """

    def __init__(self, url: str = DEFAULT_URL, config: MavlinkConfig | None = None) -> None:
        self.config = config or MavlinkConfig()
        self.url = url
        endpoint = parse_url(url)
        self._conn = _connect(endpoint, url, self.config)
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._closed = False
        self._origin: LocalFrame | None = None
        self._healthy = False
        self._thread = threading.Thread(target=self._background, name="mavlink-heartbeat", daemon=True)
        self._thread.start()

    def __enter__(self) -> MavlinkBridge:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def origin(self) -> tuple[float, float] | None:
        """(lat, lon) of the first lock, once there is one: home, GPS origin and NED origin."""
        return None if self._origin is None else (self._origin.lat0, self._origin.lon0)

    def close(self) -> None:
        """Stop the heartbeat and close the link; safe to call twice."""
        if self._closed:
            return
        self._stop.set()
        self._thread.join(timeout=5.0)
        with self._lock:
            self._closed = True
            self._conn.close()

    def send(self, point: TrackPoint) -> None:
        """Send the messages for one frame; nothing with a position before the first lock."""
        with self._lock:
            if self._closed:
                raise RuntimeError("MavlinkBridge.send() after close()")
            fix = self._fix(point)
            self._healthy = fix is not None and point.status == "lock"
            if fix is None:
                self._send_no_fix(point)
                return
            if self._origin is None:
                self._origin = LocalFrame(point.lat, point.lon)
                if self.config.to_gcs:
                    self._send_origin(point)
            if self.config.to_gcs:
                self._send_gcs(fix)
            if self.config.to_autopilot:
                self._send_gps_input(fix)
                if self.config.vision_position and point.status == "lock":
                    self._send_vision(fix)

    # -- what each point may say -------------------------------------------------------------

    def _fix(self, point: TrackPoint) -> _Fix | None:
        """The point's position, or None where saying it would leak or lie.

        Lock with altitude: 3D fix. Lock without altitude: 2D. Coast: 2D even with altitude,
        because it is the filter's prediction, not a measurement: a 2D fix keeps ArduPilot's EKF
        (which needs 3D) on its own IMU dead reckoning instead of fusing our guess as if it were
        new, and tells the operator the fix is degraded. Coast before any lock: no fix. A fix
        without altitude is drawn at ground level (GLOBAL_POSITION_INT has no "unknown").
        """
        if point.status == "nofix" or point.lat is None or point.lon is None:
            return None
        if point.status == "coast" and self._origin is None:
            return None
        three_d = point.status == "lock" and point.alt_m is not None
        fix_type = mav2.GPS_FIX_TYPE_3D_FIX if three_d else mav2.GPS_FIX_TYPE_2D_FIX
        alt = self.config.ground_alt_msl_m + (point.alt_m or 0.0)
        return _Fix(point, fix_type, round(point.lat * 1e7), round(point.lon * 1e7), alt)

    # -- ground station ----------------------------------------------------------------------

    def _send_origin(self, point: TrackPoint) -> None:
        """Home and GPS origin at the ground under the first lock, so relative_alt = track alt_m."""
        lat, lon = round(point.lat * 1e7), round(point.lon * 1e7)
        alt_mm = round(self.config.ground_alt_msl_m * 1000)
        usec = _time_usec(point.time_s)
        mav = self._conn.mav
        mav.gps_global_origin_send(lat, lon, alt_mm, usec)
        mav.home_position_send(lat, lon, alt_mm, 0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, usec)

    def _send_gcs(self, fix: _Fix) -> None:
        p, mav = fix.point, self._conn.mav
        ms, usec = _time_ms(p.time_s), _time_usec(p.time_s)
        alt_agl = p.alt_m or 0.0
        speed = fix.speed_mps
        hdg = _U16_UNKNOWN if p.heading_deg is None else _cdeg(p.heading_deg)
        vn_cms = 0 if p.vn_mps is None else round(p.vn_mps * 100)
        ve_cms = 0 if p.ve_mps is None else round(p.ve_mps * 100)
        mav.global_position_int_send(ms, fix.lat_e7, fix.lon_e7, round(fix.alt_msl_m * 1000), round(alt_agl * 1000),
                                     vn_cms, ve_cms, 0, hdg)
        # eph is HDOP*100; with the track's sigma as HDOP (a UERE of 1 m) it is also the
        # accuracy in cm, the field's original meaning. h_acc carries the sigma in mm.
        eph = _U16_UNKNOWN if p.sigma_m is None else _u16(p.sigma_m * 100)
        h_acc = 0 if p.sigma_m is None else min(round(p.sigma_m * 1000), 0xFFFFFFFF)
        vel = _U16_UNKNOWN if speed is None else _u16(speed * 100)
        cog = _U16_UNKNOWN if not speed else _cdeg(math.degrees(math.atan2(p.ve_mps, p.vn_mps)))
        yaw = 0 if p.heading_deg is None or p.status != "lock" else _cdeg(p.heading_deg) or 36000
        mav.gps_raw_int_send(usec, fix.fix_type, fix.lat_e7, fix.lon_e7, round(fix.alt_msl_m * 1000), eph,
                             _U16_UNKNOWN, vel, cog, self.config.satellites, 0, h_acc, 0, 0, 0, yaw)
        if p.heading_deg is not None:
            yaw_rad = math.remainder(math.radians(p.heading_deg), 2 * math.pi)
            mav.attitude_send(ms, 0.0, 0.0, yaw_rad, 0.0, 0.0, 0.0)
        # No airspeed sensor: like ArduCopter without one, report ground speed as airspeed.
        mav.vfr_hud_send(speed or 0.0, speed or 0.0, round(p.heading_deg or 0.0) % 360, 0, fix.alt_msl_m, 0.0)

    def _send_no_fix(self, point: TrackPoint) -> None:
        """An explicit NO_FIX with zeroed position: 'a receiver without a fix', not a silent link."""
        mav, usec = self._conn.mav, _time_usec(point.time_s)
        if self.config.to_gcs:
            mav.gps_raw_int_send(usec, mav2.GPS_FIX_TYPE_NO_FIX, 0, 0, 0, _U16_UNKNOWN, _U16_UNKNOWN, _U16_UNKNOWN,
                                 _U16_UNKNOWN, 0)
        if self.config.to_autopilot:
            everything = (1 << 8) - 1  # all GPS_INPUT_IGNORE_FLAG_* bits
            mav.gps_input_send(usec, self.config.gps_id, everything, 0, 0, mav2.GPS_FIX_TYPE_NO_FIX, 0, 0,
                               0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0, 0)

    # -- autopilot ---------------------------------------------------------------------------

    def _send_gps_input(self, fix: _Fix) -> None:
        """GPS_INPUT with an ignore flag for every field the track does not provide.

        No GPS time exists here, so time_week is 0: ArduPilot then times the fix on arrival.
        hdop follows the GPS_RAW_INT convention (sigma in metres); yaw only on a lock, since
        ArduPilot takes any non-zero yaw as a measurement.
        """
        p, cfg = fix.point, self.config
        flags = mav2.GPS_INPUT_IGNORE_FLAG_VDOP | mav2.GPS_INPUT_IGNORE_FLAG_VEL_VERT
        flags |= mav2.GPS_INPUT_IGNORE_FLAG_VERTICAL_ACCURACY
        if p.alt_m is None:
            flags |= mav2.GPS_INPUT_IGNORE_FLAG_ALT
        if p.sigma_m is None:
            flags |= mav2.GPS_INPUT_IGNORE_FLAG_HDOP | mav2.GPS_INPUT_IGNORE_FLAG_HORIZONTAL_ACCURACY
        if fix.speed_mps is None:
            flags |= mav2.GPS_INPUT_IGNORE_FLAG_VEL_HORIZ
        if cfg.speed_accuracy_mps is None or fix.speed_mps is None:
            flags |= mav2.GPS_INPUT_IGNORE_FLAG_SPEED_ACCURACY
        sigma = p.sigma_m or 0.0
        yaw = 0 if p.heading_deg is None or p.status != "lock" else _cdeg(p.heading_deg) or 36000
        self._conn.mav.gps_input_send(
            _time_usec(p.time_s), cfg.gps_id, flags, 0, 0, fix.fix_type, fix.lat_e7, fix.lon_e7, fix.alt_msl_m,
            sigma, 0.0, p.vn_mps or 0.0, p.ve_mps or 0.0, 0.0, cfg.speed_accuracy_mps or 0.0, sigma, 0.0,
            cfg.satellites, yaw)

    def _send_vision(self, fix: _Fix) -> None:
        """VISION_POSITION_ESTIMATE in NED about the ground under the first lock (locks only).

        The filter gives one horizontal sigma; the vertical variance is taken equal to it
        (camera scale errors tie height to position), angles get a not-measured variance.
        Off by default: beside GPS_INPUT the autopilot would fuse the same fix twice.
        """
        p = fix.point
        east, north = self._origin.to_enu(p.lat, p.lon)
        var = float("nan") if p.sigma_m is None else p.sigma_m ** 2  # NaN first: "unknown"
        cov = [0.0] * 21  # upper triangle of the 6x6 (x, y, z, roll, pitch, yaw) covariance, row-major
        cov[0] = cov[6] = cov[11] = var
        cov[15] = cov[18] = cov[20] = _NOT_MEASURED_RAD2
        yaw = 0.0 if p.heading_deg is None else math.remainder(math.radians(p.heading_deg), 2 * math.pi)
        self._conn.mav.vision_position_estimate_send(_time_usec(p.time_s), north, east, -(p.alt_m or 0.0),
                                                     0.0, 0.0, yaw, cov)

    # -- background --------------------------------------------------------------------------

    def _background(self) -> None:
        """Heartbeat at a fixed rate on a monotonic schedule; read the link in between."""
        period = 1.0 / self.config.heartbeat_hz
        due = time.monotonic()
        while not self._stop.is_set():
            with self._lock:
                self._drain()
                if time.monotonic() >= due:
                    self._send_heartbeat()
                    due += period
                    if due < time.monotonic():  # fell behind (suspended process): restart the beat
                        due = time.monotonic() + period
            self._stop.wait(min(_POLL_S, max(0.0, due - time.monotonic())))

    def _drain(self) -> None:
        for _ in range(100):
            if self._conn.recv_msg() is None:
                break

    def _send_heartbeat(self) -> None:
        mav, cfg = self._conn.mav, self.config
        if cfg.to_gcs:
            # MAV_AUTOPILOT_GENERIC, not ARDUPILOTMEGA: claiming ArduPilot makes QGroundControl and
            # MAVSDK decode custom_mode as ArduPilot flight modes and expect its parameters and
            # command replies, which this bridge cannot give. Generic is the honest claim.
            mav.heartbeat_send(mav2.MAV_TYPE_QUADROTOR, mav2.MAV_AUTOPILOT_GENERIC, 0, 0, mav2.MAV_STATE_ACTIVE)
            health = _SENSORS if self._healthy else 0
            mav.sys_status_send(_SENSORS, _SENSORS, health, 0, _U16_UNKNOWN, -1, -1, 0, 0, 0, 0, 0, 0)
        else:
            mav.heartbeat_send(mav2.MAV_TYPE_ONBOARD_CONTROLLER, mav2.MAV_AUTOPILOT_INVALID, 0, 0,
                               mav2.MAV_STATE_ACTIVE)


def _mavutil() -> ModuleType:
    """pymavlink's mavutil, set up to speak MAVLink 2; called when a link opens, not on import.

    mavutil picks its wire protocol from MAVLINK20 in the environment each time it sets a dialect
    (on its own import, and on every connection given `dialect=`): without it, it sends MAVLink 1
    (0xFE) frames, whose positions QGroundControl ignores (it shows the vehicle from a v1
    HEARTBEAT but an empty map: VNS report, finding 1). `common` holds every message sent here
    (GPS_INPUT included). Setting both here, not at import, leaves the process's environment
    alone until a bridge is opened.
    """
    os.environ["MAVLINK20"] = "1"
    os.environ["MAVLINK_DIALECT"] = "common"
    from pymavlink import mavutil

    return mavutil


def _connect(endpoint: Endpoint, url: str, config: MavlinkConfig) -> Any:
    """Open the pymavlink link and make sure it speaks MAVLink 2."""
    kwargs: dict[str, Any] = {"baud": endpoint.baud} if endpoint.baud else {}
    mavutil = _mavutil()
    try:
        if endpoint.device.startswith("udpout:"):  # pymavlink would drop every packet to an unknown host silently
            socket.getaddrinfo(endpoint.device.split(":")[1], None)
        conn = mavutil.mavlink_connection(endpoint.device, source_system=config.system_id,
                                          source_component=config.component_id, dialect="common",
                                          retries=1, **kwargs)  # tcp: one attempt, then a clear error
    except ImportError as e:
        raise InputError(f"MAVLink URL {url!r} needs pyserial for serial ports: pip install pyserial ({e})") from e
    except OSError as e:
        raise InputError(f"cannot open MAVLink URL {url!r}: {e}") from e
    probe = conn.mav.heartbeat_encode(0, 0, 0, 0, 0).pack(conn.mav)
    if conn.WIRE_PROTOCOL_VERSION != "2.0" or probe[0] != mav2.PROTOCOL_MARKER_V2:
        conn.close()
        raise RuntimeError(f"pymavlink opened {url!r} as MAVLink {conn.WIRE_PROTOCOL_VERSION}, not 2.0: "
                           "MAVLINK20 must stay set in the environment once a bridge has opened")
    return conn


@dataclass
class Pacer:
    """Replays track times at real speed (`--realtime`): `wait(time_s)` sleeps until that time is due.

    The schedule is anchored at the first call on a monotonic clock and never re-anchored: after
    a slow frame the next ones do not sleep until the replay is back on schedule. `clock` and
    `sleep` are injectable so tests run without waiting.
    """

    speed: float = 1.0
    clock: Callable[[], float] = time.monotonic
    sleep: Callable[[float], None] = time.sleep
    _anchor: tuple[float, float] | None = field(default=None, init=False, repr=False)

    def __post_init__(self) -> None:
        if not (self.speed > 0 and math.isfinite(self.speed)):
            raise InputError(f"replay speed must be a positive number, not {self.speed!r}")

    def wait(self, time_s: float) -> float:
        """Sleep until `time_s` is due; returns the seconds slept (0 when behind schedule)."""
        now = self.clock()
        if self._anchor is None:
            self._anchor = (now, time_s)
            return 0.0
        start, t0 = self._anchor
        delay = start + (time_s - t0) / self.speed - now
        if delay <= 0:
            return 0.0
        self.sleep(delay)
        return delay


def decode_gps_input(msg: Any) -> dict[str, Any]:
    """A GPS_INPUT message in SI units, with None for every field its ignore_flags disown."""
    flags = msg.ignore_flags

    def unless(flag: int, value: float) -> float | None:
        return None if flags & flag else value

    return {
        "time_s": msg.time_usec / 1e6,
        "gps_id": msg.gps_id,
        "fix_type": msg.fix_type,
        "lat": msg.lat / 1e7 if msg.fix_type >= mav2.GPS_FIX_TYPE_2D_FIX else None,
        "lon": msg.lon / 1e7 if msg.fix_type >= mav2.GPS_FIX_TYPE_2D_FIX else None,
        "alt_msl_m": unless(mav2.GPS_INPUT_IGNORE_FLAG_ALT, msg.alt),
        "hdop": unless(mav2.GPS_INPUT_IGNORE_FLAG_HDOP, msg.hdop),
        "vdop": unless(mav2.GPS_INPUT_IGNORE_FLAG_VDOP, msg.vdop),
        "vn_mps": unless(mav2.GPS_INPUT_IGNORE_FLAG_VEL_HORIZ, msg.vn),
        "ve_mps": unless(mav2.GPS_INPUT_IGNORE_FLAG_VEL_HORIZ, msg.ve),
        "vd_mps": unless(mav2.GPS_INPUT_IGNORE_FLAG_VEL_VERT, msg.vd),
        "speed_accuracy_mps": unless(mav2.GPS_INPUT_IGNORE_FLAG_SPEED_ACCURACY, msg.speed_accuracy),
        "horiz_accuracy_m": unless(mav2.GPS_INPUT_IGNORE_FLAG_HORIZONTAL_ACCURACY, msg.horiz_accuracy),
        "vert_accuracy_m": unless(mav2.GPS_INPUT_IGNORE_FLAG_VERTICAL_ACCURACY, msg.vert_accuracy),
        "satellites": msg.satellites_visible,
        "yaw_deg": None if msg.yaw == 0 else (msg.yaw % 36000) / 100.0,
    }
