"""MAVLink 2 output of kr-locate: the estimated track as telemetry for a ground station or an autopilot.

Profiles (`MavlinkConfig.profile`):

- ``gcs``: the bridge poses as the vehicle (HEARTBEAT from component 1, a quadrotor with a
  generic autopilot) and streams GLOBAL_POSITION_INT, GPS_RAW_INT, ATTITUDE, VFR_HUD and
  SYS_STATUS, plus GPS_GLOBAL_ORIGIN and HOME_POSITION from the first lock on, repeated every
  `home_period_s` so that a ground station that joins late still gets them.
- ``autopilot``: the bridge is a companion computer feeding a flight controller: GPS_INPUT
  (ArduPilot ``GPS1_TYPE = 14``, "MAV") and, if asked, VISION_POSITION_ESTIMATE with
  SET_GPS_GLOBAL_ORIGIN (the frame its NED positions are about). Its HEARTBEAT says onboard
  controller from component 191, so it is never mistaken for the autopilot.
- ``both``: everything, as the vehicle; for a link with no real autopilot on it (demos, logs).

Two ways in. `update(point)`, once per frame, is the live path: the point goes out at once, and
a thread keeps the stream at `rate_hz` in between (ArduPilot's GPS driver calls a GPS unhealthy
when two fixes in a row are over 245 ms apart) with the filter's constant-velocity prediction,
its sigma grown as the filter's own model grows it. `send(point)` sends one point's messages,
stamped with its own time, and nothing in between (replaying a finished track).

Leak-free by construction: no message carries a position before the first ``lock`` point, and
``nofix`` points carry none. While coasting the fix is reported as 2D (degraded) with accuracy
fields that grow with the filter's sigma, so nobody mistakes a prediction for a measurement; a
prediction from a lock stays a lock for `lock_hold_s` (until the next frame is due), and none
is made more than the filter's `coast_s` after the last lock: after that it is no fix.
"""

from __future__ import annotations

import math
import os
import re
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from datetime import datetime, timedelta, timezone
from types import ModuleType
from typing import Any

from pymavlink.dialects.v20 import common as mav2  # message definitions only: no mavutil, no environment

from .errors import InputError
from .filtering import FilterConfig
from .geo import LocalFrame
from .tracks import TrackPoint

DEFAULT_URL = "udpout:127.0.0.1:14550"
"""QGroundControl listens on UDP 14550 by default."""
PROFILES = ("gcs", "autopilot", "both")
URL_FORMS = "udpout:HOST:PORT, udpin:HOST:PORT, tcp:HOST:PORT, tcpin:HOST:PORT or /dev/DEVICE:BAUD (or ,BAUD)"

GPS_EPOCH = datetime(1980, 1, 6, tzinfo=timezone.utc)
GPS_LEAP_SECONDS = 18
"""GPS time is ahead of UTC by the leap seconds since 1980: 18 s since 2017-01-01 (the constant
ArduPilot's AP_GPS uses too). A new leap second needs this number changed."""
NOMINAL_UERE_M = 2.0
"""There is no satellite geometry, so a DOP is reported as accuracy / this range error. 2 m makes
ArduPilot's two EKF3 GPS checks (HDOP <= 2.5, horizontal accuracy <= 5 m) trip together: the DOP
then says nothing the accuracy does not."""

_NET_URL = re.compile(r"(?P<scheme>udpout|udpin|tcp|tcpin):(?P<host>[^:/\s]+):(?P<port>\d{1,5})")
_SERIAL_URL = re.compile(r"(?P<device>/dev/[^:,\s]+)[:,](?P<baud>\d{1,8})")
_POLL_S = 0.1
"""How often the background thread reads the link: udpin/tcpin only learn their peer by reading."""
_U16_UNKNOWN = 65535
_WEEK_MS = 7 * 86400 * 1000
_ALL_IGNORED = (1 << 8) - 1  # every GPS_INPUT_IGNORE_FLAG_* bit
_NOT_MEASURED_RAD2 = math.pi ** 2
"""VISION_POSITION_ESTIMATE angle variance: roll, pitch and yaw come from no measured covariance."""
_SENSORS = mav2.MAV_SYS_STATUS_SENSOR_GPS | mav2.MAV_SYS_STATUS_SENSOR_VISION_POSITION
_MAX_RATE_HZ = 50.0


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


def gps_week_time(utc: datetime) -> tuple[int, int]:
    """(GPS week, milliseconds into it) of a UTC time: what GPS_INPUT's time_week/time_week_ms hold."""
    ms = round(((utc - GPS_EPOCH).total_seconds() + GPS_LEAP_SECONDS) * 1000)
    return ms // _WEEK_MS, ms % _WEEK_MS


@dataclass(frozen=True)
class MavlinkConfig:
    """What the bridge sends, how often and as whom.

    `component_id` None means 1 for ``gcs``/``both`` (MAVSDK and QGroundControl only take an
    autopilot on component 1) and 191 (onboard computer) for ``autopilot``, where component 1
    of the same system is the real flight controller. `ground_alt_msl_m` is the ground's height
    above mean sea level: track altitudes are above ground, MAVLink's `alt` fields are MSL.
    `satellites` is a stand-in count reported while there is a fix; no satellites are involved,
    but ArduPilot's EKF GPS checks (EK3_GPS_CHECK) refuse fewer than 6.

    `rate_hz` is the stream rate of `update()` (5: ArduPilot's GPS health rule; ≤ 50).
    `home_period_s` how often home and origin are repeated. `lock_hold_s` (1.5: a frame a
    second, and half of one for jitter) how long a prediction from a lock still counts as one.
    `start_utc` the UTC time of track time 0, for GPS week time; None takes the wall clock at
    the first point (a live source, or a `--realtime` replay), so the clock must be right.
    `filter_config` is the track filter's: its `coast_s` bounds every prediction and its
    `accel_sigma_mps2` grows the prediction's sigma.
    """

    profile: str = "gcs"
    system_id: int = 1
    component_id: int | None = None
    heartbeat_hz: float = 1.0
    ground_alt_msl_m: float = 0.0
    gps_id: int = 0
    satellites: int = 10
    vision_position: bool = False
    rate_hz: float = 5.0
    home_period_s: float = 5.0
    lock_hold_s: float = 1.5
    start_utc: datetime | None = None
    filter_config: FilterConfig = field(default_factory=FilterConfig)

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
        for name in ("heartbeat_hz", "home_period_s", "lock_hold_s"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and value > 0 and math.isfinite(value)):
                raise InputError(f"MAVLink {name} must be a positive number, not {value!r}")
        if not (isinstance(self.rate_hz, (int, float)) and 0 < self.rate_hz <= _MAX_RATE_HZ):
            raise InputError(f"MAVLink rate must be a number of messages per second in (0, {_MAX_RATE_HZ:g}], "
                             f"not {self.rate_hz!r} (ArduPilot wants 5 or more)")
        if self.vision_position and not self.to_autopilot:
            raise InputError(f"MAVLink vision positions go to an autopilot: use profile autopilot or both, "
                             f"not {self.profile!r}")
        if self.start_utc is not None and self.start_utc.tzinfo is None:
            raise InputError(f"MAVLink start_utc {self.start_utc.isoformat()} has no time zone: give it in UTC")

    @property
    def to_gcs(self) -> bool:
        return self.profile in ("gcs", "both")

    @property
    def to_autopilot(self) -> bool:
        return self.profile in ("autopilot", "both")


@dataclass(frozen=True)
class Estimate:
    """The navigation solution reported at one time, in SI units: every message is built from one.

    `status` follows the track's (lock, coast, nofix); position fields are None with nofix.
    `sigma_m` and `speed_sigma_mps` are 1-sigma per horizontal axis; `vd_mps` is down (NED).
    `yaw_deg` is a measured heading, set only on the first report of a lock (ArduPilot takes
    any yaw in GPS_INPUT as a measurement); `heading_deg` is for display.
    """

    time_s: float
    status: str
    lat: float | None = None
    lon: float | None = None
    alt_agl_m: float | None = None
    sigma_m: float | None = None
    speed_sigma_mps: float | None = None
    vn_mps: float | None = None
    ve_mps: float | None = None
    vd_mps: float | None = None
    heading_deg: float | None = None
    yaw_deg: float | None = None

    @property
    def fix_type(self) -> int:
        """3D for a lock with a height; 2D for a lock without one and for coasting, because a
        prediction is not a measurement: a 2D fix keeps ArduPilot's EKF (which needs 3D) on its own
        IMU dead reckoning instead of fusing our guess as if it were new. No fix otherwise."""
        if self.status == "nofix" or self.lat is None:
            return mav2.GPS_FIX_TYPE_NO_FIX
        three_d = self.status == "lock" and self.alt_agl_m is not None
        return mav2.GPS_FIX_TYPE_3D_FIX if three_d else mav2.GPS_FIX_TYPE_2D_FIX

    @property
    def vertical_accuracy_m(self) -> float | None:
        """The horizontal sigma, where there is a height: camera scale errors tie height to position."""
        return None if self.alt_agl_m is None else self.sigma_m

    @property
    def speed_mps(self) -> float | None:
        return None if self.ve_mps is None or self.vn_mps is None else math.hypot(self.ve_mps, self.vn_mps)

    def predicted(self, dt: float, frame: LocalFrame, accel_sigma_mps2: float) -> Estimate:
        """This estimate `dt` seconds later under the filter's constant-velocity model.

        The mean moves on the velocity; the variances grow as the filter's (white acceleration
        `accel_sigma_mps2`): position by dt^2 var(v) + a^2 dt^4 / 4, velocity by a^2 dt^2. The
        position-velocity cross term is not in the track, so it is left out. No yaw: a heading
        repeated is not measured again.
        """
        if self.lat is None or dt <= 0:
            return replace(self, yaw_deg=None)
        east, north = frame.to_enu(self.lat, self.lon)
        lat, lon = frame.to_latlon(east + (self.ve_mps or 0.0) * dt, north + (self.vn_mps or 0.0) * dt)
        alt = None if self.alt_agl_m is None else self.alt_agl_m - (self.vd_mps or 0.0) * dt
        var_v = (self.speed_sigma_mps or 0.0) ** 2
        sigma = None if self.sigma_m is None else \
            math.sqrt(self.sigma_m ** 2 + dt ** 2 * var_v + accel_sigma_mps2 ** 2 * dt ** 4 / 4)
        speed_sigma = None if self.speed_sigma_mps is None else math.sqrt(var_v + accel_sigma_mps2 ** 2 * dt ** 2)
        return replace(self, time_s=self.time_s + dt, lat=lat, lon=lon, alt_agl_m=alt, sigma_m=sigma,
                       speed_sigma_mps=speed_sigma, yaw_deg=None)


def gps_input_ignore_flags(est: Estimate) -> int:
    """GPS_INPUT's ignore_flags: a bit for every field this estimate does not provide.

    ArduPilot reads vd only beside vn/ve, and speed accuracy means nothing without a velocity."""
    if est.fix_type == mav2.GPS_FIX_TYPE_NO_FIX:
        return _ALL_IGNORED
    flags = 0
    if est.alt_agl_m is None:
        flags |= mav2.GPS_INPUT_IGNORE_FLAG_ALT
    if est.sigma_m is None:
        flags |= mav2.GPS_INPUT_IGNORE_FLAG_HDOP | mav2.GPS_INPUT_IGNORE_FLAG_HORIZONTAL_ACCURACY
    if est.vertical_accuracy_m is None:
        flags |= mav2.GPS_INPUT_IGNORE_FLAG_VDOP | mav2.GPS_INPUT_IGNORE_FLAG_VERTICAL_ACCURACY
    if est.speed_mps is None:
        flags |= mav2.GPS_INPUT_IGNORE_FLAG_VEL_HORIZ
    if est.speed_mps is None or est.vd_mps is None:
        flags |= mav2.GPS_INPUT_IGNORE_FLAG_VEL_VERT
    if est.speed_mps is None or est.speed_sigma_mps is None:
        flags |= mav2.GPS_INPUT_IGNORE_FLAG_SPEED_ACCURACY
    return flags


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


def _u32(value: float) -> int:
    return min(max(0, round(value)), 0xFFFFFFFF)


def _e7(deg: float) -> int:
    return round(deg * 1e7)


class MavlinkBridge:
    """Streams the track over MAVLink 2; a background thread keeps the heartbeat and the rate.

    The HEARTBEAT (and SYS_STATUS) goes out at `heartbeat_hz` from its own thread, so a slow
    frame never makes a ground station drop the vehicle; the same thread sends the predictions
    of `update()` and repeats home and origin. It also reads and discards whatever the peer
    sends: that is how udpin/tcpin learn where to send, and it keeps the socket from filling.
    All sends share one lock (pymavlink's sequence numbers are not thread-safe). Opening the
    link raises InputError for a bad URL or a link that cannot open.

    The stream's clock is track time: at each `update()` it is set no earlier than the point's
    time (and never back), and runs on the monotonic clock in between. So a point that arrives
    late (processing latency) is carried forward to now, and timestamps never go back.
    """

    def __init__(self, url: str = DEFAULT_URL, config: MavlinkConfig | None = None) -> None:
        self.config = config or MavlinkConfig()
        self.url = url
        endpoint = parse_url(url)
        self._conn = connect(endpoint, url, self.config)
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._closed = False
        self._origin: LocalFrame | None = None
        self._origin_time_s = 0.0
        self._start_utc = self.config.start_utc
        self._healthy = False
        self._base: Estimate | None = None     # the latest point, as an estimate at its own time
        self._last_time: float | None = None
        self._last_lock_s: float | None = None
        self._lost = False                      # a nofix came after the last lock: the next lock is a new track
        self._reset_counter = 0
        self._clock_offset: float | None = None  # track time minus monotonic time, for update()
        self._stream_due: float | None = None
        self._home_due = math.inf
        self._thread = threading.Thread(target=self._background, name="mavlink-stream", daemon=True)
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
        """Stop the thread and close the link; safe to call twice."""
        if self._closed:
            return
        self._stop.set()
        self._thread.join(timeout=5.0)
        with self._lock:
            self._closed = True
            self._conn.close()

    def send(self, point: TrackPoint) -> None:
        """Send one point's messages now, stamped with its time; nothing with a position before the first lock."""
        with self._lock:
            self._check_open("send")
            self._emit(self._accept(point) or Estimate(point.time_s, "nofix"))

    def update(self, point: TrackPoint) -> None:
        """The newest frame's point: sent at once (carried to the stream's clock), then predicted
        at `rate_hz` by the background thread until the next one."""
        with self._lock:
            self._check_open("update")
            now = time.monotonic()
            offset = point.time_s - now
            self._clock_offset = offset if self._clock_offset is None else max(self._clock_offset, offset)
            self._accept(point)
            self._emit(self._predict(now + self._clock_offset, first=True))
            self._stream_due = now + 1.0 / self.config.rate_hz

    def _check_open(self, call: str) -> None:
        if self._closed:
            raise RuntimeError(f"MavlinkBridge.{call}() after close()")

    # -- what each point may say -------------------------------------------------------------

    def _accept(self, point: TrackPoint) -> Estimate | None:
        """Take in the track's next point as the latest estimate (at its own time); None where
        saying a position would leak or lie (nofix, or a coast before any lock)."""
        if self._last_time is not None and point.time_s < self._last_time:
            raise InputError(f"track point at {point.time_s} s comes after one at {self._last_time} s: "
                             "give the points in time order")
        if self._start_utc is None:
            self._start_utc = datetime.now(timezone.utc) - timedelta(seconds=point.time_s)
        previous, self._last_time, self._base = self._base, point.time_s, None
        if point.status == "nofix" or not point.has_position or (point.status == "coast" and self._origin is None):
            self._lost = self._lost or self._last_lock_s is not None
            self._last_lock_s = None
            return None
        if self._origin is None:
            self._origin, self._origin_time_s = LocalFrame(point.lat, point.lon), point.time_s
            self._send_origin()
            self._home_due = time.monotonic() + self.config.home_period_s
        if point.status == "lock":
            coast_s = self.config.filter_config.coast_s
            lapsed = self._last_lock_s is not None and point.time_s - self._last_lock_s > coast_s
            self._reset_counter += self._lost or lapsed  # the filter restarted its track: a jump may follow
            self._lost, self._last_lock_s = False, point.time_s
        self._base = Estimate(point.time_s, point.status, point.lat, point.lon, point.alt_m, point.sigma_m,
                              point.speed_sigma_mps, point.vn_mps, point.ve_mps, self._vertical_speed(previous, point),
                              point.heading_deg, point.heading_deg if point.status == "lock" else None)
        return self._base

    def _vertical_speed(self, previous: Estimate | None, point: TrackPoint) -> float | None:
        """Down velocity from the height change since the previous point, when both have one and
        they are less than `coast_s` apart; as noisy as the height (a barometer, usually)."""
        if previous is None or previous.alt_agl_m is None or point.alt_m is None:
            return None
        dt = point.time_s - previous.time_s
        if not 0 < dt <= self.config.filter_config.coast_s:
            return None
        return -(point.alt_m - previous.alt_agl_m) / dt

    def _predict(self, time_s: float, first: bool = False) -> Estimate:
        """The estimate at `time_s` from the latest point: a lock turns into a coast after
        `lock_hold_s`, and everything into nofix once `coast_s` has passed since the last lock."""
        base, cfg = self._base, self.config
        if base is None or self._last_lock_s is None or time_s - self._last_lock_s > cfg.filter_config.coast_s:
            return Estimate(time_s, "nofix")
        dt = time_s - base.time_s
        est = base.predicted(dt, self._origin, cfg.filter_config.accel_sigma_mps2)
        if first:  # the point's own report: its heading was measured at this frame
            est = replace(est, yaw_deg=base.yaw_deg)
        if est.status == "lock" and dt > cfg.lock_hold_s:
            est = replace(est, status="coast", yaw_deg=None)
        return est

    def _emit(self, est: Estimate) -> None:
        self._healthy = est.fix_type == mav2.GPS_FIX_TYPE_3D_FIX
        if est.fix_type == mav2.GPS_FIX_TYPE_NO_FIX:
            self._send_no_fix(est.time_s)
            return
        if self.config.to_gcs:
            self._send_gcs(est)
        if self.config.to_autopilot:
            self._send_gps_input(est)
            if self.config.vision_position and est.status == "lock":
                self._send_vision(est)

    def _gps_time(self, time_s: float) -> tuple[int, int]:
        return gps_week_time(self._start_utc + timedelta(seconds=time_s))

    # -- ground station ----------------------------------------------------------------------

    def _send_origin(self) -> None:
        """Home and GPS origin at the ground under the first lock, so relative_alt = track alt_m; to
        an autopilot fed vision positions, the origin they are about (SET_GPS_GLOBAL_ORIGIN)."""
        lat, lon = _e7(self._origin.lat0), _e7(self._origin.lon0)
        alt_mm = round(self.config.ground_alt_msl_m * 1000)
        usec = _time_usec(self._origin_time_s)
        mav = self._conn.mav
        if self.config.to_gcs:
            mav.gps_global_origin_send(lat, lon, alt_mm, usec)
            mav.home_position_send(lat, lon, alt_mm, 0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, usec)
        if self.config.to_autopilot and self.config.vision_position:
            mav.set_gps_global_origin_send(self.config.system_id, lat, lon, alt_mm, usec)

    def _send_gcs(self, est: Estimate) -> None:
        mav = self._conn.mav
        ms, usec = _time_ms(est.time_s), _time_usec(est.time_s)
        lat, lon = _e7(est.lat), _e7(est.lon)
        alt_agl = est.alt_agl_m or 0.0  # GLOBAL_POSITION_INT has no "unknown": drawn at ground level
        alt_msl = self.config.ground_alt_msl_m + alt_agl
        speed = est.speed_mps
        hdg = _U16_UNKNOWN if est.heading_deg is None else _cdeg(est.heading_deg)
        vn_cms, ve_cms = round((est.vn_mps or 0.0) * 100), round((est.ve_mps or 0.0) * 100)
        mav.global_position_int_send(ms, lat, lon, round(alt_msl * 1000), round(alt_agl * 1000), vn_cms, ve_cms,
                                     round((est.vd_mps or 0.0) * 100), hdg)
        # eph/epv are HDOP/VDOP * 100 (NOMINAL_UERE_M); h_acc/v_acc/vel_acc the accuracies in mm, mm/s.
        eph = _U16_UNKNOWN if est.sigma_m is None else _u16(est.sigma_m / NOMINAL_UERE_M * 100)
        v_acc_m = est.vertical_accuracy_m
        epv = _U16_UNKNOWN if v_acc_m is None else _u16(v_acc_m / NOMINAL_UERE_M * 100)
        vel = _U16_UNKNOWN if speed is None else _u16(speed * 100)
        cog = _U16_UNKNOWN if not speed else _cdeg(math.degrees(math.atan2(est.ve_mps, est.vn_mps)))
        yaw = 0 if est.yaw_deg is None else _cdeg(est.yaw_deg) or 36000
        mav.gps_raw_int_send(usec, est.fix_type, lat, lon, round(alt_msl * 1000), eph, epv, vel, cog,
                             self.config.satellites, 0, _u32((est.sigma_m or 0.0) * 1000),
                             _u32((v_acc_m or 0.0) * 1000), _u32((est.speed_sigma_mps or 0.0) * 1000), 0, yaw)
        if est.heading_deg is not None:
            yaw_rad = math.remainder(math.radians(est.heading_deg), 2 * math.pi)
            mav.attitude_send(ms, 0.0, 0.0, yaw_rad, 0.0, 0.0, 0.0)
        # No airspeed sensor: like ArduCopter without one, report ground speed as airspeed.
        mav.vfr_hud_send(speed or 0.0, speed or 0.0, round(est.heading_deg or 0.0) % 360, 0, alt_msl,
                         -(est.vd_mps or 0.0))

    def _send_no_fix(self, time_s: float) -> None:
        """An explicit NO_FIX with zeroed position: 'a receiver without a fix', not a silent link."""
        mav, usec = self._conn.mav, _time_usec(time_s)
        if self.config.to_gcs:
            mav.gps_raw_int_send(usec, mav2.GPS_FIX_TYPE_NO_FIX, 0, 0, 0, _U16_UNKNOWN, _U16_UNKNOWN, _U16_UNKNOWN,
                                 _U16_UNKNOWN, 0)
        if self.config.to_autopilot:
            week, week_ms = self._gps_time(time_s)
            mav.gps_input_send(usec, self.config.gps_id, _ALL_IGNORED, week_ms, week, mav2.GPS_FIX_TYPE_NO_FIX, 0, 0,
                               0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0, 0)

    # -- autopilot ---------------------------------------------------------------------------

    def _send_gps_input(self, est: Estimate) -> None:
        """GPS_INPUT with every field the estimate has, and an ignore flag for each it lacks.

        time_week/time_week_ms are GPS time (`start_utc` + track time, leap seconds added): with
        them and a 3D fix ArduPilot corrects the transport jitter. Yaw only on a lock's first
        report (`Estimate.yaw_deg`)."""
        cfg = self.config
        week, week_ms = self._gps_time(est.time_s)
        sigma, v_acc = est.sigma_m or 0.0, est.vertical_accuracy_m or 0.0
        yaw = 0 if est.yaw_deg is None else _cdeg(est.yaw_deg) or 36000
        self._conn.mav.gps_input_send(
            _time_usec(est.time_s), cfg.gps_id, gps_input_ignore_flags(est), week_ms, week, est.fix_type,
            _e7(est.lat), _e7(est.lon), cfg.ground_alt_msl_m + (est.alt_agl_m or 0.0),
            sigma / NOMINAL_UERE_M, v_acc / NOMINAL_UERE_M, est.vn_mps or 0.0, est.ve_mps or 0.0, est.vd_mps or 0.0,
            est.speed_sigma_mps or 0.0, sigma, v_acc, cfg.satellites, yaw)

    def _send_vision(self, est: Estimate) -> None:
        """VISION_POSITION_ESTIMATE in NED about the ground under the first lock (locks only).

        Covariance: the 21-element upper triangle of the 6x6 (x, y, z, roll, pitch, yaw), row
        by row; x, y get the filter's variance, z the same (`Estimate.vertical_accuracy_m`),
        angles a not-measured variance. `reset_counter` counts new tracks (a lock after a nofix or
        after the coast limit), so the autopilot resets to the jump instead of rejecting it. Off by
        default: beside GPS_INPUT the autopilot would fuse the same fix twice.
        """
        east, north = self._origin.to_enu(est.lat, est.lon)
        var = float("nan") if est.sigma_m is None else est.sigma_m ** 2  # NaN first: "unknown"
        cov = [0.0] * 21
        cov[0] = cov[6] = cov[11] = var
        cov[15] = cov[18] = cov[20] = _NOT_MEASURED_RAD2
        yaw = 0.0 if est.heading_deg is None else math.remainder(math.radians(est.heading_deg), 2 * math.pi)
        self._conn.mav.vision_position_estimate_send(_time_usec(est.time_s), north, east, -(est.alt_agl_m or 0.0),
                                                     0.0, 0.0, yaw, cov, self._reset_counter % 256)

    # -- background --------------------------------------------------------------------------

    def _background(self) -> None:
        """Heartbeat, predictions and home repeats on monotonic schedules; read the link in between."""
        beat = 1.0 / self.config.heartbeat_hz
        beat_due = time.monotonic()
        while not self._stop.is_set():
            with self._lock:
                self._drain()
                now = time.monotonic()
                if now >= beat_due:
                    self._send_heartbeat()
                    beat_due = _next_due(beat_due, beat, now)
                if self._stream_due is not None and now >= self._stream_due:
                    self._emit(self._predict(now + self._clock_offset))
                    self._stream_due = _next_due(self._stream_due, 1.0 / self.config.rate_hz, now)
                if now >= self._home_due:
                    self._send_origin()
                    self._home_due = _next_due(self._home_due, self.config.home_period_s, now)
                wake = min(beat_due, self._home_due, math.inf if self._stream_due is None else self._stream_due)
            self._stop.wait(min(_POLL_S, max(0.0, wake - time.monotonic())))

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


def _next_due(due: float, period: float, now: float) -> float:
    """The next slot of a fixed-rate schedule; after a stall (a suspended process) it restarts from now."""
    due += period
    return now + period if due < now else due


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


def connect(endpoint: Endpoint, url: str, identity: Any) -> Any:
    """Open the pymavlink link as `identity` (its `system_id`, `component_id`: the bridge's
    config, or a listener's) and make sure it speaks MAVLink 2."""
    kwargs: dict[str, Any] = {"baud": endpoint.baud} if endpoint.baud else {}
    mavutil = _mavutil()
    try:
        if endpoint.device.startswith("udpout:"):  # pymavlink would drop every packet to an unknown host silently
            socket.getaddrinfo(endpoint.device.split(":")[1], None)
        conn = mavutil.mavlink_connection(endpoint.device, source_system=identity.system_id,
                                          source_component=identity.component_id, dialect="common",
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
        "time_week": msg.time_week,
        "time_week_ms": msg.time_week_ms,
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
