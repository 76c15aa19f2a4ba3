"""The flight folder: the one on-disk form every source of frames is turned into.

```
FLIGHT/flight.json    camera {width, height, fx, fy, cx, cy[, dist]}, fps, source, notes
FLIGHT/frames/NNNNNN.jpg
FLIGHT/telemetry.csv  frame,time_s,lat,lon,alt_m,heading_deg,roll_deg,pitch_deg
FLIGHT/truth.csv      frame,time_s,lat,lon,alt_m,heading_deg[,roll_deg,pitch_deg]   (simulator only)
FLIGHT/labels.json    per frame, the cars in view as detection ground truth   (simulator only)
```
Telemetry is what the drone logged (lat/lon may be empty on a GPS-denied flight); truth is
what really happened and must never reach an estimate.

A flight is checked whole when it is opened, before any work: flight.json (camera, fps > 0),
every row (`row_problem`: |lat| ≤ 90, |lon| ≤ 180, 0 < alt_m ≤ 100 km, angles within a turn or
two, where logged; frames unique, time strictly increasing) and every frame's JPEG header (its
size is the camera's, it is not cut short); a frame libjpeg finds corrupt is refused when it is
decoded. A bad flight is refused (FlightError naming file and line), never partly used.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import sys
import tempfile
from collections.abc import Iterable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import IO, BinaryIO

import cv2
import numpy as np

from .camera import Intrinsics
from .errors import InputError
from .interrupts import STDERR
from .fileio import read_csv_rows, read_json

TELEMETRY_COLUMNS = ("frame", "time_s", "lat", "lon", "alt_m", "heading_deg", "roll_deg", "pitch_deg")
TRUTH_COLUMNS = ("frame", "time_s", "lat", "lon", "alt_m", "heading_deg")
_DECIMALS = {"time_s": 4, "lat": 8, "lon": 8, "alt_m": 3, "heading_deg": 3, "roll_deg": 3, "pitch_deg": 3}


MAX_ALT_M = 100_000.0                # a height above ground no aircraft reaches: a unit or parsing slip
_ANGLE_LIMITS = {"heading_deg": 720.0, "roll_deg": 180.0, "pitch_deg": 180.0}   # a heading may be unwrapped a turn
MAX_FRAME_PIXELS = 2**30             # what OpenCV decodes (CV_IO_MAX_IMAGE_PIXELS)


class FlightError(InputError):
    """A flight folder that does not follow the contract."""


@dataclass(frozen=True)
class TelemetryRow:
    """One logged sample per frame; any sensor may be missing (None)."""

    frame: int
    time_s: float
    lat: float | None = None
    lon: float | None = None
    alt_m: float | None = None
    heading_deg: float | None = None
    roll_deg: float | None = None
    pitch_deg: float | None = None


@dataclass(frozen=True)
class TruthRow:
    """Where the camera really was (the simulator knows; real flights have none).

    The simulator also writes the true attitude (optional columns beyond the contract).
    """

    frame: int
    time_s: float
    lat: float
    lon: float
    alt_m: float
    heading_deg: float
    roll_deg: float | None = None
    pitch_deg: float | None = None


@dataclass(frozen=True)
class Flight:
    """A flight folder opened for reading: camera, frame list and logged telemetry."""

    root: Path
    camera: Intrinsics
    fps: float
    source: str
    notes: str
    telemetry: tuple[TelemetryRow, ...]
    meta: dict = field(default_factory=dict)

    @classmethod
    def open(cls, root: str | Path) -> "Flight":
        root = Path(root)
        meta_path = root / "flight.json"
        if not meta_path.is_file():
            raise FlightError(f"{root}: not a flight folder (no flight.json); create one with kr-sim flight or kr-import")
        meta = _read_json(meta_path)
        try:
            camera = Intrinsics.from_json(meta["camera"])
            fps = float(meta["fps"])
        except (KeyError, TypeError, ValueError) as exc:
            raise FlightError(f"{meta_path}: bad or missing 'camera'/'fps' ({exc}); see the flight folder format in the README") from None
        if not (math.isfinite(fps) and fps > 0):
            raise FlightError(f"{meta_path}: fps {fps} must be a frame rate > 0")
        if camera.width * camera.height > MAX_FRAME_PIXELS:
            raise FlightError(f"{meta_path}: camera {camera.width}×{camera.height} px is more than a frame can be "
                              "decoded at (2^30 px); re-import the flight with --max-width")
        telemetry_path = root / "telemetry.csv"
        telemetry = tuple(_read_rows(telemetry_path, TelemetryRow, TELEMETRY_COLUMNS[:2]))
        if not telemetry:
            raise FlightError(f"{telemetry_path}: no rows, so the flight has no frames; a flight needs at least one")
        for row in telemetry:
            _check_frame(root / "frames" / frame_name(row.frame), camera)
        extra = {k: v for k, v in meta.items() if k not in ("camera", "fps", "source", "notes")}
        return cls(root, camera, fps, str(meta.get("source", "")), str(meta.get("notes", "")), telemetry, extra)

    @property
    def name(self) -> str:
        """The flight folder's own name: what a dictionary records of it (never the path on this machine)."""
        return self.root.resolve().name

    @property
    def frames(self) -> list[int]:
        return [row.frame for row in self.telemetry]

    def without_compass(self) -> "Flight":
        """The flight with its logged headings dropped: for a compass that is not to be trusted
        (brighton-beach's reverse line logs a yaw half a turn off what its photos show). Nothing
        then gates a fit by the heading or turns a prior by it; the turns come from the images."""
        return replace(self, telemetry=tuple(replace(row, heading_deg=None) for row in self.telemetry))

    def images_only(self) -> "Flight":
        """The flight with every logged sensor dropped (position, height, heading, attitude), only the
        frames' times kept: a cold start from the images alone, for a log not to be trusted at all or to
        measure what the images can do without one (the scale is then searched, the turn found)."""
        return replace(self, telemetry=tuple(TelemetryRow(row.frame, row.time_s) for row in self.telemetry))

    @property
    def frame_names(self) -> list[str]:
        """The frames' file names, as detections files key them."""
        return [frame_name(f) for f in self.frames]

    def frame_path(self, frame: int) -> Path:
        return self.root / "frames" / frame_name(frame)

    def read_frame(self, frame: int) -> np.ndarray:
        """The frame as RGB uint8, refused unless it is the camera's size (an EXIF rotation, a file
        replaced after `open`)."""
        path = self.frame_path(frame)
        image = read_image(path)
        if image.shape[:2] != (self.camera.height, self.camera.width):
            raise FlightError(f"{path}: decodes to {image.shape[1]}×{image.shape[0]} px, but flight.json's camera is "
                              f"{self.camera.width}×{self.camera.height}; re-import the flight")
        return image

    def read_ahead(self, rows: Iterable[TelemetryRow]) -> Iterator[tuple[TelemetryRow, np.ndarray]]:
        """Each row with its frame, the next frame read and decoded in a thread meanwhile (one
        ahead only: a slow consumer never piles frames up)."""
        with ThreadPoolExecutor(max_workers=1, thread_name_prefix="kr-read") as pool:
            pending = None
            for row in rows:
                future = pool.submit(self.read_frame, row.frame)
                if pending is not None:
                    yield pending[0], pending[1].result()
                pending = (row, future)
            if pending is not None:
                yield pending[0], pending[1].result()

    def truth(self) -> list[TruthRow] | None:
        path = self.root / "truth.csv"
        return read_truth(path) if path.is_file() else None


def frame_name(frame: int) -> str:
    return f"{frame:06d}.jpg"


def read_truth(path: str | Path) -> list[TruthRow]:
    return list(_read_rows(Path(path), TruthRow, TRUTH_COLUMNS))


def _read_json(path: Path) -> dict:
    data = read_json(path, FlightError)
    if not isinstance(data, dict):
        raise FlightError(f"{path}: expected a JSON object")
    return data


def row_problem(row: TelemetryRow | TruthRow) -> str | None:
    """What makes one row physically impossible (None if nothing): the rules of every flight's rows."""
    if row.frame < 0:
        return f"frame {row.frame} is negative"
    if (row.lat is None) != (row.lon is None):
        return "lat and lon: give both or neither"
    if row.lat is not None and not -90.0 <= row.lat <= 90.0:
        return f"lat {row.lat} is out of range [-90, 90]"
    if row.lon is not None and not -180.0 <= row.lon <= 180.0:
        return f"lon {row.lon} is out of range [-180, 180]"
    if row.alt_m is not None and row.alt_m <= 0:
        return f"alt_m {row.alt_m} is not a height above ground (> 0); leave it empty where it is unknown"
    if row.alt_m is not None and row.alt_m > MAX_ALT_M:
        return f"alt_m {row.alt_m} is higher than any aircraft flies (at most {MAX_ALT_M:g} m above ground)"
    return angle_problem(row)


def angle_problem(row: TelemetryRow | TruthRow) -> str | None:
    """A heading, roll or pitch that is no attitude (None if none): a log's raw angles are
    checked with this before they are interpolated or converted into range."""
    for name, limit in _ANGLE_LIMITS.items():
        value = getattr(row, name)
        if value is not None and not -limit <= value <= limit:
            return f"{name} {value} is out of range [-{limit:g}, {limit:g}] degrees"
    return None


def checked_rows(rows: Iterable[tuple[str, TelemetryRow | TruthRow]]) -> Iterator[TelemetryRow | TruthRow]:
    """(where, row) pairs → the rows, each checked (`row_problem`), frames unique and time strictly
    increasing; a FlightError names `where` (file and line) of the first bad one."""
    frames: set[int] = set()
    before: float | None = None
    for where, row in rows:
        problem = row_problem(row)
        if problem is None and row.frame in frames:
            problem = f"frame {row.frame} is listed twice"
        if problem is None and before is not None and row.time_s <= before:
            problem = (f"time_s {row.time_s} does not increase (the row before has {before}); frames must be "
                       "in time order with distinct times")
        if problem is not None:
            raise FlightError(f"{where}: {problem}")
        frames.add(row.frame)
        before = row.time_s
        yield row


def _read_rows(path: Path, record: type, required: Sequence[str]) -> Iterator:
    """Parse a CSV into checked records (`checked_rows`), naming the file and line of the first bad value."""
    if not path.is_file():
        raise FlightError(f"{path}: missing; a flight folder needs it (see the README's flight folder format)")
    return checked_rows(_parsed_rows(path, record, required))


def _parsed_rows(path: Path, record: type, required: Sequence[str]) -> Iterator[tuple[str, TelemetryRow | TruthRow]]:
    names = [f.name for f in fields(record)]
    # encoding None, the locale's: the one write_rows writes these files in
    for line, raw in read_csv_rows(path, required, names, error=FlightError, encoding=None):
        values = {}
        for name in names:
            text = raw.get(name, "").strip()
            if not text:
                if name in required:
                    raise FlightError(f"{path}:{line}: empty '{name}'")
                values[name] = None
                continue
            try:
                values[name] = int(text) if name == "frame" else float(text)
            except ValueError:
                raise FlightError(f"{path}:{line}: '{name}' is not a number: {text!r}") from None
            if name != "frame" and not math.isfinite(values[name]):
                raise FlightError(f"{path}:{line}: '{name}' is not finite: {text!r}")
        yield f"{path}:{line}", record(**values)


def _format(value: float | int | None, column: str) -> str:
    if value is None:
        return ""
    if column == "frame":
        return str(int(value))
    return f"{value:.{_DECIMALS[column]}f}"


def write_rows(path: Path, rows: Sequence, columns: Sequence[str]) -> None:
    with path.open("w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(columns)
        for row in rows:
            d = asdict(row)
            writer.writerow([_format(d[c], c) for c in columns])


def write_metadata(root: Path, camera: Intrinsics, fps: float, source: str, notes: str, **extra) -> None:
    meta = {"camera": camera.to_json(), "fps": fps, "source": source, "notes": notes, **extra}
    (root / "flight.json").write_text(json.dumps(meta, indent=2) + "\n")


def write_frame(root: Path, frame: int, image_rgb: np.ndarray, jpeg_quality: int = 90) -> None:
    ok = cv2.imwrite(str(root / "frames" / frame_name(frame)), cv2.cvtColor(image_rgb, cv2.COLOR_RGB2BGR),
                     [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
    if not ok:
        raise OSError(f"could not write frame {frame} under {root}")


IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".tif", ".tiff")


def image_sources(path: str | Path) -> list[Path]:
    """The images to process: a flight folder's frames, a folder of images, or one image file."""
    path = Path(path)
    if path.is_file():
        if path.suffix.lower() not in IMAGE_SUFFIXES:
            raise InputError(f"{path}: not an image ({', '.join(IMAGE_SUFFIXES)}), a folder of images or a flight folder")
        return [path]
    if (path / "flight.json").is_file():
        flight = Flight.open(path)
        return [flight.frame_path(f) for f in flight.frames]
    if path.is_dir():
        images = sorted(p for p in path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        if not images:
            raise InputError(f"{path}: no images ({', '.join(IMAGE_SUFFIXES)}) in this folder")
        return images
    raise InputError(f"{path}: no such file or folder")


def read_image(path: str | Path) -> np.ndarray:
    """Any image file as RGB uint8, or one InputError line naming it. A JPEG cut short is refused
    before it is decoded (libjpeg would fill the rest grey and say so only on stderr), one whose
    data libjpeg finds corrupt when it is decoded; what the decoders print goes to no terminal."""
    try:
        data = Path(path).read_bytes()
    except OSError as exc:
        raise InputError(f"{path}: cannot be read ({exc.strerror})") from None
    if not data:
        raise InputError(f"{path}: cannot be read as an image (an empty file)")
    jpeg = data[:2] == _SOI
    if jpeg:
        problem = jpeg_problem(io.BytesIO(data))
        if problem:
            raise InputError(f"{path}: {problem}")
    with decoder_messages() as messages:
        try:
            image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        except cv2.error as exc:  # e.g. a header claiming more pixels than OpenCV decodes
            too_big = "CV_IO_MAX_IMAGE_PIXELS" in str(exc)
            raise InputError(f"{path}: cannot be read as an image ("
                             f"{'its header claims more than 2^30 pixels' if too_big else 'OpenCV refused it'})") from None
    if image is None:
        raise InputError(f"{path}: cannot be read as an image")
    if jpeg and messages:
        raise InputError(f"{path}: corrupt JPEG (libjpeg: {messages[0]}); copy or export it again")
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


@contextmanager
def decoder_messages() -> Iterator[list[str]]:
    """The lines C decoders (libjpeg, libpng, OpenCV's video readers) write on stderr within the
    block, collected when it ends instead of reaching the terminal or a log: libjpeg's warnings
    are its only sign of corrupt data. Only around a decode: a progress bar inside is silenced too."""
    global _sink
    lines: list[str] = []
    try:
        saved = os.dup(2)
    except OSError:   # no stderr at all (a daemon closed it): nothing to keep clean
        yield lines
        return
    _sink = _sink or tempfile.TemporaryFile()  # one for the process: a new one per frame costs 0.4 ms
    _sink.seek(0)
    _sink.truncate()
    level = cv2.utils.logging.getLogLevel()
    cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)
    with STDERR:   # a line another thread prints meanwhile waits for the decode instead of vanishing
        if sys.stderr is not None:
            sys.stderr.flush()
        os.dup2(_sink.fileno(), 2)
        try:
            yield lines
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            cv2.utils.logging.setLogLevel(level)
            _sink.seek(0)
            lines.extend(line for line in _sink.read().decode(errors="replace").splitlines() if line.strip())


_sink: IO[bytes] | None = None


_SOI, _EOI, _SOS = b"\xff\xd8", b"\xff\xd9", 0xDA
_SOF = set(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}   # frame headers (DHT, JPG and DAC share the range)
_STANDALONE = {0x01, *range(0xD0, 0xD8)}              # markers without a length


def jpeg_problem(fh: BinaryIO, size: tuple[int, int] | None = None) -> str | None:
    """Why this JPEG cannot be a frame (None if it can): not a JPEG, header or scan cut short (no
    end-of-image marker after the scan), or a width × height other than `size`. Reads the header
    and the last bytes only, so a whole flight is checked in a blink."""
    try:
        width, height, scan = _jpeg_header(fh)
    except ValueError as exc:
        return str(exc)
    if size is not None and (width, height) != size:
        return f"is {width}×{height} px, but flight.json's camera is {size[0]}×{size[1]}; re-import the flight"
    end = fh.seek(0, io.SEEK_END)
    fh.seek(max(scan, end - 64))
    if _EOI not in fh.read():   # whatever a camera appends after the image (rare) makes the tail longer
        fh.seek(scan)
        if _EOI not in fh.read():
            return "truncated JPEG (it ends before its end-of-image marker: an interrupted copy?)"
    return None


def _jpeg_header(fh: BinaryIO) -> tuple[int, int, int]:
    """(width, height, offset of the first scan) from the JPEG markers before the image data."""
    if fh.read(2) != _SOI:
        raise ValueError("not a JPEG (no start-of-image marker)")
    size = None
    while True:
        if fh.read(1) != b"\xff":
            raise ValueError("truncated or corrupt JPEG header")
        marker = fh.read(1)
        while marker == b"\xff":   # fill bytes
            marker = fh.read(1)
        if not marker:
            raise ValueError("truncated JPEG header")
        if marker[0] in _STANDALONE:
            continue
        length = int.from_bytes(fh.read(2).ljust(2, b"\0"), "big")
        if marker[0] == _SOS:
            if size is None:
                raise ValueError("corrupt JPEG: a scan before the frame header")
            return (*size, fh.tell())
        if length < (7 if marker[0] in _SOF else 2):
            raise ValueError("corrupt JPEG header")
        if marker[0] in _SOF:
            head = fh.read(5)   # precision, height, width
            size = (int.from_bytes(head[3:5], "big"), int.from_bytes(head[1:3], "big"))
            length -= 5
        fh.seek(length - 2, io.SEEK_CUR)   # past the end of a cut file: the next read finds nothing


def _check_frame(path: Path, camera: Intrinsics) -> None:
    """A frame the flight lists: there, a JPEG, the camera's size and whole."""
    try:
        with path.open("rb") as fh:
            problem = jpeg_problem(fh, (camera.width, camera.height))
    except FileNotFoundError:
        problem = "frame listed in telemetry.csv is missing"
    except OSError as exc:
        problem = f"cannot be read ({exc.strerror})"
    if problem:
        raise FlightError(f"{path}: {problem}")
