"""What the importers share: the frame writer, camera guesses, number parsing, and the
finishing step that writes telemetry.csv and flight.json and sums up the import."""

from __future__ import annotations

import io
import math
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np
from PIL import Image, UnidentifiedImageError
from scipy.spatial.transform import Rotation

from ..camera import Intrinsics
from ..errors import InputError
from ..flight import (TELEMETRY_COLUMNS, TelemetryRow, checked_rows, frame_name, jpeg_problem, read_image, write_metadata,
                      write_rows)
from ..progress import bar

# The common DJI wide lens is 24 mm full-frame equivalent: 2 atan(18 / 24) = 73.7 deg across
# the sensor width, which 16:9 video keeps (it crops the 4:3 sensor in height only).
DEFAULT_HFOV_DEG = 73.7

PHOTO_SUFFIXES = (".jpg", ".jpeg")


class TelemetryError(InputError):
    """Telemetry or image metadata that cannot be read as the format says."""


@dataclass
class ImportSummary:
    """What an import wrote: the `--json` summary of `kr-import`."""

    out: str
    frames: int
    with_gps: int
    camera: dict
    source: str
    fps: float
    warnings: list[str] = field(default_factory=list)
    seconds: float = 0.0


def parse_number(text: str, what: str, where: str) -> float:
    """A finite float, or a TelemetryError that names the place and the bad text."""
    value = text.strip()
    try:
        number = float(value)
    except ValueError:
        raise TelemetryError(f"{where}: {what} {value!r} is not a number") from None
    if not math.isfinite(number):
        raise TelemetryError(f"{where}: {what} {value!r} is not finite")
    return number


def camera_attitude(gimbal_yaw: float, gimbal_pitch: float, gimbal_roll: float) -> tuple[float, float, float]:
    """(heading, pitch, roll) of a gimbal camera in our Pose convention (camera.py).

    DJI gimbal angles are ZYX Euler angles of a frame whose x axis is the optical axis, so
    pitch -90 is nadir. Our pose is a nadir camera on a body with ZYX heading, pitch, roll;
    the two differ by a 90 deg turn about y: gimbal -70 gives pitch +20 (20 deg forward), and
    gimbal roll at nadir turns the image about the optical axis, i.e. adds to the heading.
    """
    rot = Rotation.from_euler("ZYX", [gimbal_yaw, gimbal_pitch, gimbal_roll], degrees=True)
    heading, pitch, roll = (rot * Rotation.from_euler("Y", 90.0, degrees=True)).as_euler("ZYX", degrees=True)
    return float(heading % 360.0), float(pitch), float(roll)


class FrameWriter:
    """Writes frames/NNNNNN.jpg, resizing to at most `max_width` px wide; JPEGs that need no
    resizing are copied byte for byte, so nothing is lost to a second compression."""

    def __init__(self, root: Path, max_width: int | None, jpeg_quality: int = 92) -> None:
        if max_width is not None and max_width < 16:
            raise InputError(f"--max-width {max_width}: give at least 16 px")
        self.frames = root / "frames"
        self.frames.mkdir()
        self.max_width = max_width
        self.jpeg_quality = jpeg_quality

    def size(self, width: int, height: int) -> tuple[int, int]:
        """Output size for a source of this size."""
        if self.max_width is None or width <= self.max_width:
            return width, height
        return self.max_width, max(1, round(height * self.max_width / width))

    def write_file(self, frame: int, path: Path, width: int, height: int) -> None:
        """The image at `path` as frame `frame`; one cut short, or not of the size its header gave
        (`width` × `height`), is refused here, so that an import never writes a frame that the
        flight would be refused for."""
        if path.suffix.lower() in PHOTO_SUFFIXES and self.size(width, height) == (width, height):
            data = path.read_bytes()
            problem = jpeg_problem(io.BytesIO(data), (width, height))
            if problem:
                raise InputError(f"{path}: {problem}")
            (self.frames / frame_name(frame)).write_bytes(data)
            return
        self.write_image(frame, cv2.cvtColor(read_image(path), cv2.COLOR_RGB2BGR))

    def write_image(self, frame: int, image_bgr: np.ndarray) -> None:
        height, width = image_bgr.shape[:2]
        size = self.size(width, height)
        if size != (width, height):
            image_bgr = cv2.resize(image_bgr, size, interpolation=cv2.INTER_AREA)
        path = self.frames / frame_name(frame)
        if not cv2.imwrite(str(path), image_bgr, [cv2.IMWRITE_JPEG_QUALITY, self.jpeg_quality]):
            raise OSError(f"could not write frame {frame} under {self.frames}")


def scaled_camera(camera: Intrinsics, width: int, height: int) -> Intrinsics:
    """The same camera for frames resized to width x height (principal point kept centred)."""
    sx, sy = width / camera.width, height / camera.height
    return Intrinsics(width, height, camera.fx * sx, camera.fy * sy, width / 2.0, height / 2.0)


def lens_camera(width: int, height: int, fx: float | None, hfov_deg: float | None) -> tuple[Intrinsics, str]:
    """Intrinsics for a camera that does not describe its lens: a given fx or field of view,
    else DEFAULT_HFOV_DEG; with how fx was found, for the notes."""
    if fx is not None:
        return Intrinsics(width, height, fx, fx, width / 2.0, height / 2.0), f"fx {fx:g} px given"
    hfov = DEFAULT_HFOV_DEG if hfov_deg is None else hfov_deg
    if not 0.0 < hfov < 180.0:
        raise InputError(f"--hfov-deg {hfov:g}: give a field of view between 0 and 180 deg")
    guess = " (default: a 24 mm-equivalent DJI lens)" if hfov_deg is None else ""
    return Intrinsics.from_fov(width, height, hfov), f"fx from a horizontal FOV of {hfov:g} deg{guess}"


def progress_bar(items: Iterable, progress: bool, desc: str, total: int | None = None) -> Iterable:
    """A progress bar over `items` that `progress=False` (kr-import -q) hides."""
    return bar(items, desc=desc, total=total, unit="frame", disable=not progress, leave=False)


def finish(root: Path, out: Path, camera: Intrinsics, fps: float, source: str, notes: Sequence[str],
           rows: Sequence[TelemetryRow], frames: list[dict], warnings: Sequence[str], started: float) -> ImportSummary:
    """Write telemetry.csv and flight.json into the folder being built; summarise. The rows are
    checked as `Flight.open` will check them, so an import never writes a flight that is refused."""
    warnings = list(warnings)
    files = {f["frame"]: f["file"] for f in frames if "file" in f}   # photos and params name their image
    rows = list(checked_rows((f"{source}, frame {row.frame}" + (f" ({files[row.frame]})" if row.frame in files else ""),
                              row) for row in _above_ground(rows, warnings)))
    write_rows(root / "telemetry.csv", rows, TELEMETRY_COLUMNS)
    write_metadata(root, camera, fps, source, " ".join(notes), frames=frames)
    with_gps = sum(row.lat is not None and row.lon is not None for row in rows)
    return ImportSummary(str(out), len(rows), with_gps, camera.to_json(), source, round(fps, 6), warnings,
                         round(time.perf_counter() - started, 2))


def _above_ground(rows: Sequence[TelemetryRow], warnings: list[str]) -> list[TelemetryRow]:
    """The rows with a logged height ≤ 0 (still on the ground, or a take-off point above the
    terrain below) left without one, and a warning that counts them: no flight has a height ≤ 0."""
    low = sum(row.alt_m is not None and row.alt_m <= 0 for row in rows)
    if low:
        warnings.append(f"{low} of {len(rows)} frames logged a height ≤ 0 m (on the ground?): alt_m left empty there")
    return [replace(row, alt_m=None) if row.alt_m is not None and row.alt_m <= 0 else row for row in rows]


def note_missing_gps(rows: Sequence[TelemetryRow], warnings: list[str], what: str) -> None:
    """Warn how many of the rows (photos, frames, images: `what`) have no position."""
    missing = sum(row.lat is None or row.lon is None for row in rows)
    if missing:
        warnings.append(f"{missing} of {len(rows)} {what} have no GPS position (lat/lon left empty)")


def image_size(path: Path) -> tuple[int, int]:
    """(width, height) from the image's header (Pillow reads no pixels), or one InputError line."""
    try:
        with Image.open(path) as image:
            return image.size
    except (UnidentifiedImageError, OSError) as exc:
        raise InputError(f"{path}: cannot be read as an image ({exc})") from None


def image_folder(src: Path) -> Path:
    """SRC/images when SRC is a dataset folder holding one (as in shared/data/real), else SRC."""
    if not src.is_dir():
        raise InputError(f"{src}: not a folder of images")
    return src / "images" if (src / "images").is_dir() else src
