"""Geodesy for keyregion: local metric frames, WGS-84 distances, Web Mercator and map I/O.

Pixel convention used everywhere: (u, v) = (column, row), (0, 0) is the top-left corner of
the top-left pixel, so the centre of pixel (0, 0) is (0.5, 0.5). This is the convention of
rasterio affine transforms, so GeoTIFFs need no half-pixel shifts.
"""

from __future__ import annotations

import dataclasses
import math
import os
import warnings
from dataclasses import dataclass
from functools import cached_property, lru_cache
from numbers import Integral, Real
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import pyproj
import rasterio
from affine import Affine
from rasterio.crs import CRS as RasterioCRS  # noqa: N811
from rasterio.errors import NotGeoreferencedWarning, RasterioIOError
from rasterio.windows import Window

from .errors import InputError
from .fileio import atomic_path, read_json
from .flight import read_image

FloatOrArray = float | np.ndarray
Pair = tuple[FloatOrArray, FloatOrArray]
Arr = npt.ArrayLike
Size = float | None

EARTH_RADIUS_M = 6378137.0
"""Radius of the EPSG:3857 sphere."""
MAX_MERCATOR_LAT = math.degrees(math.atan(math.sinh(math.pi)))
"""Latitude (about 85.0511 deg) at which the square Web Mercator world ends."""
MAX_MAP_PIXELS = 2**36
"""Maps are read in tiles, so they may be large; a header claiming more is a broken or hostile file."""

_WGS84 = pyproj.CRS.from_epsg(4326)
_GEOD = pyproj.Geod(ellps="WGS84")


class MapError(InputError):
    """Map input that cannot be georeferenced; the message names the file and the fix."""


def _out(a: Any, b: Any, scalar: bool) -> Pair:
    """Return floats for scalar input and float arrays otherwise."""
    if scalar:
        return float(a), float(b)
    return np.asarray(a, dtype=float), np.asarray(b, dtype=float)


def _is_scalar(*values: Arr) -> bool:
    return all(np.ndim(x) == 0 for x in values)


@dataclass(frozen=True)
class LocalFrame:
    """East/north metric frame tangent at (lat0, lon0).

    A unit-scale transverse Mercator is conformal and its grid north is true north at the
    origin, so distances and headings measured in it need no correction within a few km.
    """

    lat0: float
    lon0: float

    def __post_init__(self) -> None:
        if not (-90.0 < self.lat0 < 90.0 and -180.0 <= self.lon0 <= 180.0):
            raise ValueError(f"LocalFrame origin ({self.lat0}, {self.lon0}) is not a valid lat/lon")

    @property
    def crs(self) -> pyproj.CRS:
        return _tangent(self.lat0, self.lon0)[0]

    def to_enu(self, lat: Arr, lon: Arr) -> Pair:
        e, n = _tangent(self.lat0, self.lon0)[1].transform(np.asarray(lon, float), np.asarray(lat, float))
        return _out(e, n, _is_scalar(lat, lon))

    def to_latlon(self, e: Arr, n: Arr) -> Pair:
        lon, lat = _tangent(self.lat0, self.lon0)[2].transform(np.asarray(e, float), np.asarray(n, float))
        return _out(lat, lon, _is_scalar(e, n))


@lru_cache(maxsize=64)
def _tangent(lat0: float, lon0: float) -> tuple[pyproj.CRS, pyproj.Transformer, pyproj.Transformer]:
    """A frame origin's CRS and its two transformers, made once per origin (13 ms each: a tile folder's
    every tile, and every dictionary load, builds frames at the same origin); pyproj's are thread-safe."""
    crs = pyproj.CRS.from_proj4(f"+proj=tmerc +lat_0={lat0!r} +lon_0={lon0!r} +k=1 +x_0=0 +y_0=0 "
                                "+datum=WGS84 +units=m +no_defs")
    return (crs, pyproj.Transformer.from_crs(_WGS84, crs, always_xy=True),
            pyproj.Transformer.from_crs(crs, _WGS84, always_xy=True))


def _geod_inv(lat1, lon1, lat2, lon2) -> tuple[np.ndarray, np.ndarray, bool]:
    scalar = _is_scalar(lat1, lon1, lat2, lon2)
    lat1, lon1, lat2, lon2 = np.broadcast_arrays(
        *(np.asarray(x, float) for x in (lat1, lon1, lat2, lon2))
    )
    az, _, dist = _GEOD.inv(lon1, lat1, lon2, lat2)
    return np.asarray(az), np.asarray(dist), scalar


def ground_distance_m(lat1: Arr, lon1: Arr, lat2: Arr, lon2: Arr) -> FloatOrArray:
    """Geodesic distance on the WGS-84 ellipsoid, in metres."""
    _, dist, scalar = _geod_inv(lat1, lon1, lat2, lon2)
    return float(dist) if scalar else dist


def bearing_deg(lat1: Arr, lon1: Arr, lat2: Arr, lon2: Arr) -> FloatOrArray:
    """Forward azimuth from point 1 to point 2, clockwise from true north in [0, 360)."""
    az, _, scalar = _geod_inv(lat1, lon1, lat2, lon2)
    az = np.mod(az, 360.0)
    return float(az) if scalar else az


def turn_deg(from_deg: float, to_deg: float) -> float:
    """The shorter turn from one heading or rotation to another, in degrees (-180..180, clockwise +)."""
    return (to_deg - from_deg + 180.0) % 360.0 - 180.0


def angle_between_deg(a_deg: float, b_deg: float) -> float:
    """How far apart two headings or rotations are, in degrees (0..180)."""
    return abs(turn_deg(b_deg, a_deg))


COMPASS_TURN_DEG = 10.0
"""A compass change worth believing between two frames: its noise is a few degrees a reading
(the simulator's 2°), so a smaller change is mostly noise, while a survey turns by 30–90°."""


def compass_turn(compass_before: float | None, compass_now: float | None) -> float:
    """How far the compass turned between two frames (signed degrees, clockwise), where that is a
    turn (`COMPASS_TURN_DEG`), else 0. The compass's bias (declination, the airframe's own field)
    is in both readings and cancels; its absolute value is not used."""
    if compass_before is None or compass_now is None:
        return 0.0
    change = turn_deg(compass_before, compass_now)
    return change if abs(change) >= COMPASS_TURN_DEG else 0.0


def turned(heading_deg: float | None, compass_before: float | None, compass_now: float | None) -> float | None:
    """A heading (or a registration's rotation) known at the last frame, turned by the compass's
    turn since (`compass_turn`): at a survey's turn, 1 s apart, the heading changes by up to 90°."""
    return None if heading_deg is None else (heading_deg + compass_turn(compass_before, compass_now)) % 360.0


def _world_px(zoom: int, tile_size: int) -> float:
    return float(tile_size) * 2.0**zoom


def mercator_pixel(lat: Arr, lon: Arr, zoom: int, tile_size: int = 256) -> Pair:
    """Global Web Mercator pixel (px, py) at `zoom`, y growing southward (slippy-map tiles)."""
    s = _world_px(zoom, tile_size)
    px = (np.asarray(lon, float) + 180.0) / 360.0 * s
    py = (1.0 - np.arcsinh(np.tan(np.radians(np.asarray(lat, float)))) / np.pi) / 2.0 * s
    return _out(px, py, _is_scalar(lat, lon))


def mercator_latlon(px: Arr, py: Arr, zoom: int, tile_size: int = 256) -> Pair:
    """Inverse of :func:`mercator_pixel`."""
    s = _world_px(zoom, tile_size)
    lon = np.asarray(px, float) / s * 360.0 - 180.0
    lat = np.degrees(np.arctan(np.sinh(np.pi * (1.0 - 2.0 * np.asarray(py, float) / s))))
    return _out(lat, lon, _is_scalar(px, py))


def meters_per_pixel(lat: Arr, zoom: int, tile_size: int = 256) -> FloatOrArray:
    """Ground size of one Web Mercator pixel at `lat` (the projection stretches by 1/cos(lat))."""
    circumference = 2.0 * np.pi * EARTH_RADIUS_M
    mpp = circumference * np.cos(np.radians(np.asarray(lat, float))) / _world_px(zoom, tile_size)
    return float(mpp) if np.ndim(lat) == 0 else mpp


def _require_int(name: str, value: Any, lo: int, hi: float = math.inf) -> None:
    if isinstance(value, bool) or not isinstance(value, Integral) or not lo <= value <= hi:
        bound = f">= {lo}" if hi == math.inf else f"in {lo}..{hi}"
        raise ValueError(f"{name} must be an integer {bound}, got {value!r}")


@dataclass(frozen=True)
class MercatorAnchor:
    """Georeference of an image cut from slippy-map tiles.

    With `grid` the image is the (2*grid+1)^2 tiles around the tile holding the centre, so it
    is aligned to the tile lattice; without it the centre lat/lon sits at the image centre.
    """

    center_lat: float
    center_lon: float
    zoom: int
    grid: int | None = None
    tile_size: int = 256

    def __post_init__(self) -> None:
        _require_int("zoom", self.zoom, 0, 23)
        _require_int("tile_size", self.tile_size, 1)
        if self.grid is not None:
            _require_int("grid", self.grid, 0)
        for name, value, limit in (
            ("center_lat", self.center_lat, MAX_MERCATOR_LAT),
            ("center_lon", self.center_lon, 180.0),
        ):
            if isinstance(value, bool) or not isinstance(value, Real) or not abs(value) <= limit:
                raise ValueError(f"{name} must be a number within +-{limit:.4f} deg, got {value!r}")

    @property
    def size(self) -> tuple[int, int] | None:
        """(width, height) implied by `grid`, or None when any size is allowed."""
        return None if self.grid is None else ((2 * self.grid + 1) * self.tile_size,) * 2

    def _origin(self, width: Size, height: Size) -> tuple[float, float]:
        """Global pixel of the image's top-left corner."""
        cx, cy = mercator_pixel(self.center_lat, self.center_lon, self.zoom, self.tile_size)
        if self.grid is not None:
            ts = self.tile_size
            return (cx // ts - self.grid) * ts, (cy // ts - self.grid) * ts
        if width is None or height is None:
            raise ValueError("an anchor without grid needs the image width and height")
        return cx - width / 2.0, cy - height / 2.0

    def image_to_latlon(self, u: Arr, v: Arr, width: Size = None, height: Size = None) -> Pair:
        ox, oy = self._origin(width, height)
        return mercator_latlon(np.add(u, ox), np.add(v, oy), self.zoom, self.tile_size)

    def latlon_to_image(self, lat: Arr, lon: Arr, width: Size = None, height: Size = None) -> Pair:
        ox, oy = self._origin(width, height)
        px, py = mercator_pixel(lat, lon, self.zoom, self.tile_size)
        return px - ox, py - oy

    def transform(self, width: Size = None, height: Size = None) -> Affine:
        """Affine from image pixels to EPSG:3857 metres (Web Mercator pixels are exactly affine)."""
        ox, oy = self._origin(width, height)
        half = np.pi * EARTH_RADIUS_M
        m = 2.0 * half / _world_px(self.zoom, self.tile_size)
        return Affine(m, 0.0, ox * m - half, 0.0, -m, half - oy * m)

    def to_json(self) -> dict[str, Any]:
        grid = None if self.grid is None else int(self.grid)
        return {
            "center_lat": float(self.center_lat),
            "center_lon": float(self.center_lon),
            "zoom": int(self.zoom),
            "grid": grid,
            "tile_size": int(self.tile_size),
        }

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> MercatorAnchor:
        if not isinstance(data, dict):
            raise ValueError(f"anchor must be a JSON object, got {type(data).__name__}")
        missing = [k for k in ("center_lat", "center_lon", "zoom") if k not in data]
        if missing:
            raise ValueError(f"anchor is missing key(s) {', '.join(missing)}")
        known = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in data.items() if k in known})


def _affine_apply(t: Affine, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return t.a * x + t.b * y + t.c, t.d * x + t.e * y + t.f


def _as_rgb(image: np.ndarray, source: str) -> np.ndarray:
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise MapError(
            f"{source}: expected an RGB uint8 HxWx3 image, got {image.dtype} {image.shape}"
        )
    return image


class ReferenceMap:
    """Georeferenced RGB map answering pixel <-> lat/lon <-> local metres whatever the source.

    Every source is reduced to an affine pixel->CRS transform; anchored Web Mercator images use
    EPSG:3857, so one code path serves GeoTIFFs, tile mosaics and in-memory simulator maps.
    """

    def __init__(
        self,
        width: int,
        height: int,
        transform: Affine,
        crs: Any,
        *,
        image: np.ndarray | None = None,
        path: Path | None = None,
        anchor: MercatorAnchor | None = None,
    ) -> None:
        if transform.is_degenerate:
            raise MapError(f"{path or 'map'}: degenerate geotransform {tuple(transform)[:6]}")
        self.width, self.height = int(width), int(height)
        self.transform, self.crs = transform, pyproj.CRS.from_user_input(crs)
        self.anchor, self.path, self._image = anchor, path, image
        self._to_ll = pyproj.Transformer.from_crs(self.crs, _WGS84, always_xy=True)
        self._from_ll = pyproj.Transformer.from_crs(_WGS84, self.crs, always_xy=True)
        self.frame = LocalFrame(*self.pixel_to_latlon(self.width / 2.0, self.height / 2.0))
        self._to_enu = pyproj.Transformer.from_crs(self.crs, self.frame.crs, always_xy=True)
        self._from_enu = pyproj.Transformer.from_crs(self.frame.crs, self.crs, always_xy=True)

    @classmethod
    def open(cls, path: str | os.PathLike[str]) -> ReferenceMap:
        """Open a GeoTIFF, or a PNG/JPEG beside ``<stem>.anchor.json`` (or ``<name>.json``)."""
        path = Path(path)
        if not path.is_file():
            raise MapError(f"{path}: map file not found")
        if path.suffix.lower() in (".tif", ".tiff"):
            return cls._open_geotiff(path)
        return cls._open_anchored(path)

    @classmethod
    def _open_geotiff(cls, path: Path) -> ReferenceMap:
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", NotGeoreferencedWarning)  # refused below, in one line
                src = rasterio.open(path)
            with src:
                if src.width * src.height > MAX_MAP_PIXELS:
                    raise MapError(f"{path}: {src.width}×{src.height} px is more than keyregion reads (2^36 px, "
                                   "e.g. 262144×262144); crop the map to the area flown")
                if src.crs is None or src.transform.is_identity:
                    raise MapError(
                        f"{path}: GeoTIFF has no CRS/geotransform; re-export it georeferenced"
                    )
                if src.dtypes[0] != "uint8":
                    raise MapError(
                        f"{path}: expected 8-bit imagery, got {src.dtypes[0]}; rescale to Byte"
                    )
                # the last block is written last: a cut file fails here, not hours into a flight
                src.read(1, window=Window(src.width - 1, src.height - 1, 1, 1))
                return cls(src.width, src.height, src.transform, src.crs.to_wkt(), path=path)
        except RasterioIOError as exc:
            raise MapError(f"{path}: {_rasterio_problem(exc)}") from None

    @classmethod
    def _open_anchored(cls, path: Path) -> ReferenceMap:
        candidates = [
            path.with_name(f"{path.stem}.anchor.json"),
            path.with_name(f"{path.name}.json"),
        ]
        anchor_path = next((p for p in candidates if p.is_file()), None)
        if anchor_path is None:
            raise MapError(
                f"{path}: no georeference; create {candidates[0].name} beside it with keys "
                "center_lat, center_lon, zoom, grid, tile_size (or use a GeoTIFF)"
            )
        doc = read_json(anchor_path, MapError)
        try:
            anchor = MercatorAnchor.from_json(doc)
        except (TypeError, ValueError) as exc:
            raise MapError(f"{anchor_path}: invalid anchor for {path.name}: {exc}") from None
        image = read_image(path)  # a cut or corrupt image is refused as a frame would be
        height, width = image.shape[:2]
        if anchor.size not in (None, (width, height)):
            raise MapError(
                f"{path}: image is {width}x{height} but {anchor_path.name} "
                f"(grid={anchor.grid}) implies {anchor.size[0]}x{anchor.size[1]}"
            )
        transform = anchor.transform(width, height)
        return cls(width, height, transform, "EPSG:3857", image=image, path=path, anchor=anchor)

    @classmethod
    def from_array(cls, image: np.ndarray, transform: Affine, crs: Any) -> ReferenceMap:
        """In-memory map, e.g. rendered by the simulator."""
        image = _as_rgb(np.asarray(image), "array")
        return cls(image.shape[1], image.shape[0], transform, crs, image=image)

    def _from_pixel(self, to: pyproj.Transformer, u: Arr, v: Arr) -> Pair:
        x, y = _affine_apply(self.transform, np.asarray(u, float), np.asarray(v, float))
        return _out(*to.transform(x, y), _is_scalar(u, v))

    def _to_pixel(self, to: pyproj.Transformer, x: Arr, y: Arr) -> Pair:
        px, py = to.transform(np.asarray(x, float), np.asarray(y, float))
        u, v = _affine_apply(~self.transform, np.asarray(px), np.asarray(py))
        return _out(u, v, _is_scalar(x, y))

    def pixel_to_latlon(self, u: Arr, v: Arr) -> Pair:
        lon, lat = self._from_pixel(self._to_ll, u, v)
        return lat, lon

    def latlon_to_pixel(self, lat: Arr, lon: Arr) -> Pair:
        return self._to_pixel(self._from_ll, lon, lat)

    def pixel_to_enu(self, u: Arr, v: Arr) -> Pair:
        """Pixel to metres east/north in `frame`."""
        return self._from_pixel(self._to_enu, u, v)

    def enu_to_pixel(self, e: Arr, n: Arr) -> Pair:
        return self._to_pixel(self._from_enu, e, n)

    @cached_property
    def gsd_m(self) -> float:
        """True ground metres per pixel at the map centre (mean of the u and v directions)."""
        cu, cv = self.width / 2.0, self.height / 2.0
        e, n = self.pixel_to_enu(
            np.array([cu - 0.5, cu + 0.5, cu, cu]), np.array([cv, cv, cv - 0.5, cv + 0.5])
        )
        return float(
            (math.hypot(e[1] - e[0], n[1] - n[0]) + math.hypot(e[3] - e[2], n[3] - n[2])) / 2.0
        )

    def bounds_latlon(self) -> tuple[float, float, float, float]:
        """(min_lat, min_lon, max_lat, max_lon) of the densified image border."""
        t = np.linspace(0.0, 1.0, 33)
        zero, one = np.zeros_like(t), np.ones_like(t)
        u = np.concatenate([t, one, t, zero]) * self.width
        v = np.concatenate([zero, t, one, t]) * self.height
        lat, lon = self.pixel_to_latlon(u, v)
        return float(lat.min()), float(lon.min()), float(lat.max()), float(lon.max())

    @property
    def image(self) -> np.ndarray:
        """Whole map as RGB uint8 HxWx3, loaded on first use and cached (shared, do not modify)."""
        if self._image is None:
            self._image = self.read_window(0, 0, self.width, self.height)
        return self._image

    def read_window(self, u0: float, v0: float, u1: float, v1: float) -> np.ndarray:
        """RGB copy of the smallest pixel block covering [u0, u1) x [v0, v1), clipped to the map.

        GeoTIFFs are read window-wise, so large orthophotos never have to fit in memory.
        """
        c0, c1 = (min(max(x, 0), self.width) for x in (math.floor(u0), math.ceil(u1)))
        r0, r1 = (min(max(x, 0), self.height) for x in (math.floor(v0), math.ceil(v1)))
        if self._image is not None:
            return self._image[r0:r1, c0:c1].copy()
        if c1 <= c0 or r1 <= r0:
            return np.zeros((max(r1 - r0, 0), max(c1 - c0, 0), 3), np.uint8)
        try:
            with rasterio.open(self.path) as src:
                bands = [1, 2, 3] if src.count >= 3 else [1]
                data = np.moveaxis(src.read(bands, window=Window(c0, r0, c1 - c0, r1 - r0)), 0, -1)
        except RasterioIOError as exc:
            raise MapError(f"{self.path}: {_rasterio_problem(exc)}") from None
        return np.ascontiguousarray(np.repeat(data, 3 // data.shape[2], axis=2))


def _rasterio_problem(exc: RasterioIOError) -> str:
    """GDAL's reason in a line; a failed pixel read says only 'Read failed', so say what that means."""
    text = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
    if text.startswith("Read failed"):
        return "cannot read its pixels: the GeoTIFF is truncated or corrupt; copy or export it again"
    return f"cannot read GeoTIFF ({text})"


def write_geotiff(
    path: str | os.PathLike[str],
    image_rgb: np.ndarray,
    transform: Affine,
    crs: Any,
    *,
    jpeg_quality: int | None = None,
) -> Path:
    """Write a tiled RGB GeoTIFF atomically, so a reader never sees a half-written map.

    DEFLATE is lossless; `jpeg_quality` selects YCbCr JPEG, several times smaller for imagery.
    """
    path = Path(path)
    image = _as_rgb(np.asarray(image_rgb), str(path))
    height, width = image.shape[:2]
    rio_crs = RasterioCRS.from_wkt(pyproj.CRS.from_user_input(crs).to_wkt())
    profile: dict[str, Any] = {"driver": "GTiff", "width": width, "height": height, "count": 3}
    profile.update(dtype="uint8", crs=rio_crs, transform=transform, interleave="pixel")
    profile.update(tiled=True, blockxsize=512, blockysize=512)
    if jpeg_quality is None:
        profile.update(compress="deflate", predictor=2)
    else:
        _require_int("jpeg_quality", jpeg_quality, 1, 100)
        profile.update(compress="jpeg", photometric="ycbcr", jpeg_quality=int(jpeg_quality))
    with atomic_path(path) as tmp, rasterio.open(tmp, "w", **profile) as dst:
        dst.write(np.moveaxis(image, -1, 0))
    return path
