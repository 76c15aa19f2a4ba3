"""kr-mosaic: a georeferenced orthomosaic GeoTIFF from a mapping flight's georeferenced frames.

Many users have no usable satellite map of their site, or one from another season; their own
mapping flight is the best reference map they will get. Each frame is placed on the ground by
kr-map's georeferencing (`georeference.py`: keypoints against a map, or self-calibrated
telemetry), then warped frame by frame into one output grid in the flight's UTM zone, so
memory is the output array plus one frame. Where frames overlap, the frame that sees the
ground point nearest its own image centre wins: that is its most nadir view (least relief
displacement, least lens fall-off), and the seams fall halfway between frame centres.
The result is a plain RGB GeoTIFF in a metric CRS, which `ReferenceMap.open` (and so
`kr-locate --map`) reads as is.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import pyproj
from affine import Affine
from pyproj.aoi import AreaOfInterest
from pyproj.database import query_utm_crs_info

from .errors import InputError
from .flight import Flight, TelemetryRow
from .geo import LocalFrame, _affine_apply, write_geotiff
from .georeference import FrameGeoref, Georeferencer
from .progress import bar as progress_bar

MAX_MOSAIC_PIXELS = 2**28     # 268 Mpx: 0.8 GB of RGB plus 1 GB of blending weights; a coarser GSD beyond that
FOOTPRINT_LIMIT = 4.0         # a frame over 4× the median footprint is a near-horizon view or a wrong registration


@dataclass(frozen=True)
class MosaicConfig:
    """`gsd_m`: metres per output pixel (None: the frames' median ground resolution, so nothing
    is thrown away or invented). `max_pixels` bounds memory: a bigger mosaic is refused before
    any pixel is warped. `jpeg_quality`: the GeoTIFF's YCbCr JPEG (None: lossless DEFLATE)."""

    gsd_m: float | None = None
    max_pixels: int = MAX_MOSAIC_PIXELS
    jpeg_quality: int | None = 90

    def __post_init__(self) -> None:
        if self.gsd_m is not None and not (math.isfinite(self.gsd_m) and self.gsd_m > 0):
            raise InputError(f"--gsd {self.gsd_m}: the ground resolution must be a positive number of metres")


@dataclass(frozen=True)
class Placement:
    """One frame's place on the ground: its georeference and its footprint (4 corners, local metres)."""

    georef: FrameGeoref
    footprint: np.ndarray | None    # None when the frame cannot be placed (see `reason`)
    reason: str = ""


@dataclass
class Mosaic:
    """The orthomosaic in memory: RGB pixels, their affine pixel → `crs` transform, and what went in."""

    image: np.ndarray
    transform: Affine
    crs: pyproj.CRS
    gsd_m: float
    frames: int
    placed: list[int]
    skipped: dict[int, str] = field(default_factory=dict)
    covered: float = 0.0     # share of output pixels some frame filled

    def write(self, path: str | Path, jpeg_quality: int | None = 90) -> Path:
        """The GeoTIFF, written atomically (a reader never sees half a map)."""
        return write_geotiff(path, self.image, self.transform, self.crs, jpeg_quality=jpeg_quality)

    def preview(self, max_side: int = 2000) -> np.ndarray:
        """The mosaic downscaled so that its longer side is at most `max_side` px (for a PNG)."""
        h, w = self.image.shape[:2]
        scale = min(1.0, max_side / max(h, w))
        if scale == 1.0:
            return self.image
        size = (max(1, round(w * scale)), max(1, round(h * scale)))
        return cv2.resize(self.image, size, interpolation=cv2.INTER_AREA)

    def summary(self) -> dict:
        h, w = self.image.shape[:2]
        return {"frames": self.frames, "placed_frames": len(self.placed), "skipped_frames": len(self.skipped),
                "width": w, "height": h, "gsd_m": round(self.gsd_m, 4), "crs": self.crs.to_string(),
                "coverage": round(self.covered, 4),
                **({"skipped": {str(k): v for k, v in self.skipped.items()}} if self.skipped else {})}


def utm_crs(lat: float, lon: float) -> pyproj.CRS:
    """The WGS-84 UTM zone CRS (EPSG:326zz / 327zz) at a point: a metric CRS every GIS knows."""
    found = query_utm_crs_info(datum_name="WGS 84", area_of_interest=AreaOfInterest(lon, lat, lon, lat))
    if not found:
        raise InputError(f"({lat:.5f}, {lon:.5f}) lies in no UTM zone (polar flights need another CRS)")
    return pyproj.CRS.from_epsg(found[0].code)


def frame_footprint(georef: FrameGeoref, width: int, height: int) -> np.ndarray | None:
    """The ground quadrilateral (4, 2) of a whole frame, or None where part of it lies at or beyond
    the horizon (the homography's vanishing line crosses the frame: no finite footprint)."""
    corners = np.array([[0, 0], [width, 0], [width, height], [0, height]], float)
    w = np.column_stack([corners, np.ones(4)]) @ georef.image_to_ground[2]
    if np.any(w * np.sign(w.mean()) <= 1e-9 * np.abs(georef.image_to_ground).max()):
        return None
    return georef.project(corners)


def _area(quad: np.ndarray) -> float:
    x, y = quad[:, 0], quad[:, 1]
    return 0.5 * abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))


def place_frames(georefs: Iterable[FrameGeoref], width: int, height: int) -> list[Placement]:
    """Each frame's footprint, with the ones that cannot be placed marked and why: not georeferenced,
    seeing the horizon, or far bigger than the flight's median footprint (a wrong registration
    or a near-horizon pose would smear one frame over the whole map)."""
    placements = []
    for g in georefs:
        if not g.ok:
            placements.append(Placement(g, None, g.reason or "not georeferenced"))
            continue
        quad = frame_footprint(g, width, height)
        placements.append(Placement(g, quad, "" if quad is not None else "its view reaches the horizon"))
    areas = [_area(p.footprint) for p in placements if p.footprint is not None]
    if not areas:
        return placements
    limit = FOOTPRINT_LIMIT * float(np.median(areas))
    return [Placement(p.georef, None, f"footprint {_area(p.footprint):.0f} m² is over {FOOTPRINT_LIMIT:g}× the "
                      f"median ({limit / FOOTPRINT_LIMIT:.0f} m²)")
            if p.footprint is not None and _area(p.footprint) > limit else p for p in placements]


def median_gsd_m(placements: Sequence[Placement], width: int, height: int) -> float:
    """The frames' median ground metres per pixel at their image centres."""
    return float(np.median([p.georef.gsd_m((width / 2, height / 2)) for p in placements if p.footprint is not None]))


@dataclass(frozen=True)
class Grid:
    """The output raster: `transform` maps (col, row) → (x, y) in `crs`; pixels are `gsd_m` squares."""

    transform: Affine
    width: int
    height: int
    crs: pyproj.CRS
    gsd_m: float


def mosaic_grid(footprints: Sequence[np.ndarray], frame: LocalFrame, gsd_m: float,
                max_pixels: int = MAX_MOSAIC_PIXELS) -> Grid:
    """The north-up grid in the UTM zone of the flight that covers every footprint, its edges on
    multiples of `gsd_m`; a grid of more than `max_pixels` is refused before anything is allocated."""
    corners = np.vstack(footprints)
    lat, lon = frame.to_latlon(corners[:, 0], corners[:, 1])
    crs = utm_crs(float(np.mean(lat)), float(np.mean(lon)))
    x, y = pyproj.Transformer.from_crs("EPSG:4326", crs, always_xy=True).transform(lon, lat)
    x0, y1 = math.floor(np.min(x) / gsd_m) * gsd_m, math.ceil(np.max(y) / gsd_m) * gsd_m
    width = math.ceil((np.max(x) - x0) / gsd_m)
    height = math.ceil((y1 - np.min(y)) / gsd_m)
    if width * height > max_pixels:
        coarser = gsd_m * math.sqrt(width * height / max_pixels)
        raise InputError(f"the mosaic would be {width}×{height} px at {gsd_m:g} m/px ({width * height / 1e6:.0f} Mpx, "
                         f"more than the {max_pixels / 1e6:.0f} Mpx limit); pass a coarser --gsd (≥ {coarser:.3g}) "
                         "or fewer frames")
    return Grid(Affine(gsd_m, 0.0, x0, 0.0, -gsd_m, y1), width, height, crs, gsd_m)


def window_to_ground(grid: Grid, frame: LocalFrame, col0: int, row0: int, cols: int, rows: int) -> np.ndarray:
    """The affine 3×3 map from a window's pixel indices (pixel centres) to local (east, north) metres,
    fitted over the window: exact to millimetres over a frame's footprint (UTM and the local
    transverse Mercator differ by a rotation and a scale of 1e-4 that barely varies there)."""
    c, r = np.meshgrid(np.linspace(0, cols, 3), np.linspace(0, rows, 3))
    c, r = c.ravel(), r.ravel()
    x, y = _affine_apply(grid.transform, col0 + c + 0.5, row0 + r + 0.5)
    lon, lat = pyproj.Transformer.from_crs(grid.crs, "EPSG:4326", always_xy=True).transform(x, y)
    e, n = frame.to_enu(lat, lon)
    design = np.column_stack([c, r, np.ones(len(c))])
    coef, *_ = np.linalg.lstsq(design, np.column_stack([e, n]), rcond=None)
    return np.vstack([coef.T, [0.0, 0.0, 1.0]])


def _window(grid: Grid, frame: LocalFrame, footprint: np.ndarray) -> tuple[int, int, int, int] | None:
    """The output pixels (col0, row0, cols, rows) a footprint covers, clipped to the grid."""
    lat, lon = frame.to_latlon(footprint[:, 0], footprint[:, 1])
    x, y = pyproj.Transformer.from_crs("EPSG:4326", grid.crs, always_xy=True).transform(lon, lat)
    col, row = _affine_apply(~grid.transform, np.asarray(x), np.asarray(y))
    c0, r0 = max(0, math.floor(np.min(col))), max(0, math.floor(np.min(row)))
    c1, r1 = min(grid.width, math.ceil(np.max(col))), min(grid.height, math.ceil(np.max(row)))
    return (c0, r0, c1 - c0, r1 - r0) if c1 > c0 and r1 > r0 else None


def warp_into(out: np.ndarray, best: np.ndarray, image: np.ndarray, georef: FrameGeoref, grid: Grid,
              frame: LocalFrame, footprint: np.ndarray) -> int:
    """Warp one frame into the mosaic where it sees the ground nearer its image centre than the frames
    before it (`best` holds that normalized distance per output pixel); returns the pixels it won."""
    win = _window(grid, frame, footprint)
    if win is None:
        return 0
    c0, r0, cols, rows = win
    to_frame = np.linalg.inv(georef.image_to_ground) @ window_to_ground(grid, frame, c0, r0, cols, rows)
    c, r = np.meshgrid(np.arange(cols, dtype=np.float64), np.arange(rows, dtype=np.float64))
    q = to_frame[:, 0, None, None] * c + to_frame[:, 1, None, None] * r + to_frame[:, 2, None, None]
    u, v = q[0] / q[2], q[1] / q[2]
    h, w = image.shape[:2]
    distance = ((u - w / 2) / w) ** 2 + ((v - h / 2) / h) ** 2
    inside = (u >= 0) & (u <= w - 1) & (v >= 0) & (v <= h - 1)
    region = best[r0:r0 + rows, c0:c0 + cols]
    wins = inside & (distance < region)
    if not wins.any():
        return 0
    warped = cv2.remap(image, u.astype(np.float32), v.astype(np.float32), cv2.INTER_LINEAR,
                       borderMode=cv2.BORDER_REPLICATE)
    out[r0:r0 + rows, c0:c0 + cols][wins] = warped[wins]
    region[wins] = distance[wins]
    return int(wins.sum())


def georeference_frames(flight: Flight, georef: Georeferencer, rows: Sequence[TelemetryRow] | None = None,
                        progress: bool = False) -> list[FrameGeoref]:
    """Every frame (or those of `rows`) georeferenced in flight order; the keypoint way reads each frame."""
    rows = list(flight.telemetry if rows is None else rows)
    needs_pixels = georef.method == "keypoints"
    return [georef(row, flight.read_frame(row.frame) if needs_pixels else None)
            for row in progress_bar(rows, desc="georeference", unit="frame", disable=not progress or not needs_pixels)]


def build_mosaic(flight: Flight, georefs: Sequence[FrameGeoref], frame: LocalFrame,
                 config: MosaicConfig = MosaicConfig(), progress: bool = False) -> Mosaic:
    """The orthomosaic of `flight`'s frames placed by `georefs` (in `frame`'s local metres): the grid
    first (refused if too big), then each frame read and warped in turn."""
    width, height = flight.camera.width, flight.camera.height
    placements = place_frames(georefs, width, height)
    skipped = {p.georef.frame: p.reason for p in placements if p.footprint is None}
    usable = [p for p in placements if p.footprint is not None]
    if not usable:
        reasons = "; ".join(sorted(set(skipped.values()))[:3]) or "the flight has no frames"
        raise InputError(f"{flight.root}: no frame could be placed on the ground ({reasons}); check the "
                         "telemetry (--georef telemetry) or the reference map (--georef keypoints)")
    gsd = config.gsd_m or median_gsd_m(usable, width, height)
    grid = mosaic_grid([p.footprint for p in usable], frame, gsd, config.max_pixels)
    out = np.zeros((grid.height, grid.width, 3), np.uint8)
    best = np.full((grid.height, grid.width), np.inf, np.float32)
    placed = []
    for p in progress_bar(usable, desc="mosaic", unit="frame", disable=not progress):
        if warp_into(out, best, flight.read_frame(p.georef.frame), p.georef, grid, frame, p.footprint):
            placed.append(p.georef.frame)
        else:
            skipped[p.georef.frame] = "every ground pixel it sees is seen nearer the centre of another frame"
    covered = float(np.isfinite(best).mean())
    return Mosaic(out, grid.transform, grid.crs, grid.gsd_m, len(georefs), placed, dict(sorted(skipped.items())),
                  covered)
