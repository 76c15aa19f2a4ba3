"""Turn real drone data into flight folders: a folder of photos, a video with its telemetry,
or images with per-image parameter files (see `flight.py` for the folder contract).

Every importer reads and checks all telemetry before it writes anything, then builds the
folder through `flight.atomic_folder`, so bad input leaves no OUT behind. Problems with the
input raise `TelemetryError` (an `InputError`) with one line naming the file and, where
there is one, the line.
"""

from __future__ import annotations

import csv
import math
import re
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from datetime import datetime
from itertools import pairwise
from pathlib import Path

import cv2
import numpy as np
from PIL import ExifTags, Image, UnidentifiedImageError
from scipy.spatial.transform import Rotation
from tqdm import tqdm

from .camera import Intrinsics
from .errors import InputError
from .flight import (
    TELEMETRY_COLUMNS,
    TelemetryRow,
    atomic_folder,
    frame_name,
    write_metadata,
    write_rows,
)

# The common DJI wide lens is 24 mm full-frame equivalent: 2 atan(18 / 24) = 73.7 deg across
# the sensor width, which 16:9 video keeps (it crops the 4:3 sensor in height only).
DEFAULT_HFOV_DEG = 73.7

# Sensor width (mm) of common DJI cameras by EXIF Model, for fx from the real focal length.
SENSOR_WIDTH_MM = {
    "FC7303": 6.17,  # Mini 2
    "FC7203": 6.17,  # Mavic Mini
    "FC3582": 9.7,  # Mini 3 Pro
    "FC2103": 6.17,  # Mavic Air
    "FC3170": 6.4,  # Mavic Air 2
    "FC3411": 13.2,  # Air 2S
    "FC220": 6.17,  # Mavic Pro
    "L1D-20C": 13.2,  # Mavic 2 Pro
    "FC330": 6.17,  # Phantom 4
    "FC6310": 13.2,  # Phantom 4 Pro
}

PHOTO_SUFFIXES = (".jpg", ".jpeg")
PARAM_IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")


class TelemetryError(InputError):
    """Telemetry or image metadata that cannot be read as the format says."""


@dataclass(frozen=True)
class Telemetry:
    """Samples of one log (`frame` is the sample's number in the log, `time_s` its own time)
    plus what the reader learned about it (said in the warnings)."""

    samples: tuple[TelemetryRow, ...]
    source: str
    warnings: tuple[str, ...] = ()


@dataclass(frozen=True)
class Photo:
    """What one drone photo says about itself (EXIF and DJI XMP)."""

    path: Path
    width: int
    height: int
    taken: datetime | None
    lat: float | None
    lon: float | None
    rel_alt_m: float | None
    make: str
    model: str
    focal_mm: float | None
    focal_35mm: float | None
    flight_ypr: tuple[float | None, float | None, float | None]
    gimbal_ypr: tuple[float | None, float | None, float | None]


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


def _number(text: str, what: str, where: str) -> float:
    """A finite float, or a TelemetryError that names the place and the bad text."""
    value = text.strip()
    try:
        number = float(value)
    except ValueError:
        raise TelemetryError(f"{where}: {what} {value!r} is not a number") from None
    if not math.isfinite(number):
        raise TelemetryError(f"{where}: {what} {value!r} is not finite")
    return number


def _optional(text: str | None, what: str, where: str) -> float | None:
    return None if text is None or not text.strip() else _number(text, what, where)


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


# -- frames ------------------------------------------------------------------------------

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
        if path.suffix.lower() in PHOTO_SUFFIXES and self.size(width, height) == (width, height):
            (self.frames / frame_name(frame)).write_bytes(path.read_bytes())
            return
        image = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if image is None:
            raise InputError(f"{path}: cannot be read as an image")
        self.write_image(frame, image)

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


def _progress(items: Iterable, progress: bool, desc: str, total: int | None = None) -> Iterable:
    return tqdm(items, desc=desc, total=total, unit="frame", disable=not progress, leave=False)


def _finish(root: Path, out: Path, camera: Intrinsics, fps: float, source: str, notes: Sequence[str],
            rows: Sequence[TelemetryRow], frames: list[dict], warnings: Sequence[str], started: float) -> ImportSummary:
    """Write telemetry.csv and flight.json into the folder being built; summarise."""
    write_rows(root / "telemetry.csv", rows, TELEMETRY_COLUMNS)
    write_metadata(root, camera, fps, source, " ".join(notes), frames=frames)
    with_gps = sum(row.lat is not None and row.lon is not None for row in rows)
    return ImportSummary(str(out), len(rows), with_gps, camera.to_json(), source, round(fps, 6), list(warnings),
                         round(time.perf_counter() - started, 2))


def _gps_note(rows: Sequence[TelemetryRow], warnings: list[str], what: str) -> None:
    missing = sum(row.lat is None or row.lon is None for row in rows)
    if missing:
        warnings.append(f"{missing} of {len(rows)} {what} have no GPS position (lat/lon left empty)")


def _image_folder(src: Path) -> Path:
    """SRC/images when SRC is a dataset folder holding one (as in shared/data/real), else SRC."""
    if not src.is_dir():
        raise InputError(f"{src}: not a folder of images")
    return src / "images" if (src / "images").is_dir() else src


# -- photos ------------------------------------------------------------------------------

_GPS_LAT_REF, _GPS_LAT, _GPS_LON_REF, _GPS_LON = 1, 2, 3, 4
_XMP_PACKET = re.compile(rb"<x:xmpmeta\b.*?</x:xmpmeta>", re.DOTALL)


def _exif_text(value: object) -> str:
    return str(value or "").replace("\x00", "").strip()


def _dms(value: object, ref: object, negative: str, where: str) -> float | None:
    """Degrees from EXIF (deg, min, sec) rationals and an N/S or E/W reference."""
    try:
        d, m, s = (float(v) for v in value)  # type: ignore[union-attr]
    except (TypeError, ValueError, ZeroDivisionError):
        raise TelemetryError(f"{where}: EXIF GPS coordinate {value!r} is not (degrees, minutes, seconds)") from None
    degrees = d + m / 60.0 + s / 3600.0
    if not math.isfinite(degrees):
        return None
    return -degrees if _exif_text(ref).upper() == negative else degrees


def xmp_values(data: bytes, keys: Sequence[str], where: str) -> dict[str, float]:
    """`drone-dji:KEY` numbers from the XMP packet in raw JPEG bytes, as attributes or elements.

    Only that packet is searched, as text: nothing in the file is parsed as XML or executed.
    """
    match = _XMP_PACKET.search(data)
    if match is None:
        return {}
    packet = match.group().decode("utf-8", "replace")
    values = {}
    for key in keys:
        found = (re.search(rf'drone-dji:{key}\s*=\s*["\']([^"\']*)["\']', packet)
                 or re.search(rf"<drone-dji:{key}>([^<]*)</drone-dji:{key}>", packet))
        if found:
            values[key] = _number(found.group(1), f"XMP drone-dji:{key}", where)
    return values


_XMP_KEYS = ("RelativeAltitude", "FlightYawDegree", "FlightPitchDegree", "FlightRollDegree",
             "GimbalYawDegree", "GimbalPitchDegree", "GimbalRollDegree")


def read_photo(path: Path) -> Photo:
    """EXIF (Pillow) and DJI XMP of one photo; raises InputError if it is not an image."""
    data = path.read_bytes()
    try:
        with Image.open(path) as image:
            width, height = image.size
            exif = image.getexif()
    except (UnidentifiedImageError, OSError) as exc:
        raise InputError(f"{path}: cannot be read as an image ({exc})") from None
    sub = exif.get_ifd(ExifTags.IFD.Exif)
    gps = exif.get_ifd(ExifTags.IFD.GPSInfo)
    lat = lon = None
    if _GPS_LAT in gps and _GPS_LON in gps:
        lat = _dms(gps[_GPS_LAT], gps.get(_GPS_LAT_REF), "S", str(path))
        lon = _dms(gps[_GPS_LON], gps.get(_GPS_LON_REF), "W", str(path))
        if lat == 0.0 and lon == 0.0:  # written without a fix
            lat = lon = None
    taken = None
    stamp = _exif_text(sub.get(ExifTags.Base.DateTimeOriginal) or exif.get(ExifTags.Base.DateTime))
    if stamp:
        try:
            taken = datetime.strptime(stamp, "%Y:%m:%d %H:%M:%S")
        except ValueError:
            raise TelemetryError(f"{path}: EXIF DateTimeOriginal {stamp!r} is not 'YYYY:MM:DD HH:MM:SS'") from None
        subsec = _exif_text(sub.get(ExifTags.Base.SubsecTimeOriginal))
        if subsec.isdigit():
            taken = taken.replace(microsecond=int(float("0." + subsec) * 1e6))
    xmp = xmp_values(data, _XMP_KEYS, str(path))
    focal = sub.get(ExifTags.Base.FocalLength)
    focal35 = sub.get(ExifTags.Base.FocalLengthIn35mmFilm)
    return Photo(
        path, width, height, taken, lat, lon, xmp.get("RelativeAltitude"),
        _exif_text(exif.get(ExifTags.Base.Make)), _exif_text(exif.get(ExifTags.Base.Model)),
        float(focal) if focal else None, float(focal35) if focal35 else None,
        (xmp.get("FlightYawDegree"), xmp.get("FlightPitchDegree"), xmp.get("FlightRollDegree")),
        (xmp.get("GimbalYawDegree"), xmp.get("GimbalPitchDegree"), xmp.get("GimbalRollDegree")),
    )


def photo_camera(photo: Photo, fx: float | None = None, sensor_width_mm: float | None = None) -> tuple[Intrinsics, str]:
    """Intrinsics of a photo and how fx was found: --fx, focal mm over a sensor width given or
    from SENSOR_WIDTH_MM, or the 35 mm equivalent (fx = f35 / 36 mm x width)."""
    w, h = photo.width, photo.height
    if fx is not None:
        how = f"fx {fx:g} px given"
    elif sensor_width_mm is not None and photo.focal_mm:
        fx = photo.focal_mm / sensor_width_mm * w
        how = f"focal {photo.focal_mm:g} mm on a {sensor_width_mm:g} mm sensor"
    elif photo.focal_35mm:
        fx, how = photo.focal_35mm / 36.0 * w, f"35 mm equivalent {photo.focal_35mm:g} mm"
    elif photo.focal_mm and photo.model.upper() in SENSOR_WIDTH_MM:
        width_mm = SENSOR_WIDTH_MM[photo.model.upper()]
        fx = photo.focal_mm / width_mm * w
        how = f"focal {photo.focal_mm:g} mm on the {photo.model} {width_mm:g} mm sensor"
    else:
        raise InputError(f"{photo.path}: no FocalLengthIn35mmFilm and no known sensor for model {photo.model!r}; "
                         "pass --fx or --sensor-width-mm")
    if fx <= 0:
        raise InputError(f"{photo.path}: focal length gives fx {fx:g} px; pass --fx")
    return Intrinsics(w, h, fx, fx, w / 2.0, h / 2.0), how


def photo_attitude(photo: Photo) -> tuple[float | None, float | None, float | None, bool]:
    """(heading, roll, pitch) of the camera, and whether the gimbal angles were recorded.

    All gimbal angles exactly 0 (DJI Mini 2 firmware) or absent means "not recorded":
    assume nadir with the aircraft's heading (nothing at all without a flight yaw either).
    """
    gimbal = photo.gimbal_ypr
    if None not in gimbal and gimbal != (0.0, 0.0, 0.0):
        heading, pitch, roll = camera_attitude(*gimbal)  # type: ignore[arg-type]
        return heading, roll, pitch, True
    flight_yaw = photo.flight_ypr[0]
    if flight_yaw is None:
        return None, None, None, False
    return flight_yaw % 360.0, 0.0, 0.0, False


def import_photos(src_dir: str | Path, out: str | Path, *, max_width: int | None = None, fx: float | None = None,
                  sensor_width_mm: float | None = None, overwrite: bool = False,
                  progress: bool = False) -> ImportSummary:
    """A folder of drone photos (EXIF GPS/time/lens, DJI XMP height and attitude) → flight folder.

    For the car detector (~0.1 m/px) at ~110 m, 4000 px wide DJI Mini 2 photos (4 cm/px)
    want `max_width=1600`; fx, fy and the principal point are scaled with the frames.
    """
    started = time.perf_counter()
    src_dir, out = Path(src_dir), Path(out)
    src_dir = _image_folder(src_dir)
    files = sorted(p for p in src_dir.iterdir() if p.suffix.lower() in PHOTO_SUFFIXES)
    warnings: list[str] = []
    photos = []
    for path in _progress(files, progress, "reading photos"):
        try:
            photos.append(read_photo(path))
        except TelemetryError:
            raise
        except InputError as exc:
            warnings.append(f"skipped {exc}")
    if not photos:
        raise InputError(f"{src_dir}: no readable JPEG photos ({', '.join(PHOTO_SUFFIXES)}) in this folder")
    first = photos[0]
    other = [p.path.name for p in photos if (p.width, p.height, p.model) != (first.width, first.height, first.model)]
    if other:
        raise InputError(f"{src_dir}: photos from more than one camera or size ({first.path.name} vs {other[0]}); "
                         "import each camera into its own flight folder")
    if all(p.taken is not None for p in photos):
        photos.sort(key=lambda p: (p.taken, p.path.name))
        times = [(p.taken - photos[0].taken).total_seconds() for p in photos]  # type: ignore[operator]
    else:
        warnings.append("some photos have no EXIF capture time: ordered by name, time_s is the frame number")
        times = [float(i) for i in range(len(photos))]
    gaps = np.diff(times)
    fps = 1.0 / float(np.median(gaps)) if len(gaps) and np.median(gaps) > 0 else 1.0

    camera, fx_how = photo_camera(first, fx, sensor_width_mm)
    rows, recorded = [], []
    for frame, (photo, t) in enumerate(zip(photos, times)):
        heading, roll, pitch, has_gimbal = photo_attitude(photo)
        recorded.append(has_gimbal)
        rows.append(TelemetryRow(frame, t, photo.lat, photo.lon, photo.rel_alt_m, heading, roll, pitch))
    notes = [f"{len(photos)} photos from {first.make} {first.model} in {src_dir}.",
             f"fx from the {fx_how}, principal point at the centre, no distortion model.",
             "alt_m is the DJI XMP RelativeAltitude, height above take-off: our stand-in for height above ground."]
    if not all(recorded):
        count = recorded.count(False)
        notes.append(f"Camera attitude is not recorded in {count} photos (DJI gimbal angles all 0.00 or absent): "
                     "assumed nadir (pitch/roll 0) with heading = FlightYawDegree; "
                     "kr-map --georef telemetry self-calibrates it.")
        warnings.append(f"camera attitude not recorded in {count} of {len(photos)} photos (gimbal angles all 0.00 or "
                        "absent): assumed nadir, heading = flight yaw")
    _gps_note(rows, warnings, "photos")
    if any(p.rel_alt_m is None for p in photos):
        warnings.append("some photos have no DJI RelativeAltitude: alt_m left empty")

    with atomic_folder(out, overwrite) as root:
        writer = FrameWriter(root, max_width)
        for frame, photo in enumerate(_progress(photos, progress, "writing frames")):
            writer.write_file(frame, photo.path, photo.width, photo.height)
        out_camera = scaled_camera(camera, *writer.size(camera.width, camera.height))
        frames = [{"frame": i, "file": p.path.name, "taken": p.taken.isoformat() if p.taken else None}
                  for i, p in enumerate(photos)]
        return _finish(root, out, out_camera, fps, f"photos:{src_dir}", notes, rows, frames, warnings, started)


# -- video telemetry ----------------------------------------------------------------------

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
                    values[name] = _number(raw, key, where)
        gps = _GPS_TRIPLE.search(text)
        if gps:
            values["lon"] = _number(gps.group(1), "longitude", where)
            values["lat"] = _number(gps.group(2), "latitude", where)
        height = _HEIGHT.search(text)
        if height:
            values.setdefault("alt_m", _number(height.group(1), "height", where))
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


def read_telemetry_csv(path: str | Path) -> Telemetry:
    """A telemetry log: columns time_s (s from the video start), lat, lon (deg), alt_m (height
    above ground), heading_deg (clockwise from north), optional roll_deg, pitch_deg; a value
    may be empty (not logged) but time_s may not."""
    path = Path(path)
    try:
        with path.open(newline="", encoding="utf-8-sig") as fh:
            reader = csv.DictReader(fh)
            missing = [c for c in CSV_COLUMNS if c not in (reader.fieldnames or [])]
            if missing:
                raise TelemetryError(f"{path} line 1: missing column(s) {', '.join(missing)}; "
                                     f"expected {','.join(CSV_COLUMNS + CSV_OPTIONAL)}")
            samples = []
            for number, row in enumerate(reader, start=2):
                where = f"{path} line {number}"
                if not (row.get("time_s") or "").strip():
                    raise TelemetryError(f"{where}: empty time_s")
                values = {c: _optional(row.get(c), c, where) for c in CSV_COLUMNS + CSV_OPTIONAL}
                samples.append(TelemetryRow(len(samples), **values))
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


def _video_step(src_fps: float, every: int | None, fps: float | None) -> int:
    if every is not None and fps is not None:
        raise InputError("give --every or --fps, not both")
    if every is not None:
        if every < 1:
            raise InputError(f"--every {every}: give a whole number >= 1")
        return every
    if fps is not None:
        if fps <= 0:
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
    capture = cv2.VideoCapture(str(file))
    try:
        if not capture.isOpened():
            raise InputError(f"{file}: cannot be opened as a video")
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
                _gps_note(rows, warnings, "frames")
            notes = [f"{len(kept)} frames of {file.name} ({src_fps:g} fps, every {step}).",
                     f"{lens}, principal point at the centre, no distortion model.",
                     f"Telemetry from {log.source}, linearly interpolated to frame times." if log else "No telemetry."]
            if log and all(s.heading_deg is None for s in log.samples):
                notes.append("The log has no attitude: heading/roll/pitch are empty.")
            frames = [{"frame": k, "video_frame": index, "video_time_s": round(index / src_fps, 4)}
                      for k, index in enumerate(kept)]
            out_camera = scaled_camera(camera, *writer.size(w, h))
            return _finish(root, out, out_camera, src_fps / step, f"video:{file}", notes, rows, frames, warnings,
                           started)
    finally:
        capture.release()


def _write_video_frames(capture: cv2.VideoCapture, writer: FrameWriter, step: int, progress: bool) -> list[int]:
    """Write every `step`th frame; grab() skips the others without decoding them. Returns the
    video frame numbers kept."""
    kept: list[int] = []
    total = int(capture.get(cv2.CAP_PROP_FRAME_COUNT)) or None
    for index in _progress(_frame_indices(capture), progress, "reading video", total):
        if index % step:
            continue
        ok, image = capture.retrieve()
        if not ok:
            break
        writer.write_image(len(kept), image)
        kept.append(index)
    return kept


def _frame_indices(capture: cv2.VideoCapture) -> Iterable[int]:
    """Grab (not decode) each frame in turn; the caller retrieves only those it keeps."""
    index = 0
    while capture.grab():
        yield index
        index += 1


# -- images with parameter files ------------------------------------------------------------

_PARAM_LINE = re.compile(r"^\s*([A-Za-z_]+)\s*=\s*(.*?)\s*$")


def read_params(path: Path, frame: int, time_s: float) -> TelemetryRow:
    """`GPS = lat,lon`, `height = h`, `rotation = deg` (the uas-columbus form) → the frame's
    telemetry, camera assumed nadir (the files have no pitch/roll, nor a time).
    `rotation` is the clockwise turn that makes the frame north-up: the image top's heading."""
    values: dict[str, float] = {}
    try:
        lines = path.read_text(encoding="utf-8-sig").splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: cannot be read as text ({exc})") from None
    for number, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        where = f"{path} line {number}"
        match = _PARAM_LINE.match(line)
        if match is None:
            raise TelemetryError(f"{where}: expected 'name = value', got {line.strip()!r}")
        key, raw = match.group(1).lower(), match.group(2)
        if key == "gps":
            parts = raw.split(",")
            if len(parts) != 2:
                raise TelemetryError(f"{where}: GPS {raw!r} is not 'lat,lon'")
            values["lat"], values["lon"] = _number(parts[0], "latitude", where), _number(parts[1], "longitude", where)
        elif key in ("height", "rotation"):
            values[key] = _number(raw, key, where)
    rotation = values.get("rotation")
    heading = None if rotation is None else rotation % 360.0
    return TelemetryRow(frame, time_s, values.get("lat"), values.get("lon"), values.get("height"), heading, 0.0, 0.0)


def import_params(src_dir: str | Path, out: str | Path, *, params_dir: str | Path | None = None, fps: float = 1.0,
                  hfov_deg: float | None = None, fx: float | None = None, max_width: int | None = None,
                  overwrite: bool = False, progress: bool = False) -> ImportSummary:
    """Images (SRC/images or SRC itself) with one parameter file each (SRC/params/<stem>.txt or
    beside the image) → flight folder, frames in name order."""
    started = time.perf_counter()
    src_dir, out = Path(src_dir), Path(out)
    image_dir = _image_folder(src_dir)
    params_dir = Path(params_dir) if params_dir else src_dir / "params" if (src_dir / "params").is_dir() else image_dir
    if fps <= 0:
        raise InputError(f"--fps {fps}: give a rate > 0")
    images = sorted(p for p in image_dir.iterdir() if p.suffix.lower() in PARAM_IMAGE_SUFFIXES)
    if not images:
        raise InputError(f"{image_dir}: no images ({', '.join(PARAM_IMAGE_SUFFIXES)})")
    params = {p.stem: p for p in params_dir.glob("*.txt")}
    warnings = []
    orphans = sorted(set(params) - {p.stem for p in images})
    if orphans:
        warnings.append(f"{len(orphans)} parameter file(s) without an image skipped: {', '.join(orphans)}")
    sizes = {}
    for path in images:
        with Image.open(path) as image:
            sizes[path] = image.size
    if len(set(sizes.values())) > 1:
        raise InputError(f"{image_dir}: images of more than one size; import each camera into its own flight folder")
    rows = [read_params(params[path.stem], frame, frame / fps) if path.stem in params
            else TelemetryRow(frame, frame / fps) for frame, path in enumerate(images)]
    without = [p.name for p in images if p.stem not in params]
    if without:
        warnings.append(f"{len(without)} image(s) without a parameter file keep empty telemetry: {', '.join(without)}")
    _gps_note(rows, warnings, "images")
    w, h = sizes[images[0]]
    camera, lens = lens_camera(w, h, fx, hfov_deg)
    notes = [f"{len(images)} images of {image_dir} with parameter files from {params_dir}.",
             (f"The files give position (GPS), height and rotation only. Missing: capture times (time_s is the "
              f"frame number at a nominal {fps:g} fps), camera intrinsics ({lens}), height units and datum "
              "(taken as metres above ground), and camera pitch/roll (assumed nadir)."),
             ("heading_deg is the files' rotation (the clockwise turn that makes the frame north-up); "
              "its sign convention is not verified. Frame names may jump between sequences.")]
    with atomic_folder(out, overwrite) as root:
        writer = FrameWriter(root, max_width)
        for frame, path in enumerate(_progress(images, progress, "writing frames")):
            writer.write_file(frame, path, w, h)
        frames = [{"frame": i, "file": p.name, "params": params[p.stem].name if p.stem in params else None}
                  for i, p in enumerate(images)]
        return _finish(root, out, scaled_camera(camera, *writer.size(w, h)), fps, f"params:{src_dir}", notes, rows,
                       frames, warnings, started)

