"""Drone photos → flight folder: EXIF GPS, capture time and lens (Pillow), a vendor's XMP
height and DJI's XMP attitude (searched as text in the JPEG bytes).

Any geotagged camera works: where the XMP has no height above ground (senseFly, a plain
camera) it comes from EXIF GPSAltitude less a ground or take-off elevation the user gives,
and where no attitude is recorded the heading comes from the GPS track (camera nadir).
"""

from __future__ import annotations

import io
import math
import re
import time
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path

import numpy as np
from PIL import ExifTags, Image, UnidentifiedImageError

from ..camera import Intrinsics
from ..errors import InputError
from ..fileio import atomic_folder
from ..flight import TelemetryRow, jpeg_problem
from ..geo import angle_between_deg, bearing_deg, ground_distance_m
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


# XMP tags holding the height above ground (or above take-off), first found wins: DJI's, then the
# Pix4D camera namespace that Parrot (Anafi, Sequoia) and Sentera write. senseFly and plain cameras
# write none: their height is EXIF GPSAltitude less --ground-alt-m or --takeoff-alt-m.
HEIGHT_TAGS = {
    "drone-dji:RelativeAltitude": "the DJI XMP RelativeAltitude, height above take-off",
    "Camera:AboveGroundAltitude": "the XMP Camera:AboveGroundAltitude (Pix4D camera tags: Parrot, Sentera), "
                                  "the height the camera logged above the take-off point",
}
MIN_TRACK_STEP_M = 1.0  # photos closer than this give no bearing (a hover): they take their neighbour's
TURN_DEG = 45.0  # in- and outgoing track this far apart: the photo sits at a turn


@dataclass(frozen=True)
class Photo:
    """What one drone photo says about itself (EXIF and XMP): `rel_alt_m` is the height of the
    first `HEIGHT_TAGS` tag found (`rel_alt_tag`), `gps_alt_m` EXIF GPSAltitude."""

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
    rel_alt_tag: str = ""
    gps_alt_m: float | None = None


@dataclass(frozen=True)
class HeightReference:
    """Where alt_m comes from for photos without an XMP height: EXIF GPSAltitude less this elevation."""

    option: str
    elevation_m: float
    note: str


_GPS_LAT_REF, _GPS_LAT, _GPS_LON_REF, _GPS_LON, _GPS_ALT_REF, _GPS_ALT = 1, 2, 3, 4, 5, 6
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


def xmp_values(data: bytes, names: Sequence[str], where: str) -> dict[str, float]:
    """Numbers of the XMP properties `names` (`prefix:Key`, e.g. `drone-dji:RelativeAltitude`) in
    raw JPEG bytes, as attributes or elements.

    Only the XMP packet is searched, as text: nothing in the file is parsed as XML or executed.
    """
    match = _XMP_PACKET.search(data)
    if match is None:
        return {}
    packet = match.group().decode("utf-8", "replace")
    values = {}
    for name in names:
        tag = re.escape(name)
        found = (re.search(rf'{tag}\s*=\s*["\']([^"\']*)["\']', packet)
                 or re.search(rf"<{tag}>([^<]*)</{tag}>", packet))
        if found:
            values[name] = parse_number(found.group(1), f"XMP {name}", where)
    return values


_DJI_ANGLES = tuple(f"drone-dji:{part}{axis}Degree" for part in ("Flight", "Gimbal")
                    for axis in ("Yaw", "Pitch", "Roll"))


def _gps_altitude(gps: dict, where: str) -> float | None:
    """EXIF GPSAltitude in metres, negative below the datum (GPSAltitudeRef 1)."""
    if _GPS_ALT not in gps:
        return None
    try:
        altitude = float(gps[_GPS_ALT])
    except (TypeError, ValueError, ZeroDivisionError):
        raise TelemetryError(f"{where}: EXIF GPSAltitude {gps[_GPS_ALT]!r} is not a number") from None
    if not math.isfinite(altitude):
        return None
    return -altitude if gps.get(_GPS_ALT_REF) in (1, b"\x01") else altitude


def read_photo(path: Path) -> Photo:
    """EXIF (Pillow) and DJI XMP of one photo; raises InputError if it is not an image or is cut short."""
    data = path.read_bytes()
    problem = jpeg_problem(io.BytesIO(data)) if data[:2] == b"\xff\xd8" else None
    if problem:
        raise InputError(f"{path}: {problem}")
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
    xmp = xmp_values(data, (*HEIGHT_TAGS, *_DJI_ANGLES), str(path))
    height_tag = next((tag for tag in HEIGHT_TAGS if tag in xmp), "")
    focal = sub.get(ExifTags.Base.FocalLength)
    focal35 = sub.get(ExifTags.Base.FocalLengthIn35mmFilm)
    flight_ypr, gimbal_ypr = (tuple(xmp.get(f"drone-dji:{part}{axis}Degree") for axis in ("Yaw", "Pitch", "Roll"))
                              for part in ("Flight", "Gimbal"))
    return Photo(
        path, width, height, taken, lat, lon, xmp.get(height_tag),
        _exif_text(exif.get(ExifTags.Base.Make)), _exif_text(exif.get(ExifTags.Base.Model)),
        float(focal) if focal else None, float(focal35) if focal35 else None,
        flight_ypr, gimbal_ypr, height_tag, _gps_altitude(gps, str(path)),  # type: ignore[arg-type]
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


def height_reference(ground_alt_m: float | None = None, takeoff_alt_m: float | None = None) -> HeightReference | None:
    """The elevation EXIF GPSAltitude is measured from, for photos without an XMP height (at most one given)."""
    if ground_alt_m is not None and takeoff_alt_m is not None:
        raise InputError("--ground-alt-m and --takeoff-alt-m: give one, the ground's elevation or the take-off point's")
    if ground_alt_m is not None:
        return HeightReference("--ground-alt-m", ground_alt_m,
                               f"EXIF GPSAltitude less the ground elevation {ground_alt_m:g} m given (--ground-alt-m)")
    if takeoff_alt_m is not None:
        return HeightReference("--takeoff-alt-m", takeoff_alt_m, f"EXIF GPSAltitude less the take-off altitude "
                               f"{takeoff_alt_m:g} m given (--takeoff-alt-m), height above take-off")
    return None


def photo_height(photo: Photo, reference: HeightReference | None) -> tuple[float | None, str]:
    """alt_m of one photo and where it came from: its XMP height, else GPSAltitude less `reference`."""
    if photo.rel_alt_m is not None:
        return photo.rel_alt_m, HEIGHT_TAGS[photo.rel_alt_tag]
    if reference is not None and photo.gps_alt_m is not None:
        return photo.gps_alt_m - reference.elevation_m, reference.note
    return None, ""


def _heights(photos: Sequence[Photo], reference: HeightReference | None, src_dir: Path,
             notes: list[str], warnings: list[str]) -> list[float | None]:
    """Every photo's alt_m, its sources written into the notes; refused when no photo has one,
    since nothing downstream works without a height."""
    found = [photo_height(p, reference) for p in photos]
    if all(h is None for h, _ in found):
        if reference is None:
            raise InputError(f"{src_dir}: the photos record no height above ground (no XMP "
                             f"{' or '.join(HEIGHT_TAGS)}); pass --ground-alt-m M (the ground's elevation) or "
                             "--takeoff-alt-m M (the take-off point's), in the datum of their EXIF GPSAltitude")
        raise InputError(f"{src_dir}: {reference.option} needs EXIF GPSAltitude, which the photos lack, and they "
                         f"record no XMP height ({' or '.join(HEIGHT_TAGS)})")
    if reference is not None:
        from_reference = [h for h, how in found if how == reference.note]
        if not from_reference:
            warnings.append(f"{reference.option} not used: every photo with a height has it in its XMP")
        elif (median := float(np.median(from_reference))) <= 0.0:
            raise InputError(f"{src_dir}: EXIF GPSAltitude less {reference.option} {reference.elevation_m:g} m puts "
                             f"the camera {median:.1f} m above the ground (median); give the elevation in the datum "
                             "of GPSAltitude")
    sources = Counter(how for h, how in found if h is not None)
    missing = len(found) - sum(sources.values())
    if len(sources) == 1 and not missing:
        notes.append(f"alt_m is {next(iter(sources))}: our stand-in for height above ground.")
    else:
        notes.append("alt_m is " + "; ".join(f"{how} in {n} of {len(photos)} photos" for how, n in sources.items())
                     + ": our stand-in for height above ground.")
    if missing:
        warnings.append(f"{missing} of {len(photos)} photos have no height (no XMP height, and no EXIF GPSAltitude "
                        "with --ground-alt-m or --takeoff-alt-m): alt_m left empty")
    return [h for h, _ in found]


def _turn_deg(a: float | None, b: float | None) -> float:
    """How far heading b turns from a (180 where either is unknown)."""
    return 180.0 if a is None or b is None else angle_between_deg(b, a)


def track_headings(positions: Sequence[tuple[float, float] | None]) -> list[float | None]:
    """A heading per photo from the GPS track (lat, lon per photo in capture order; None: no fix).

    The bearing from the previous photo to the next, the first and last photo from their one
    neighbour. At a turn (in- and outgoing track over `TURN_DEG` apart, as at the end of a
    survey line) the side that goes on straight, so a line's last photo keeps the line's
    heading. A photo within `MIN_TRACK_STEP_M` of its neighbours (a hover) takes the heading
    of the nearest photo that has one.
    """
    fixes = [i for i, p in enumerate(positions) if p is not None]
    pts = [positions[i] for i in fixes]

    def step(a: int, b: int) -> float | None:
        if not (0 <= a < len(pts) and 0 <= b < len(pts)):
            return None
        (lat_a, lon_a), (lat_b, lon_b) = pts[a], pts[b]  # type: ignore[misc]
        if ground_distance_m(lat_a, lon_a, lat_b, lon_b) < MIN_TRACK_STEP_M:
            return None
        return float(bearing_deg(lat_a, lon_a, lat_b, lon_b))

    own: list[float | None] = []
    for k in range(len(pts)):
        incoming, outgoing = step(k - 1, k), step(k, k + 1)
        if incoming is None or outgoing is None:
            own.append(incoming if outgoing is None else outgoing)
        elif _turn_deg(incoming, outgoing) <= TURN_DEG:
            own.append(step(k - 1, k + 1))
        else:
            straight_in = _turn_deg(step(k - 2, k - 1), incoming) <= _turn_deg(outgoing, step(k + 1, k + 2))
            own.append(incoming if straight_in else outgoing)
    known = [k for k, h in enumerate(own) if h is not None]
    headings: list[float | None] = [None] * len(positions)
    for k, i in enumerate(fixes):
        nearest = min(known, key=lambda j: (abs(j - k), j), default=None)
        headings[i] = None if nearest is None else own[nearest]
    return headings


def _attitudes(photos: Sequence[Photo], notes: list[str],
               warnings: list[str]) -> list[tuple[float | None, float | None, float | None]]:
    """(heading, roll, pitch) per photo: the DJI gimbal, else the flight yaw, else the GPS track
    (`track_headings`), the camera nadir where no gimbal is recorded; the notes say which."""
    track = track_headings([(p.lat, p.lon) if p.lat is not None and p.lon is not None else None for p in photos])
    out, by_yaw, by_track = [], 0, 0
    for photo, track_heading in zip(photos, track):
        heading, roll, pitch, has_gimbal = photo_attitude(photo)
        if heading is None and track_heading is not None:
            heading, roll, pitch = track_heading, 0.0, 0.0
            by_track += 1
        elif heading is not None and not has_gimbal:
            by_yaw += 1
        out.append((heading, roll, pitch))
    if by_yaw:
        notes.append(f"Camera attitude is not recorded in {by_yaw} photos (DJI gimbal angles all 0.00 or absent): "
                     "assumed nadir (pitch/roll 0) with heading = FlightYawDegree; "
                     "kr-map --georef telemetry self-calibrates it.")
        warnings.append(f"camera attitude not recorded in {by_yaw} of {len(photos)} photos (gimbal angles all 0.00 or "
                        "absent): assumed nadir, heading = flight yaw")
    if by_track:
        notes.append(f"No camera attitude or flight yaw is recorded in {by_track} photos: heading from the GPS track "
                     "(bearing from the previous to the next photo in capture order, the straight side at a turn, "
                     f"a neighbour's within {MIN_TRACK_STEP_M:g} m), assumed nadir (pitch/roll 0); "
                     "kr-map --georef telemetry self-calibrates it.")
        warnings.append(f"no camera attitude recorded in {by_track} of {len(photos)} photos: heading from the GPS "
                        "track, assumed nadir")
    headless = sum(h is None for h, _, _ in out)
    if headless:
        warnings.append(f"{headless} of {len(photos)} photos have no heading (no attitude recorded and no GPS track "
                        f"of steps over {MIN_TRACK_STEP_M:g} m): heading_deg left empty")
    return out


def import_photos(src_dir: str | Path, out: str | Path, *, max_width: int | None = None, fx: float | None = None,
                  sensor_width_mm: float | None = None, ground_alt_m: float | None = None,
                  takeoff_alt_m: float | None = None, overwrite: bool = False, progress: bool = False) -> ImportSummary:
    """A folder of drone photos (EXIF GPS/time/lens, XMP height, DJI XMP attitude) → flight folder.

    Without an XMP height, alt_m is EXIF GPSAltitude less `ground_alt_m` (the ground's
    elevation) or `takeoff_alt_m` (the take-off point's), in GPSAltitude's datum. For the car
    detector (~0.1 m/px) at ~110 m, 4000 px wide DJI Mini 2 photos (4 cm/px) want
    `max_width=1600`; fx, fy and the principal point are scaled with the frames.
    """
    started = time.perf_counter()
    src_dir, out = Path(src_dir), Path(out)
    src_dir = image_folder(src_dir)
    reference = height_reference(ground_alt_m, takeoff_alt_m)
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
    notes = [f"{len(photos)} photos from {first.make} {first.model} in {src_dir}.",
             f"fx from the {fx_how}, principal point at the centre, no distortion model."]
    heights = _heights(photos, reference, src_dir, notes, warnings)
    attitudes = _attitudes(photos, notes, warnings)
    rows = [TelemetryRow(frame, t, photo.lat, photo.lon, height, *attitude)
            for frame, (photo, t, height, attitude) in enumerate(zip(photos, times, heights, attitudes))]
    note_missing_gps(rows, warnings, "photos")

    with atomic_folder(out, overwrite) as root:
        writer = FrameWriter(root, max_width)
        for frame, photo in enumerate(progress_bar(photos, progress, "writing frames")):
            writer.write_file(frame, photo.path, photo.width, photo.height)
        out_camera = scaled_camera(camera, *writer.size(camera.width, camera.height))
        frames = [{"frame": i, "file": p.path.name, "taken": p.taken.isoformat() if p.taken else None}
                  for i, p in enumerate(photos)]
        return finish(root, out, out_camera, fps, f"photos:{src_dir}", notes, rows, frames, warnings, started)
