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
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Iterator, Sequence
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

import cv2
import numpy as np

from .camera import Intrinsics
from .errors import InputError
from .fileio import read_csv_rows

TELEMETRY_COLUMNS = ("frame", "time_s", "lat", "lon", "alt_m", "heading_deg", "roll_deg", "pitch_deg")
TRUTH_COLUMNS = ("frame", "time_s", "lat", "lon", "alt_m", "heading_deg")
_DECIMALS = {"time_s": 4, "lat": 8, "lon": 8, "alt_m": 3, "heading_deg": 3, "roll_deg": 3, "pitch_deg": 3}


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
        telemetry = tuple(_read_rows(root / "telemetry.csv", TelemetryRow, TELEMETRY_COLUMNS[:2]))
        for row in telemetry:
            if not (root / "frames" / frame_name(row.frame)).is_file():
                raise FlightError(f"{root / 'frames' / frame_name(row.frame)}: frame listed in telemetry.csv is missing")
        extra = {k: v for k, v in meta.items() if k not in ("camera", "fps", "source", "notes")}
        return cls(root, camera, fps, str(meta.get("source", "")), str(meta.get("notes", "")), telemetry, extra)

    @property
    def frames(self) -> list[int]:
        return [row.frame for row in self.telemetry]

    @property
    def frame_names(self) -> list[str]:
        """The frames' file names, as detections files key them."""
        return [frame_name(f) for f in self.frames]

    def frame_path(self, frame: int) -> Path:
        return self.root / "frames" / frame_name(frame)

    def read_frame(self, frame: int) -> np.ndarray:
        """The frame as RGB uint8."""
        return read_image(self.frame_path(frame))

    def truth(self) -> list[TruthRow] | None:
        path = self.root / "truth.csv"
        return read_truth(path) if path.is_file() else None


def frame_name(frame: int) -> str:
    return f"{frame:06d}.jpg"


def read_truth(path: str | Path) -> list[TruthRow]:
    return list(_read_rows(Path(path), TruthRow, TRUTH_COLUMNS))


def _read_json(path: Path) -> dict:
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise FlightError(f"{path}: not valid JSON ({exc})") from None
    if not isinstance(data, dict):
        raise FlightError(f"{path}: expected a JSON object")
    return data


def _read_rows(path: Path, record: type, required: Sequence[str]) -> Iterator:
    """Parse a CSV into records, naming the file and line of the first bad value."""
    if not path.is_file():
        raise FlightError(f"{path}: missing; a flight folder needs it (see the README's flight folder format)")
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
        yield record(**values)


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
    """Any image file as RGB uint8."""
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise InputError(f"{path}: cannot be read as an image")
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
