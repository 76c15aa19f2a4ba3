"""Live input for kr-locate: frames from a video file, a network stream or a camera, each paired
with the autopilot's attitude and height at its capture time (MAVLink), as the
(TelemetryRow, image) pairs `locate_frames` takes.

One clock for everything: this process's monotonic clock. A frame's capture time is when the
source delivered it (a stream's or a camera's arrival; a file's own frame time, played against
the clock from its first frame). A telemetry sample's time is the autopilot's `time_boot_ms`,
moved onto that clock by the smallest arrival delay seen so far: the network only ever delays a
packet, so the least delayed one is the closest to its send time, and jitter does not reach the
interpolation. A frame takes the telemetry interpolated at its capture time, from samples on
both sides of it at most `max_gap_s` apart; a frame without such samples is skipped and counted
by reason, never paired with a guess.

Nothing queues without bound: the grabber keeps only the newest frame and counts the ones that
were replaced before anyone took them (dropped), and the listener keeps a ring of recent samples.
Telemetry lat/lon is never read: a live row has height and attitude only.
"""

from __future__ import annotations

import bisect
import contextlib
import math
import signal
import threading
import time
from abc import ABC, abstractmethod
from collections import Counter, deque
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Self

import cv2
import numpy as np
from pymavlink.dialects.v20 import common as mav2  # message definitions only: no mavutil, no environment

from .camera import Intrinsics
from .errors import InputError
from .fileio import read_json
from .flight import TelemetryRow, decoder_messages
from .geo import turn_deg
from .interrupts import Interrupted, handled_by
from .mavlink import connect as mavlink_connect, parse_url

Clock = Callable[[], float]
_AUTOPILOT_COMPONENT = 1          # MAV_COMP_ID_AUTOPILOT1: a gimbal's or a camera's ATTITUDE is not the vehicle's
_TELEMETRY = ["ATTITUDE", "GLOBAL_POSITION_INT", "ALTITUDE", "HEARTBEAT"]
_U16_UNKNOWN = 65535
_REBOOT_S = 1.0                   # the autopilot's boot clock going back this far: it restarted
_BOOT_USEC_MAX = 10**12           # ALTITUDE.time_usec beyond 11.6 days is UNIX time, not time since boot
_OPEN_TIMEOUT_MS = 5000           # a stream that does not answer: fail, do not hang


@dataclass(frozen=True)
class LiveConfig:
    """How a live run pairs frames with telemetry.

    `max_gap_s`: the longest interval between two samples a frame may be interpolated across
    (0.5: a 20 Hz stream may lose a few packets, a stalled link may not). `max_wait_s`: how long
    a frame waits for the sample after its capture time (a slice of the 0.3 s latency budget).
    `history_s`: the telemetry kept (the ring). `first_telemetry_s`: how long to wait for the
    first sample before the run is refused (no frame is read before it). `compass`: False drops
    the autopilot's heading from every row, for a compass not to be trusted (`kr-locate
    --no-compass`, as `Flight.without_compass` does for a flight folder).
    """

    max_gap_s: float = 0.5
    max_wait_s: float = 0.15
    history_s: float = 10.0
    first_telemetry_s: float = 10.0
    compass: bool = True


@dataclass(frozen=True)
class Frame:
    """One frame as the source gave it: its number in the source (dropped ones included), its
    capture time on the monotonic clock, and its pixels (RGB)."""

    index: int
    time_s: float
    image: np.ndarray = field(repr=False)


def source_kind(source: str) -> str:
    """camera (a device index such as 0, or /dev/videoN), stream (a URL: rtsp://, udp://,
    http://) or file."""
    if source.isdigit() or source.startswith("/dev/video"):
        return "camera"
    return "stream" if "://" in source else "file"


def check_source(source: str) -> str:
    """The kind of `source`, or an InputError line where a file source is no file (checked
    before any slow work; whether a stream or camera answers shows only when it is opened)."""
    kind = source_kind(source)
    if kind == "file" and not Path(source).is_file():
        raise InputError(f"{source}: no such video file; --live takes a video file, a stream URL "
                         "(rtsp://…, udp://…) or a camera (0, /dev/video0)")
    return kind


def open_capture(source: str) -> tuple[cv2.VideoCapture, str]:
    """The opened OpenCV capture of `source` and its kind; an InputError line when it does not open.
    Streams go through FFmpeg with open and read timeouts, so a silent sender fails, never hangs."""
    kind = check_source(source)
    timeouts = [cv2.CAP_PROP_OPEN_TIMEOUT_MSEC, _OPEN_TIMEOUT_MS, cv2.CAP_PROP_READ_TIMEOUT_MSEC, _OPEN_TIMEOUT_MS]
    with decoder_messages():   # FFmpeg's complaints about a bad file go to no terminal
        if kind == "camera":
            capture = cv2.VideoCapture(int(source) if source.isdigit() else source)
        else:
            capture = cv2.VideoCapture(source, cv2.CAP_FFMPEG, timeouts)
    if not capture.isOpened():
        capture.release()
        raise InputError(f"{source}: cannot be opened as a {kind} (OpenCV/FFmpeg refused it); check the "
                         "path, URL or device")
    return capture, kind


class _Worker(ABC):
    """A daemon thread that runs `_run` until `close()`, as a context manager; `close` then
    frees what the thread read from (`_release`)."""

    _join_s = 2.0

    def __init__(self, name: str) -> None:
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)

    def start(self) -> Self:
        self._thread.start()
        return self

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Stop the thread and free its source; safe to call twice."""
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=self._join_s)
        self._release()

    @abstractmethod
    def _run(self) -> None:
        """The thread's loop, until `_stop` is set."""

    @abstractmethod
    def _release(self) -> None:
        """Free the source the thread read from."""


class FrameGrabber(_Worker):
    """Reads a source in a thread as fast as it delivers and keeps only the newest frame.

    A consumer slower than the source gets the latest frame each time it asks; the frames
    replaced before anyone took them are counted in `dropped`, and memory stays at one frame. A
    file is played at its own frame rate (its frame times against the clock from the first
    frame), so it behaves like the camera that recorded it.
    """

    _join_s = _OPEN_TIMEOUT_MS / 1000 + 1.0   # a stream's read may block that long

    def __init__(self, source: str, clock: Clock = time.monotonic) -> None:
        super().__init__("kr-grab")
        self.source = source
        self._capture, self.kind = open_capture(source)
        self._clock = clock
        self._cond = threading.Condition()
        self._latest: Frame | None = None
        self.ended: str | None = None          # why the source ended, once it has
        self.grabbed = 0
        self.dropped = 0

    def _release(self) -> None:
        self._capture.release()

    def stop(self) -> None:
        """End the source now (safe in a signal handler): what is taken next is its last frame."""
        self._stop.set()

    def take(self) -> Frame | None:
        """The newest frame not taken yet, waiting for one; None once the source has ended and
        every frame it gave is taken."""
        with self._cond:
            self._cond.wait_for(lambda: self._latest is not None or self.ended is not None)
            frame, self._latest = self._latest, None
            return frame

    def _run(self) -> None:
        anchor = None
        reason = "the source ended"
        try:
            while not self._stop.is_set():
                if not self._capture.grab():
                    break
                stamp = self._clock()
                if self.kind == "file":
                    at = self._capture.get(cv2.CAP_PROP_POS_MSEC) / 1000.0
                    anchor = stamp - at if anchor is None else anchor
                    stamp = anchor + at
                ok, bgr = self._capture.retrieve()
                if not ok:
                    reason = "a frame could not be decoded"
                    break
                image = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
                if self._stop.wait(max(0.0, stamp - self._clock())):   # a file's frame is not shown before its time
                    break
                self._put(image, stamp)
        except Exception as exc:   # the consumer must learn that the source is gone, not wait for ever
            reason = f"reading it failed ({type(exc).__name__}: {exc})"
        finally:
            with self._cond:
                self.ended = "stopped" if self._stop.is_set() else reason
                self._cond.notify_all()

    def _put(self, image: np.ndarray, stamp: float) -> None:
        with self._cond:
            self.dropped += self._latest is not None
            self._latest = Frame(self.grabbed, stamp, image)
            self.grabbed += 1
            self._cond.notify_all()


def unwrap_deg(previous: float | None, angle_deg: float) -> float:
    """`angle_deg` plus whole turns, to lie within half a turn of `previous`: a heading that
    crosses north interpolates the short way round (359° → 1° passes 0°, not 180°)."""
    if previous is None:
        return angle_deg % 360.0
    return previous + turn_deg(previous, angle_deg)


def interpolate(samples: Sequence[tuple[float, tuple[float, ...]]], t: float,
                max_gap_s: float) -> tuple[float, ...] | None:
    """The values at time `t`, linear between the samples either side of it (time-sorted);
    None where `t` is outside them or they are more than `max_gap_s` apart."""
    times = [s[0] for s in samples]
    i = bisect.bisect_left(times, t)
    if i < len(samples) and times[i] == t:
        return samples[i][1]
    if i == 0 or i == len(samples):
        return None
    (t0, v0), (t1, v1) = samples[i - 1], samples[i]
    if t1 - t0 > max_gap_s:
        return None
    w = (t - t0) / (t1 - t0)
    return tuple(a + w * (b - a) for a, b in zip(v0, v1))


class TelemetryListener(_Worker):
    """An autopilot's attitude, height and heading, read over MAVLink in a thread.

    Reads ATTITUDE (roll, pitch, yaw), GLOBAL_POSITION_INT (relative_alt, hdg) and, for a height
    where no GLOBAL_POSITION_INT comes, ALTITUDE.altitude_relative, from component 1 (the
    autopilot) of the first system heard; other senders' messages are ignored. Sends a GCS
    HEARTBEAT once a second, so that an autopilot on `udpout` (or a router) learns where to
    stream. `add(msg, arrival)` is the thread's one way in (and a test's).
    """

    def __init__(self, url: str, config: LiveConfig = LiveConfig(), clock: Clock = time.monotonic,
                 connect: bool = True) -> None:
        super().__init__("kr-telemetry")
        self.url = url
        self.config = config
        self._clock = clock
        self._cond = threading.Condition()
        size = max(16, int(config.history_s * 100))   # 10 s at up to 100 Hz
        self._series: dict[str, deque] = {name: deque(maxlen=size) for name in ("attitude", "gpi", "altitude")}
        self._offset: float | None = None   # local clock minus the autopilot's boot clock (least delay seen)
        self._last_boot: float | None = None
        self.system: int | None = None
        self.samples = 0
        self.reboots = 0
        self._conn: Any = mavlink_connect(parse_url(url), url, _GcsIdentity()) if connect else None

    def _release(self) -> None:
        if self._conn is not None:
            self._conn.close()
            self._conn = None

    def add(self, msg: Any, arrival: float) -> None:
        """Take in one message received at `arrival` (local clock)."""
        kind = msg.get_type()
        if msg.get_srcComponent() != _AUTOPILOT_COMPONENT or kind == "HEARTBEAT":
            return
        if self.system is None:
            self.system = msg.get_srcSystem()
        if msg.get_srcSystem() != self.system:
            return
        if kind == "ALTITUDE" and msg.time_usec > _BOOT_USEC_MAX:
            return   # stamped in UNIX time, not on the boot clock the other messages share
        boot = msg.time_usec / 1e6 if kind == "ALTITUDE" else msg.time_boot_ms / 1000.0
        with self._cond:
            if self._last_boot is not None and boot < self._last_boot - _REBOOT_S:   # a new boot clock: start over
                self.reboots += 1
                self._offset = self._last_boot = None
                for series in self._series.values():
                    series.clear()
            self._last_boot = boot if self._last_boot is None else max(self._last_boot, boot)
            delay_free = arrival - boot
            self._offset = delay_free if self._offset is None else min(self._offset, delay_free)
            if kind == "ATTITUDE":
                self._append("attitude", boot, (math.degrees(msg.roll), math.degrees(msg.pitch)),
                             math.degrees(msg.yaw))
            elif kind == "GLOBAL_POSITION_INT":
                self._append("gpi", boot, (msg.relative_alt / 1000.0,),
                             None if msg.hdg == _U16_UNKNOWN else msg.hdg / 100.0)
            elif kind == "ALTITUDE" and math.isfinite(msg.altitude_relative):
                self._append("altitude", boot, (float(msg.altitude_relative),), None)
            self.samples += 1
            self._cond.notify_all()

    def _append(self, name: str, boot: float, values: tuple[float, ...], angle: float | None) -> None:
        """One sample into its ring (time order: a late packet is dropped); an angle unwrapped
        against the one before, NaN where the message has none."""
        series = self._series[name]
        if series and boot <= series[-1][0]:
            return
        if angle is not None:
            previous = next((v[-1] for _, v in reversed(series) if not math.isnan(v[-1])), None)
            angle = unwrap_deg(previous, angle)
        series.append((boot, (*values, math.nan if angle is None else angle)))

    def has_telemetry(self) -> bool:
        """Attitude and a height have both come in."""
        return bool(self._series["attitude"]) and bool(self._series["gpi"] or self._series["altitude"])

    def wait_first(self, timeout: float) -> bool:
        with self._cond:
            return self._cond.wait_for(self.has_telemetry, timeout)

    def wait_after(self, t: float, timeout: float) -> None:
        """Wait (at most `timeout`) until attitude and height samples later than local time `t` are in."""
        def covered() -> bool:
            if self._offset is None:
                return False
            boot = t - self._offset
            height = self._series["gpi"] or self._series["altitude"]
            return bool(height) and self._series["attitude"][-1][0] >= boot and height[-1][0] >= boot

        with self._cond:
            self._cond.wait_for(covered, timeout)

    def row_at(self, t: float, frame: int, time_s: float) -> tuple[TelemetryRow | None, str | None]:
        """The telemetry row of a frame captured at local time `t` (numbered `frame`, at track
        time `time_s`), or (None, why not)."""
        gap = self.config.max_gap_s
        with self._cond:
            if self._offset is None:
                return None, "no telemetry yet"
            boot = t - self._offset
            attitude = interpolate(list(self._series["attitude"]), boot, gap)
            gpi = interpolate(list(self._series["gpi"]), boot, gap)
            height = gpi if gpi is not None else interpolate(list(self._series["altitude"]), boot, gap)
        if attitude is None:
            return None, "no attitude around the frame's time"
        if height is None:
            return None, "no height around the frame's time"
        if not height[0] > 0:
            return None, "height at or below the ground"
        roll, pitch, yaw = attitude
        heading = gpi[1] if gpi is not None and not math.isnan(gpi[1]) else yaw
        return TelemetryRow(frame, time_s, None, None, height[0], heading % 360.0 if self.config.compass else None,
                            roll, pitch), None

    def _run(self) -> None:
        beat_due = 0.0
        while not self._stop.is_set():
            now = self._clock()
            if now >= beat_due:
                self._send_heartbeat()
                beat_due = now + 1.0
            msg = self._conn.recv_match(type=_TELEMETRY, blocking=True, timeout=0.05)
            if msg is None:
                continue
            if msg.get_type() == "HEARTBEAT" and self.system is None:
                self._send_heartbeat()   # answer at once: a player or router may wait for the peer
            self.add(msg, self._clock())

    def _send_heartbeat(self) -> None:
        self._conn.mav.heartbeat_send(mav2.MAV_TYPE_GCS, mav2.MAV_AUTOPILOT_INVALID, 0, 0, mav2.MAV_STATE_ACTIVE)


@dataclass(frozen=True)
class _GcsIdentity:
    """Who the listener is on the link: a ground station (system 255, component 190)."""

    system_id: int = 255
    component_id: int = 190


def read_camera(path: str | Path) -> Intrinsics:
    """Camera intrinsics from a JSON file: a flight folder's flight.json (its `camera`) or the
    camera object alone, {width, height, fx, fy, cx, cy[, dist]}."""
    data = read_json(Path(path), InputError)
    camera = data.get("camera", data) if isinstance(data, dict) else data
    try:
        return Intrinsics.from_json(camera)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{path}: not a camera ({exc}); give flight.json or "
                         "{width, height, fx, fy, cx, cy}") from None


def _percentile(values: Sequence[float], q: float) -> float | None:
    return round(float(np.percentile(values, q)), 4) if values else None


@dataclass(frozen=True)
class LiveSpec:
    """What `--live` asks for: a source, the autopilot's MAVLink URL, the camera, and how frames
    meet telemetry. `checked` refuses what can be told wrong before any slow work; the source
    and the link open only when a `LiveInput` of it is entered."""

    source: str
    telemetry_url: str
    camera: Intrinsics
    config: LiveConfig = LiveConfig()

    @classmethod
    def checked(cls, source: str, telemetry_url: str, camera_path: str | Path,
                config: LiveConfig = LiveConfig()) -> LiveSpec:
        check_source(source)
        parse_url(telemetry_url)
        if not (config.first_telemetry_s > 0 and math.isfinite(config.first_telemetry_s)):
            raise InputError(f"telemetry timeout {config.first_telemetry_s!r} must be a number of seconds > 0")
        return cls(source, telemetry_url, read_camera(camera_path), config)


class LiveInput:
    """A live run's frames: the grabber and the telemetry listener paired up, with what became
    of every frame (dropped, skipped for want of telemetry, located) and each located frame's
    latency from capture to `delivered` (its position handed on, to the MAVLink bridge).

    Entering it opens the link, waits for the first telemetry (an InputError if none comes),
    then opens and starts the source; until it ends, a signal ends the source (`_signals_stop`)."""

    def __init__(self, spec: LiveSpec, clock: Clock = time.monotonic) -> None:
        self.spec = spec
        self._clock = clock
        self.skipped: Counter[str] = Counter()
        self.latencies: list[float] = []
        self.signals: list[int] = []        # the signal that ended the source, if one did
        self.ended: str | None = None
        self.listener: TelemetryListener | None = None
        self.grabber: FrameGrabber | None = None
        self._captured: dict[int, float] = {}
        self._stack = contextlib.ExitStack()
        self._t0 = 0.0

    def __enter__(self) -> LiveInput:
        spec, stack = self.spec, self._stack
        try:
            self.listener = stack.enter_context(TelemetryListener(spec.telemetry_url, spec.config, self._clock))
            self.listener.start()
            if not self.listener.wait_first(spec.config.first_telemetry_s):
                raise InputError(f"no telemetry from {spec.telemetry_url} within {spec.config.first_telemetry_s:g} s "
                                 "(ATTITUDE and GLOBAL_POSITION_INT from the autopilot): check that it streams them "
                                 "to this address (udpin:0.0.0.0:PORT listens for it)")
            self.grabber = stack.enter_context(FrameGrabber(spec.source, self._clock))
            self._t0 = self._clock()
            self.grabber.start()
            stack.enter_context(_signals_stop(self.grabber.stop, self.signals))
        except BaseException:
            stack.close()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        self._stack.close()

    def frames(self) -> Iterator[tuple[TelemetryRow, np.ndarray]]:
        """(row, image) for each frame taken from the source that has telemetry around it, in
        time order, track time counted from the start of the source."""
        size = (self.spec.camera.height, self.spec.camera.width)
        while (frame := self.grabber.take()) is not None:
            if frame.image.shape[:2] != size:
                raise InputError(f"{self.spec.source}: frames are {frame.image.shape[1]}×{frame.image.shape[0]} "
                                 f"px, but the camera is {size[1]}×{size[0]}; give --camera of this source")
            self.listener.wait_after(frame.time_s, self.spec.config.max_wait_s)
            row, why = self.listener.row_at(frame.time_s, frame.index, frame.time_s - self._t0)
            if row is None:
                self.skipped[why] += 1
                continue
            self._captured[frame.index] = frame.time_s
            yield row, frame.image
        self.ended = self.grabber.ended

    def delivered(self, frame: int) -> float:
        """Record that `frame`'s position is handed on now; its latency from capture (s)."""
        latency = self._clock() - self._captured.pop(frame)
        self.latencies.append(latency)
        return latency

    def raise_if_interrupted(self) -> None:
        """A run that a signal ended (its outputs written) still ends as an interrupted command
        does: `Interrupted`, exit status 128 + the signal."""
        if self.signals:
            raise Interrupted(self.signals[0])

    def summary(self) -> dict[str, Any]:
        """What became of the source's frames, and the latency of those that were located."""
        grabber, listener = self.grabber, self.listener
        ended = signal.Signals(self.signals[0]).name if self.signals else self.ended or "interrupted"
        return {"source": self.spec.source, "source_kind": source_kind(self.spec.source),
                "frames_grabbed": grabber.grabbed if grabber else 0,
                "frames_dropped": grabber.dropped if grabber else 0,
                "frames_without_telemetry": sum(self.skipped.values()), "skipped": dict(self.skipped),
                "telemetry_samples": listener.samples if listener else 0, "ended": ended,
                "latency_s": {"median": _percentile(self.latencies, 50), "p90": _percentile(self.latencies, 90),
                              "max": _percentile(self.latencies, 100)}}

    def lines(self) -> list[str]:
        """The summary for a person, one line."""
        s = self.summary()
        latency = s["latency_s"]
        said = (f"latency capture → position median {latency['median']:.3f} s, p90 {latency['p90']:.3f} s"
                if self.latencies else "no frame located")
        return [f"live {s['source']}: {s['frames_grabbed']} frames, {s['frames_dropped']} dropped, "
                f"{s['frames_without_telemetry']} without telemetry; {said} (ended: {s['ended']})"]


@contextlib.contextmanager
def _signals_stop(stop: Callable[[], None], caught: list[int]) -> Iterator[None]:
    """Within the block, the first of SIGNALS (Ctrl-C) ends the source, not the run: the frame in
    hand is finished and the track written, as at the end of a file. The handlers from before
    come back at once, so a second signal stops the run as it would have (`keyregion.interrupts`).
    Only in the main thread (Python's rule for handlers); elsewhere nothing changes."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handle(signum: int, _frame) -> None:
        caught.append(signum)
        restore()
        stop()

    with handled_by(handle) as restore:
        yield
