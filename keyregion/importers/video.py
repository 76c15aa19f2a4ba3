"""A video with its telemetry → flight folder: a DJI .SRT subtitle track or a CSV log is
read and checked first, then interpolated to the time of each kept frame."""

from __future__ import annotations

import math
import re
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from itertools import pairwise
from pathlib import Path

import cv2
import numpy as np

from ..errors import InputError
from ..fileio import atomic_folder, read_csv_rows
from ..flight import TelemetryRow, angle_problem, decoder_messages
from .common import (
    FrameWriter,
    ImportSummary,
    TelemetryError,
    camera_attitude,
    finish,
    lens_camera,
    note_missing_gps,
    parse_number,
    progress_bar,
    scaled_camera,
)

@dataclass(frozen=True)
class Telemetry:
    """Samples of one log (`frame` is the sample's number in the log, `time_s` its own time)
    plus what the reader learned about it (said in the warnings)."""

    samples: tuple[TelemetryRow, ...]
    source: str
    warnings: tuple[str, ...] = ()


# -- telemetry ---------------------------------------------------------------------------

_SRT_TIME = re.compile(r"(\d+):(\d\d):(\d\d)[,.](\d{1,3})\s*-->\s*\d+:\d\d:\d\d[,.]\d{1,3}")
_BRACKET = re.compile(r"\[([^\]]*)\]")
_PAIR = re.compile(r"([A-Za-z_]+)\s*:\s*([^\s\]]+)")
_GPS_TRIPLE = re.compile(r"\bGPS\s*\(\s*([^,()]+?)\s*,\s*([^,()]+?)\s*(?:,[^()]*)?\)")
_HEIGHT = re.compile(r"(?:\bH\s+|\bBAROMETER\s*:\s*)([^\s,]+?)\s*[mM]?(?=[\s,]|$)")
_TAG = re.compile(r"<[^>]*>")
# bracket keys of the DJI forms → our fields ("longtitude" is a real DJI firmware spelling)
_SRT_KEYS = {"latitude": "lat", "longitude": "lon", "longtitude": "lon", "rel_alt": "alt_m", "altitude": "altitude",
             "gb_yaw": "gb_yaw", "gb_pitch": "gb_pitch", "gb_roll": "gb_roll"}


def _srt_block(lines: list[tuple[int, str]], path: Path, number: int) -> TelemetryRow:
    """One subtitle block (index, time line, text lines) → a sample at its start time."""
    line_no, time_line = lines[1] if len(lines) > 1 else lines[0]
    match = _SRT_TIME.search(time_line)
    if match is None:
        raise TelemetryError(f"{path} line {line_no}: expected 'HH:MM:SS,mmm --> HH:MM:SS,mmm', "
                             f"got {time_line.strip()!r}")
    h, m, s, ms = match.groups()
    values: dict[str, float] = {}
    for line, text in lines[2:]:
        where = f"{path} line {line}"
        text = _TAG.sub(" ", text)
        for bracket in _BRACKET.findall(text):
            for key, raw in _PAIR.findall(bracket):
                name = _SRT_KEYS.get(key.lower())
                if name:
                    values[name] = parse_number(raw, key, where)
        gps = _GPS_TRIPLE.search(text)
        if gps:
            values["lon"] = parse_number(gps.group(1), "longitude", where)
            values["lat"] = parse_number(gps.group(2), "latitude", where)
        height = _HEIGHT.search(text)
        if height:
            values.setdefault("alt_m", parse_number(height.group(1), "height", where))
    if "lat" not in values or "lon" not in values:
        raise TelemetryError(f"{path} line {line_no}: no position in this subtitle block "
                             "(expected [latitude: ..] [longitude: ..] or GPS(lon,lat,..))")
    lat, lon = values["lat"], values["lon"]
    if lat == 0.0 and lon == 0.0:  # DJI writes zeros without a fix
        lat = lon = None
    elif not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0):
        raise TelemetryError(f"{path} line {line_no}: latitude {lat} / longitude {lon} out of range")
    heading = roll = pitch = None
    if {"gb_yaw", "gb_pitch", "gb_roll"} <= set(values):
        gimbal = TelemetryRow(number, 0.0, heading_deg=values["gb_yaw"], roll_deg=values["gb_roll"],
                              pitch_deg=values["gb_pitch"])
        if problem := angle_problem(gimbal):
            raise TelemetryError(f"{path} line {line_no}: gimbal {problem}")
        heading, pitch, roll = camera_attitude(values["gb_yaw"], values["gb_pitch"], values["gb_roll"])
    alt = values.get("alt_m", values.get("altitude"))
    start_s = int(h) * 3600 + int(m) * 60 + int(s) + int(ms.ljust(3, "0")) / 1000.0
    return TelemetryRow(number, start_s, lat, lon, alt, heading, roll, pitch)


def read_srt(path: str | Path) -> Telemetry:
    """A DJI subtitle track: `[latitude: x] [longitude: y] [rel_alt: z abs_alt: w]` (and the
    `[latitude : x]`, `[altitude: z]` variants), or the older `GPS(lon,lat,..)` with
    `BAROMETER:z` or `H z m, H.S ..`; optional `[gb_yaw/gb_pitch/gb_roll]` gimbal angles."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig", errors="replace")
    except OSError as exc:
        raise InputError(f"{path}: cannot be read ({exc.strerror})") from None
    blocks: list[list[tuple[int, str]]] = [[]]
    for number, line in enumerate(text.splitlines(), start=1):
        if "\0" in line:
            raise TelemetryError(f"{path} line {number}: a NUL byte; this is not a subtitle text file")
        if line.strip():
            blocks[-1].append((number, line))
        elif blocks[-1]:
            blocks.append([])
    samples = [_srt_block(block, path, k) for k, block in enumerate(b for b in blocks if b)]
    if not samples:
        raise TelemetryError(f"{path}: no subtitle blocks; is this a DJI .SRT file?")
    used_altitude = "rel_alt" not in text and re.search(r"\baltitude\s*:", text) is not None
    warnings = ["SRT alt_m is its [altitude] field, which some firmwares log above sea level"] if used_altitude else []
    return Telemetry(_checked_times(samples, path), f"srt:{path.name}", tuple(warnings))


def _checked_times(samples: list[TelemetryRow], path: Path) -> tuple[TelemetryRow, ...]:
    for before, after in pairwise(samples):
        if after.time_s < before.time_s:
            raise TelemetryError(f"{path}: time goes backwards at {after.time_s:.3f} s (after {before.time_s:.3f} s)")
    return tuple(samples)


CSV_COLUMNS = ("time_s", "lat", "lon", "alt_m", "heading_deg")
CSV_OPTIONAL = ("roll_deg", "pitch_deg")


def _optional(text: str | None, what: str, where: str) -> float | None:
    """An empty or absent cell is a value not logged (None), not an error."""
    return None if text is None or not text.strip() else parse_number(text, what, where)


def read_telemetry_csv(path: str | Path) -> Telemetry:
    """A telemetry log: columns time_s (s from the video start), lat, lon (deg), alt_m (height
    above ground), heading_deg (clockwise from north), optional roll_deg, pitch_deg; a value
    may be empty (not logged) but time_s may not."""
    path = Path(path)
    columns = CSV_COLUMNS + CSV_OPTIONAL
    samples: list[TelemetryRow] = []
    try:
        for number, row in read_csv_rows(path, CSV_COLUMNS, columns, error=TelemetryError, encoding="utf-8-sig",
                                         header_where=f"{path} line 1"):
            where = f"{path} line {number}"
            if not row["time_s"].strip():
                raise TelemetryError(f"{where}: empty time_s")
            sample = TelemetryRow(len(samples), **{c: _optional(row.get(c), c, where) for c in columns})
            if problem := angle_problem(sample):  # before interpolation brings a heading into [0, 360)
                raise TelemetryError(f"{where}: {problem}")
            samples.append(sample)
    except OSError as exc:
        raise InputError(f"{path}: cannot be read ({exc.strerror})") from None
    if not samples:
        raise TelemetryError(f"{path}: no telemetry rows")
    return Telemetry(_checked_times(samples, path), f"csv:{path.name}")


def resample(samples: Sequence[TelemetryRow], times: Sequence[float]) -> list[TelemetryRow]:
    """Telemetry at frame times: linear between the two samples around each time (heading on
    the circle, the short way round), empty where either is missing or the time is outside."""
    t = np.array([s.time_s for s in samples])
    query = np.asarray(times, dtype=float)
    i = np.clip(np.searchsorted(t, query, side="right") - 1, 0, len(t) - 1)
    j = np.minimum(i + 1, len(t) - 1)
    span = t[j] - t[i]
    w = np.where(span > 0, (query - t[i]) / np.where(span > 0, span, 1.0), 0.0)
    inside = (query >= t[0]) & (query <= t[-1])
    columns = {}
    for name in ("lat", "lon", "alt_m", "heading_deg", "roll_deg", "pitch_deg"):
        v = np.array([np.nan if getattr(s, name) is None else getattr(s, name) for s in samples], dtype=float)
        delta = v[j] - v[i]
        if name == "heading_deg":
            delta = (delta + 180.0) % 360.0 - 180.0
        value = np.where(w == 0.0, v[i], v[i] + w * delta)
        if name == "heading_deg":
            value = value % 360.0
        columns[name] = np.where(inside, value, np.nan)
    return [TelemetryRow(k, float(query[k]), *(None if np.isnan(columns[c][k]) else float(columns[c][k])
                                               for c in columns)) for k in range(len(query))]


# -- video -------------------------------------------------------------------------------

def _video_step(src_fps: float, every: int | None, fps: float | None) -> int:
    if every is not None and fps is not None:
        raise InputError("give --every or --fps, not both")
    if every is not None:
        if every < 1:
            raise InputError(f"--every {every}: give a whole number >= 1")
        return every
    if fps is not None:
        if not 0 < fps < math.inf:
            raise InputError(f"--fps {fps}: give a rate > 0")
        return max(1, round(src_fps / fps))
    return 1


def import_video(file: str | Path, out: str | Path, *, srt: str | Path | None = None,
                 telemetry_csv: str | Path | None = None, every: int | None = None, fps: float | None = None,
                 hfov_deg: float | None = None, fx: float | None = None, max_width: int | None = None,
                 overwrite: bool = False, progress: bool = False) -> ImportSummary:
    """A video plus a DJI .SRT or a CSV log → flight folder, keeping every Nth frame; the
    telemetry is interpolated to each kept frame's time in the video."""
    started = time.perf_counter()
    file, out = Path(file), Path(out)
    if srt is not None and telemetry_csv is not None:
        raise InputError("give --srt or --telemetry, not both")
    if hfov_deg is not None and fx is not None:
        raise InputError("give --hfov-deg or --fx, not both")
    if not file.is_file():
        raise InputError(f"{file}: no such video file")
    log = read_srt(srt) if srt is not None else read_telemetry_csv(telemetry_csv) if telemetry_csv is not None else None
    with decoder_messages() as messages:  # a container parser's complaints: said in the refusal, if any
        capture = cv2.VideoCapture(str(file))
    try:
        if not capture.isOpened():
            raise InputError(f"{file}: cannot be opened as a video" + (f" ({messages[0]})" if messages else ""))
        src_fps = capture.get(cv2.CAP_PROP_FPS)
        w, h = int(capture.get(cv2.CAP_PROP_FRAME_WIDTH)), int(capture.get(cv2.CAP_PROP_FRAME_HEIGHT))
        if not src_fps or not math.isfinite(src_fps) or src_fps <= 0 or w <= 0 or h <= 0:
            raise InputError(f"{file}: the video states no frame rate or size")
        step = _video_step(src_fps, every, fps)
        camera, lens = lens_camera(w, h, fx, hfov_deg)
        with atomic_folder(out, overwrite) as root:
            writer = FrameWriter(root, max_width)
            kept = _write_video_frames(capture, writer, step, progress)
            if not kept:
                raise InputError(f"{file}: no frames could be decoded")
            times = [index / src_fps for index in kept]
            warnings = list(log.warnings) if log else []
            if log is None:
                rows = [TelemetryRow(k, t) for k, t in enumerate(times)]
                warnings.append("no --srt or --telemetry: frames only, no telemetry")
            else:
                rows = resample(log.samples, times)
                outside = sum(not log.samples[0].time_s <= t <= log.samples[-1].time_s for t in times)
                if outside:
                    warnings.append(f"{outside} frames lie outside the telemetry's time span: their telemetry is empty")
                note_missing_gps(rows, warnings, "frames")
            notes = [f"{len(kept)} frames of {file.name} ({src_fps:g} fps, every {step}).",
                     f"{lens}, principal point at the centre, no distortion model.",
                     f"Telemetry from {log.source}, linearly interpolated to frame times." if log else "No telemetry."]
            if log and all(s.heading_deg is None for s in log.samples):
                notes.append("The log has no attitude: heading/roll/pitch are empty.")
            frames = [{"frame": k, "video_frame": index, "video_time_s": round(index / src_fps, 4)}
                      for k, index in enumerate(kept)]
            out_camera = scaled_camera(camera, *writer.size(w, h))
            return finish(root, out, out_camera, src_fps / step, f"video:{file}", notes, rows, frames, warnings,
                          started)
    finally:
        capture.release()


def _write_video_frames(capture: cv2.VideoCapture, writer: FrameWriter, step: int, progress: bool) -> list[int]:
    """Write every `step`th frame; grab() skips the others without decoding them. Returns the
    video frame numbers kept."""
    kept: list[int] = []
    total = int(capture.get(cv2.CAP_PROP_FRAME_COUNT)) or None
    for index in progress_bar(_frame_indices(capture), progress, "reading video", total):
        if index % step:
            continue
        with decoder_messages():  # a damaged frame ends the video here, without the decoder's words
            ok, image = capture.retrieve()
        if not ok:
            break
        writer.write_image(len(kept), image)
        kept.append(index)
    return kept


def _frame_indices(capture: cv2.VideoCapture) -> Iterable[int]:
    """Grab (not decode) each frame in turn; the caller retrieves only those it keeps."""
    index = 0
    while True:
        with decoder_messages():
            grabbed = capture.grab()
        if not grabbed:
            return
        yield index
        index += 1
