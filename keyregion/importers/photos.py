"""Drone photos → flight folder: EXIF GPS, capture time and lens (Pillow), DJI XMP height
and attitude (searched as text in the JPEG bytes)."""

from __future__ import annotations

import math
import re
import time
from collections.abc import Sequence
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path

import numpy as np
from PIL import ExifTags, Image, UnidentifiedImageError

from ..camera import Intrinsics
from ..errors import InputError
from ..fileio import atomic_folder
from ..flight import TelemetryRow
from .common import (
    PHOTO_SUFFIXES,
    FrameWriter,
    ImportSummary,
    TelemetryError,
    camera_attitude,
    finish,
    image_folder,
    note_missing_gps,
    parse_number,
    progress_bar,
    scaled_camera,
)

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
            values[key] = parse_number(found.group(1), f"XMP drone-dji:{key}", where)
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
    src_dir = image_folder(src_dir)
    files = sorted(p for p in src_dir.iterdir() if p.suffix.lower() in PHOTO_SUFFIXES)
    warnings: list[str] = []
    photos = []
    for path in progress_bar(files, progress, "reading photos"):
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
    note_missing_gps(rows, warnings, "photos")
    if any(p.rel_alt_m is None for p in photos):
        warnings.append("some photos have no DJI RelativeAltitude: alt_m left empty")

    with atomic_folder(out, overwrite) as root:
        writer = FrameWriter(root, max_width)
        for frame, photo in enumerate(progress_bar(photos, progress, "writing frames")):
            writer.write_file(frame, photo.path, photo.width, photo.height)
        out_camera = scaled_camera(camera, *writer.size(camera.width, camera.height))
        frames = [{"frame": i, "file": p.path.name, "taken": p.taken.isoformat() if p.taken else None}
                  for i, p in enumerate(photos)]
        return finish(root, out, out_camera, fps, f"photos:{src_dir}", notes, rows, frames, warnings, started)
