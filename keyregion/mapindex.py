"""The kr-index stage: a reference map's keypoint features, extracted once and queried by window.

The map is read in overlapping tiles (it is never loaded whole) and its features kept in grid
buckets per pyramid level, so a window query reads only the buckets it covers and tracking
cost does not grow with the map (VNS report, sections 4.2-4.3). An index is saved as plain
arrays with the map's georeference, a colour probe of its imagery and the engine's
fingerprint, so one built for another map, another day's imagery or other engine settings is
refused rather than silently used.

Pixels are (u, v) = (column, row), pixel (0, 0) centred at (0.5, 0.5).
"""

from __future__ import annotations

import json
import math
import zipfile
import zlib
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np
import pyproj

from .errors import InputError
from .fileio import atomic_path, parse_json
from .geo import ReferenceMap
from .matchers import MATCHERS, Features, Matcher, make_matcher, radius_nms
from .progress import bar as progress_bar
from .text import typed

INDEX_FORMAT = "keyregion-map-index"
INDEX_VERSION = 1
_PROBE_GRID = 4
_PROBE_PX = 16


def index_engines() -> tuple[str, ...]:
    """Names of the engines whose features can be indexed (keypoint engines, not pair matchers)."""
    return tuple(sorted(MATCHERS))


@dataclass(frozen=True)
class IndexConfig:
    """How the reference map is indexed.

    Tiles overlap so that keypoints near a tile border see their whole support region; each
    keypoint is then kept only by the tile whose core owns it. The feature cap grows with tile
    area, so a large map keeps the density of a small one (8000/Mpx is about what SIFT finds
    at contrast 0.02 on 0.15 m imagery; 4000/Mpx cut the 200 ft tracking rate to 69 %). `nms_radius_px` thins the map to
    one keypoint per radius (the paper's reference sizes 6115 vs 1224 came from radii 1 and 25).
    `levels` = 2 adds a half-resolution copy for frames coarser than the map.
    """

    tile_px: int = 1024
    overlap: float = 0.25
    features_per_mpx: float = 8000.0
    nms_radius_px: float = 0.0
    levels: int = 1
    bucket_px: int = 128

    def __post_init__(self) -> None:  # written so that NaN fails each check
        if not (self.tile_px >= 64 and 0.0 <= self.overlap < 0.9):
            raise InputError(f"index tiles must be >= 64 px with overlap in [0, 0.9), "
                             f"got {self.tile_px}, {self.overlap}")
        if not (self.levels >= 1 and self.bucket_px >= 8 and 0 < self.features_per_mpx < math.inf):
            raise InputError("index levels must be >= 1, bucket_px >= 8 and features_per_mpx > 0")
        if not 0.0 <= self.nms_radius_px < math.inf:
            raise InputError(f"index nms_radius_px must be a radius >= 0 px, got {self.nms_radius_px}")


@dataclass(frozen=True)
class MapWindow:
    """Features of one window query; `scanned` counts what the query read (its cost)."""

    indices: np.ndarray
    features: Features
    scanned: int

    def strongest(self, n: int, keep: np.ndarray) -> MapWindow:
        """The window cut to its `n` strongest features among those `keep` (a mask) selects."""
        rows = self.features.strongest(np.flatnonzero(keep), n)
        return MapWindow(self.indices[rows], self.features.subset(rows), self.scanned)


def _map_meta(ref_map: ReferenceMap) -> dict:
    return {
        "width": ref_map.width,
        "height": ref_map.height,
        "transform": [float(x) for x in tuple(ref_map.transform)[:6]],
        "crs": ref_map.crs.to_wkt(),
        "gsd_m": ref_map.gsd_m,
        "source": None if ref_map.path is None else str(ref_map.path),
        "probe": _probe(ref_map).tolist(),
    }


def _probe(ref_map: ReferenceMap) -> np.ndarray:
    """Mean colour of a few small patches: tells two maps with one georeference apart (e.g.
    imagery of another day) without reading the whole raster."""
    out = []
    for j in range(_PROBE_GRID):
        for i in range(_PROBE_GRID):
            u = (i + 0.5) * ref_map.width / _PROBE_GRID
            v = (j + 0.5) * ref_map.height / _PROBE_GRID
            patch = ref_map.read_window(u - _PROBE_PX / 2, v - _PROBE_PX / 2, u + _PROBE_PX / 2, v + _PROBE_PX / 2)
            out.append(patch.reshape(-1, 3).mean(axis=0))
    return np.asarray(out, float)


@dataclass(frozen=True)
class _MapHeader:
    """What an index file records of its map (see `_map_meta`), as it must be to be used."""

    width: int
    height: int
    transform: tuple[float, float, float, float, float, float]
    crs: str
    gsd_m: float
    source: str | None
    probe: tuple[tuple[float, float, float], ...]


@dataclass(frozen=True)
class _MatcherHeader:
    """An engine's fingerprint as an index file records it (`Matcher.fingerprint`)."""

    name: str
    config: dict
    preprocess: dict


def _header_problem(meta: object) -> str | None:
    """Why an index file's JSON header cannot be used (None if it can)."""
    if not isinstance(meta, dict):
        return "its header is not a JSON object"
    if meta.get("format") != INDEX_FORMAT or meta.get("version") != INDEX_VERSION:
        return f"format {meta.get('format')} v{meta.get('version')} is not {INDEX_FORMAT} v{INDEX_VERSION}"
    try:
        typed(IndexConfig, meta.get("config"), "config")  # IndexConfig checks its own ranges
        m = typed(_MapHeader, meta.get("map"), "map")
        typed(_MatcherHeader, meta.get("matcher"), "matcher")
        pyproj.CRS.from_wkt(m.crs)
    except (ValueError, pyproj.exceptions.CRSError) as exc:
        return f"its header is damaged ({exc})"
    if m.width <= 0 or m.height <= 0 or m.gsd_m <= 0 or len(m.probe) != _PROBE_GRID**2:
        return f"its header is damaged (map {m.width}x{m.height} px at {m.gsd_m} m/px, {len(m.probe)} probes)"
    if meta["matcher"]["name"] not in MATCHERS:
        return f"its engine {meta['matcher']['name']!r} is not one of {', '.join(index_engines())}"
    return None


def _arrays_problem(arrays: dict[str, np.ndarray], levels: int) -> str | None:
    """Why an index file's arrays cannot be used together (None if they can)."""
    kp, desc, scores, lv = (arrays[k] for k in ("keypoints", "descriptors", "scores", "levels"))
    n = len(kp) if kp.ndim else -1
    if kp.ndim != 2 or kp.shape[1] != 2 or kp.dtype.kind != "f":
        return f"keypoints are {kp.dtype} {kp.shape}, not N x 2 floats"
    if desc.ndim != 2 or len(desc) != n or desc.dtype.kind not in "fiu":
        return f"descriptors are {desc.dtype} {desc.shape}, not {n} rows of numbers"
    if scores.shape != (n,) or scores.dtype.kind not in "fiu" or lv.shape != (n,) or lv.dtype.kind not in "iu":
        return f"scores {scores.dtype} {scores.shape} and levels {lv.dtype} {lv.shape} do not fit {n} keypoints"
    if not (np.isfinite(kp).all() and np.isfinite(desc).all() and np.isfinite(scores).all()):
        return "keypoints, descriptors or scores hold NaN or infinity"
    if n and not (lv.min() >= 0 and lv.max() < levels):
        return f"levels {lv.min()}..{lv.max()} are outside the {levels} pyramid level(s) of its config"
    return None


def _owner(x: np.ndarray, stride: float, overlap_px: float, n: int) -> np.ndarray:
    """Index of the tile whose core holds coordinate x (cores tile the axis without overlap)."""
    return np.clip(np.floor((x - overlap_px / 2) / stride), 0, n - 1).astype(int)


def _tile_count(size: float, tile: float, stride: float) -> int:
    return max(1, math.ceil(max(size - tile, 0) / stride) + 1)


class MapIndex:
    """A reference map's features, bucketed on a grid per pyramid level.

    Keypoints are in level-0 map pixels whatever level they were found on; `levels[i]` is the
    level of feature i (level l was extracted on the map downsampled by 2**l).
    """

    def __init__(self, features: Features, levels: np.ndarray, meta: dict, source: str = "map index") -> None:
        self.meta, self.source = meta, source
        self.bucket_px = int(meta["config"]["bucket_px"])
        self.n_levels = int(meta["config"]["levels"])
        self.width, self.height = int(meta["map"]["width"]), int(meta["map"]["height"])
        self.gsd_m = float(meta["map"]["gsd_m"])
        self._cols = max(1, math.ceil(self.width / self.bucket_px))
        self._rows = max(1, math.ceil(self.height / self.bucket_px))
        bucket = self._bucket_of(features.keypoints)
        key = np.asarray(levels, np.int64) * (self._rows * self._cols) + bucket
        order = np.argsort(key, kind="stable")
        self.features = features.subset(order)
        self.levels = np.asarray(levels, np.int8)[order]
        n_buckets = self.n_levels * self._rows * self._cols
        self._starts = np.searchsorted(key[order], np.arange(n_buckets + 1))

    def __len__(self) -> int:
        return len(self.features)

    def _bucket_of(self, uv: np.ndarray) -> np.ndarray:
        c = np.clip((uv[:, 0] // self.bucket_px).astype(np.int64), 0, self._cols - 1)
        r = np.clip((uv[:, 1] // self.bucket_px).astype(np.int64), 0, self._rows - 1)
        return r * self._cols + c

    # -- building -----------------------------------------------------------------------------

    @classmethod
    def build(cls, ref_map: ReferenceMap, matcher: Matcher, config: IndexConfig | None = None,
              progress: bool = False) -> MapIndex:
        """Extract the map's features tile by tile (the map is never loaded whole)."""
        config = config or IndexConfig()
        kps, descs, scores, levels = [], [], [], []
        jobs = []
        for level in range(config.levels):
            f = 2.0**level
            tile, stride = config.tile_px * f, config.tile_px * (1.0 - config.overlap) * f
            nx = _tile_count(ref_map.width, tile, stride)
            ny = _tile_count(ref_map.height, tile, stride)
            jobs += [(level, i, j, nx, ny, tile, stride) for j in range(ny) for i in range(nx)]
        for level, i, j, nx, ny, tile, stride in progress_bar(jobs, desc="index", unit="tile", disable=not progress):
            f = 2.0**level
            u0, v0 = i * stride, j * stride
            image = ref_map.read_window(u0, v0, u0 + tile, v0 + tile)
            if level:
                size = (max(1, round(image.shape[1] / f)), max(1, round(image.shape[0] / f)))
                image = cv2.resize(image, size, interpolation=cv2.INTER_AREA)
            cap = max(1, round(config.features_per_mpx * image.shape[0] * image.shape[1] / 1e6))
            feats = matcher.extract(image, max_features=cap)
            if config.nms_radius_px > 0 and len(feats):
                feats = feats.subset(radius_nms(feats.keypoints, feats.scores, config.nms_radius_px))
            uv = feats.keypoints * np.float32(f) + np.array([u0, v0], np.float32)
            overlap_px = tile - stride
            own = (_owner(uv[:, 0], stride, overlap_px, nx) == i) & (_owner(uv[:, 1], stride, overlap_px, ny) == j)
            kps.append(uv[own])
            descs.append(feats.descriptors[own])
            scores.append(feats.scores[own] if feats.scores is not None else np.zeros(int(own.sum()), np.float32))
            levels.append(np.full(int(own.sum()), level, np.int8))
        features = Features(np.concatenate(kps), np.concatenate(descs), np.concatenate(scores))
        meta = {"format": INDEX_FORMAT, "version": INDEX_VERSION, "map": _map_meta(ref_map),
                "matcher": matcher.fingerprint(), "config": asdict(config)}
        return cls(features, np.concatenate(levels), meta)

    # -- queries ------------------------------------------------------------------------------

    def window(self, center_uv: tuple[float, float], radius_px: float | tuple[float, float],
               level: int = 0) -> MapWindow:
        """Features of `level` inside the rectangle of half-sides `radius_px` (one for both axes,
        or (along u, along v)) around `center_uv`.

        Only the buckets the rectangle overlaps are read: one contiguous slice per bucket row.
        """
        cu, cv = float(center_uv[0]), float(center_uv[1])
        ru, rv = (radius_px, radius_px) if np.ndim(radius_px) == 0 else (float(r) for r in radius_px)
        u0, u1, v0, v1 = cu - ru, cu + ru, cv - rv, cv + rv
        c0, c1 = (int(np.clip(x // self.bucket_px, 0, self._cols - 1)) for x in (u0, u1))
        r0, r1 = (int(np.clip(x // self.bucket_px, 0, self._rows - 1)) for x in (v0, v1))
        if u1 < 0 or v1 < 0 or u0 > self.width or v0 > self.height or not 0 <= level < self.n_levels:
            idx = np.zeros(0, np.int64)
            return MapWindow(idx, self.features.subset(idx), 0)
        base = level * self._rows * self._cols
        rows = np.arange(r0, r1 + 1) * self._cols + base
        starts, stops = self._starts[rows + c0], self._starts[rows + c1 + 1]
        idx = np.concatenate([np.arange(a, b) for a, b in zip(starts, stops)])
        uv = self.features.keypoints[idx]
        inside = (uv[:, 0] >= u0) & (uv[:, 0] < u1) & (uv[:, 1] >= v0) & (uv[:, 1] < v1)
        return MapWindow(idx[inside], self.features.subset(idx[inside]), len(idx))

    # -- persistence --------------------------------------------------------------------------

    def save(self, path: str | Path) -> Path:
        """Plain arrays and a JSON header in one compressed .npz (no pickle)."""
        path = Path(path)
        if path.suffix != ".npz":
            raise InputError(f"{path}: a map index is saved as .npz")
        f = self.features
        with atomic_path(path) as tmp:
            np.savez_compressed(tmp, keypoints=f.keypoints, descriptors=f.descriptors,
                                scores=f.scores if f.scores is not None else np.zeros(len(f), np.float32),
                                levels=self.levels, meta=np.array(json.dumps(self.meta)))
        return path

    @classmethod
    def open_or_build(cls, ref_map: ReferenceMap, path: str | Path | None = None, matcher: Matcher | None = None,
                      config: IndexConfig | None = None, progress: bool = False) -> MapIndex:
        """The index saved at `path` if it describes this map and matcher, else a new one (saved there)."""
        matcher = matcher or make_matcher("sift")
        if path is not None and Path(path).is_file():
            return cls.load(path, ref_map, matcher)
        index = cls.build(ref_map, matcher, config, progress)
        if path is not None:
            index.save(path)
        return index

    @classmethod
    def load(cls, path: str | Path, ref_map: ReferenceMap | None = None, matcher: Matcher | None = None) -> MapIndex:
        """Read an index (plain arrays, never a pickle) and check it whole, so that a cut or
        hand-edited file is one line naming it; with `ref_map`/`matcher`, refuse one built for
        another map or engine."""
        path = Path(path)
        try:
            data = np.load(path, allow_pickle=False)
            if not isinstance(data, np.lib.npyio.NpzFile):
                raise ValueError("a single array, not an .npz archive")
            with data:
                header = data["meta"]
                arrays = {k: data[k] for k in ("keypoints", "descriptors", "scores", "levels")}
        except KeyError as exc:
            raise InputError(f"{path}: not a keyregion map index (no array {exc}); rebuild it with kr-index") from None
        except (OSError, ValueError, EOFError, zipfile.BadZipFile, zlib.error) as exc:
            raise InputError(f"{path}: not a keyregion map index ({exc}); rebuild it with kr-index") from None
        if header.dtype.kind != "U" or header.ndim != 0:
            raise InputError(f"{path}: not a keyregion map index (its header is not text); rebuild it with kr-index")
        meta = parse_json(str(header), f"{path}: its header")
        problem = _header_problem(meta) or _arrays_problem(arrays, meta["config"]["levels"])
        if problem:
            raise InputError(f"{path}: {problem}; rebuild it with kr-index")
        index = cls(Features(arrays["keypoints"], arrays["descriptors"], arrays["scores"]), arrays["levels"], meta,
                    str(path))
        index.check(ref_map, matcher)
        return index

    def check(self, ref_map: ReferenceMap | None = None, matcher: Matcher | None = None,
              source: str | None = None) -> None:
        """Raise InputError when this index does not describe `ref_map` as `matcher` sees it
        (the message names `source`, by default the index's file)."""
        source = source or self.source
        if ref_map is not None:
            m = self.meta["map"]
            problems = []
            if (m["width"], m["height"]) != (ref_map.width, ref_map.height):
                problems.append(f"size {m['width']}x{m['height']} vs {ref_map.width}x{ref_map.height}")
            if not np.allclose(m["transform"], tuple(ref_map.transform)[:6], rtol=1e-9, atol=1e-9):
                problems.append("geotransform differs")
            if not pyproj.CRS.from_wkt(m["crs"]).equals(ref_map.crs):
                problems.append("CRS differs")
            if not problems and np.abs(np.asarray(m["probe"]) - _probe(ref_map)).max() > 1.0:
                problems.append("imagery differs")
            if problems:
                raise InputError(f"{source}: built for another map ({m['source'] or 'in-memory'}: "
                                 f"{'; '.join(problems)}); rebuild it for {ref_map.path or 'this map'}")
        if matcher is not None and matcher.fingerprint() != self.meta["matcher"]:
            raise InputError(f"{source}: built with matcher settings {self.meta['matcher']}, not "
                             f"{matcher.fingerprint()}; rebuild it or use the same settings")

    @property
    def engine(self) -> str:
        """Name of the engine this index was built with."""
        return self.meta["matcher"]["name"]

    def matcher(self) -> Matcher:
        """The engine this index was built with, configured as it was."""
        fp = self.meta["matcher"]
        try:
            return make_matcher(fp["name"], **fp["config"], **fp["preprocess"])
        except InputError:
            raise
        except (TypeError, ValueError) as exc:  # settings edited in the file
            raise InputError(f"{self.source}: its engine settings cannot be used ({exc}); rebuild it with "
                             "kr-index") from None


__all__ = ["INDEX_FORMAT", "INDEX_VERSION", "IndexConfig", "MapIndex", "MapWindow", "index_engines"]
