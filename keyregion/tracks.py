"""The estimated track: one `TrackPoint` per frame, and the files and figures made from it.

Track CSV (the contract): frame,time_s,lat,lon,alt_m,heading_deg,status,matches,inliers,error_m
followed by this project's own columns sigma_m,ve_mps,vn_mps. `status` is `lock` (a visual fix
this frame), `coast` (the filter's prediction since the last lock) or `nofix` (no position).
"""

from __future__ import annotations

import csv
import math
import xml.etree.ElementTree as ET
from collections.abc import Sequence
from dataclasses import dataclass, replace
from datetime import datetime, timedelta, timezone
from pathlib import Path

import numpy as np

from .errors import InputError
from .fileio import atomic_open, read_csv_rows, write_json
from .flight import TruthRow
from .geo import ground_distance_m

STATUSES = ("lock", "coast", "nofix")
SOURCES = ("key-region", "keypoints", "odometry")
TRACK_COLUMNS = ("frame", "time_s", "lat", "lon", "alt_m", "heading_deg", "status", "matches", "inliers", "error_m",
                 "sigma_m", "ve_mps", "vn_mps", "sources", "reason")


@dataclass(frozen=True)
class TrackPoint:
    """The filtered estimate at one frame. Position fields are None with `nofix`.

    `sigma_m` is the 1-sigma horizontal position uncertainty from the filter covariance;
    `ve_mps`/`vn_mps` the estimated velocity east/north; `error_m` is filled only against truth.
    `speed_sigma_mps` is the 1-sigma per axis of that velocity (the autopilot's GPS speed
    accuracy); it is not a track CSV column, so a track read back from CSV has None.
    `sources` names what the filter took in at this frame, '+'-joined: `key-region`,
    `keypoints` (an accepted fix of that kind) and `odometry` (the motion since the last frame).
    `reason` says why a frame took no fix in: the localizer's (too few matches, a gate's check)
    or the filter's (a fix too far from its prediction); empty where a fix was accepted.
    """

    frame: int
    time_s: float
    status: str
    lat: float | None = None
    lon: float | None = None
    alt_m: float | None = None
    heading_deg: float | None = None
    matches: int = 0
    inliers: int = 0
    error_m: float | None = None
    sigma_m: float | None = None
    ve_mps: float | None = None
    vn_mps: float | None = None
    speed_sigma_mps: float | None = None
    sources: str = ""
    reason: str = ""

    def __post_init__(self) -> None:
        if self.status not in STATUSES:
            raise ValueError(f"status {self.status!r} is not one of {', '.join(STATUSES)}")

    @property
    def has_position(self) -> bool:
        return self.lat is not None and self.lon is not None


_INT_COLUMNS = ("frame", "matches", "inliers")
_DECIMALS = {"time_s": 6, "lat": 8, "lon": 8, "alt_m": 3, "heading_deg": 3, "error_m": 3, "sigma_m": 3,
             "ve_mps": 3, "vn_mps": 3}
_REQUIRED = ("frame", "time_s", "status")
_GPX_NS = "http://www.topografix.com/GPX/1/1"
KR_GPX_NS = "urn:keyregion:gpx:1"
"""Namespace of the per-point `<kr:...>` extension elements in GPX tracks."""
_EPOCH = datetime(1970, 1, 1, tzinfo=timezone.utc)


def _cell(point: TrackPoint, column: str) -> str:
    value = getattr(point, column)
    if value is None:
        return ""
    if column in ("status", "sources", "reason"):
        return value
    if column in _INT_COLUMNS:
        return str(int(value))
    return f"{value:.{_DECIMALS[column]}f}"


def write_track_csv(path: str | Path, points: Sequence[TrackPoint]) -> Path:
    """The track CSV (TRACK_COLUMNS), atomically; lat/lon to 8 decimals (~1 mm), metres to 3."""
    with atomic_open(path, "w", newline="", encoding="utf-8") as fh:
        writer = csv.writer(fh, lineterminator="\n")
        writer.writerow(TRACK_COLUMNS)
        for point in points:
            writer.writerow([_cell(point, c) for c in TRACK_COLUMNS])
    return Path(path)


def _parse(path: Path, line: int, column: str, text: str) -> int | float | str | None:
    text = text.strip()
    if column == "status":
        if text not in STATUSES:
            raise InputError(f"{path}:{line}: status {text!r} is not one of {', '.join(STATUSES)}")
        return text
    if column == "reason":
        return text
    if column == "sources":
        if text and not set(text.split("+")) <= set(SOURCES):
            raise InputError(f"{path}:{line}: sources {text!r} is not a '+'-list of {', '.join(SOURCES)}")
        return text
    if not text:
        if column in _REQUIRED:
            raise InputError(f"{path}:{line}: empty '{column}'")
        return 0 if column in _INT_COLUMNS else None
    try:
        value = int(text) if column in _INT_COLUMNS else float(text)
    except ValueError:
        kind = "an integer" if column in _INT_COLUMNS else "a number"
        raise InputError(f"{path}:{line}: '{column}' is not {kind}: {text!r}") from None
    if isinstance(value, float) and not math.isfinite(value):
        raise InputError(f"{path}:{line}: '{column}' is not finite: {text!r}")
    return value


def read_track_csv(path: str | Path) -> list[TrackPoint]:
    """A track CSV back as points. Only frame,time_s,status are required; other columns default."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: track CSV not found")
    points = []
    for line, row in read_csv_rows(path, _REQUIRED, TRACK_COLUMNS):
        values = {c: _parse(path, line, c, row[c]) for c in TRACK_COLUMNS if c in row}
        if (values.get("lat") is None) != (values.get("lon") is None):
            raise InputError(f"{path}:{line}: lat and lon must both be given or both be empty")
        if values["status"] == "nofix" and values.get("lat") is not None:
            raise InputError(f"{path}:{line}: a nofix row has no position; empty lat/lon or fix the status")
        points.append(TrackPoint(**values))
    return points


def _positioned(points: Sequence[TrackPoint]) -> list[TrackPoint]:
    return [p for p in points if p.has_position]


def write_geojson(path: str | Path, points: Sequence[TrackPoint]) -> Path:
    """GeoJSON (RFC 7946, [lon, lat]): the lock/coast track as one LineString, then one Point per
    positioned frame carrying its record. Height above ground is a property, not a coordinate,
    because GeoJSON altitude means height above the ellipsoid. The LineString is left out when
    fewer than two frames have a position (RFC 7946 needs two)."""
    positioned = _positioned(points)
    features = []
    if len(positioned) >= 2:
        features.append({
            "type": "Feature",
            "geometry": {"type": "LineString",
                         "coordinates": [[round(p.lon, 8), round(p.lat, 8)] for p in positioned]},
            "properties": {"name": "keyregion track", "frames": len(points), "positioned_frames": len(positioned)},
        })
    for p in positioned:
        props = {c: getattr(p, c) for c in TRACK_COLUMNS if c not in ("lat", "lon")}
        features.append({"type": "Feature",
                         "geometry": {"type": "Point", "coordinates": [round(p.lon, 8), round(p.lat, 8)]},
                         "properties": props})
    return write_json(path, {"type": "FeatureCollection", "features": features})


def _utc(start: datetime | None) -> datetime:
    if start is None:
        return _EPOCH
    return start.replace(tzinfo=timezone.utc) if start.tzinfo is None else start.astimezone(timezone.utc)


def write_gpx(path: str | Path, points: Sequence[TrackPoint], start: datetime | None = None,
              name: str = "keyregion track") -> Path:
    """GPX 1.1: one trk, a new trkseg after every nofix gap (GPX's way to say "position lost").

    `<time>` is `start` + time_s in UTC (a naive `start` is taken as UTC); without `start` it is
    time_s after 1970-01-01T00:00:00Z, so times keep their spacing but not their date.
    `<ele>` is alt_m, the height above ground (not above sea level). Each trkpt carries
    `<extensions>` with kr:frame, kr:status and, when known, kr:sigma_m and kr:heading_deg
    (namespace KR_GPX_NS).
    """
    ET.register_namespace("", _GPX_NS)
    ET.register_namespace("kr", KR_GPX_NS)
    g, kr = f"{{{_GPX_NS}}}", f"{{{KR_GPX_NS}}}"
    origin = _utc(start)
    root = ET.Element(f"{g}gpx", {"version": "1.1", "creator": "keyregion"})
    trk = ET.SubElement(root, f"{g}trk")
    ET.SubElement(trk, f"{g}name").text = name
    segment = None
    for p in points:
        if not p.has_position:
            segment = None
            continue
        if segment is None:
            segment = ET.SubElement(trk, f"{g}trkseg")
        pt = ET.SubElement(segment, f"{g}trkpt", {"lat": f"{p.lat:.8f}", "lon": f"{p.lon:.8f}"})
        if p.alt_m is not None:
            ET.SubElement(pt, f"{g}ele").text = f"{p.alt_m:.3f}"
        when = origin + timedelta(seconds=p.time_s)
        ET.SubElement(pt, f"{g}time").text = when.isoformat(timespec="milliseconds").replace("+00:00", "Z")
        ext = ET.SubElement(pt, f"{g}extensions")
        ET.SubElement(ext, f"{kr}frame").text = str(p.frame)
        ET.SubElement(ext, f"{kr}status").text = p.status
        for column in ("sigma_m", "heading_deg"):
            if getattr(p, column) is not None:
                ET.SubElement(ext, f"{kr}{column}").text = f"{getattr(p, column):.3f}"
    ET.indent(root)
    with atomic_open(path, "wb") as fh:
        ET.ElementTree(root).write(fh, encoding="utf-8", xml_declaration=True)
    return Path(path)


def with_errors(points: Sequence[TrackPoint], truth_rows: Sequence[TruthRow]) -> list[TrackPoint]:
    """The points with error_m = geodesic ground distance to the truth of the same frame
    (None where the point has no position or that frame has no truth)."""
    truth = {row.frame: row for row in truth_rows}
    out = []
    for p in points:
        row = truth.get(p.frame)
        error = None
        if p.has_position and row is not None:
            error = float(ground_distance_m(p.lat, p.lon, row.lat, row.lon))
        out.append(replace(p, error_m=error))
    return out


WRONG_LOCK_M = 10.0
"""A locked frame this far from the truth is a wrong lock: counted apart, never averaged away."""


def track_summary(points: Sequence[TrackPoint]) -> dict[str, int | float]:
    """Counts per status and lock_rate (locked / frames, 0.0 for an empty track); with errors,
    their mean, median, RMSE, max and 95th percentile over the frames that have one, and the
    wrong locks (locked frames over `WRONG_LOCK_M` off)."""
    frames = len(points)
    counts = {s: sum(p.status == s for p in points) for s in STATUSES}
    summary: dict[str, int | float] = {
        "frames": frames,
        "locked_frames": counts["lock"],
        "lock_rate": counts["lock"] / frames if frames else 0.0,
        "coast_frames": counts["coast"],
        "nofix_frames": counts["nofix"],
    }
    errors = np.array([p.error_m for p in points if p.has_position and p.error_m is not None], float)
    if errors.size:
        summary.update(
            error_frames=int(errors.size),
            mean_error_m=float(errors.mean()),
            median_error_m=float(np.median(errors)),
            rmse_m=float(np.sqrt(np.mean(errors**2))),
            max_error_m=float(errors.max()),
            p95_error_m=float(np.percentile(errors, 95)),
            wrong_locks=sum(p.status == "lock" and p.error_m is not None and p.error_m > WRONG_LOCK_M
                            for p in points),
        )
    return summary
