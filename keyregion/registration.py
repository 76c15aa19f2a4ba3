"""Frame → reference-map registration with keypoints, shared by kr-map and kr-locate.

Coarse to fine, as in the VNS report (sections 4.2-4.3):
- `MapIndex`: the map's features, extracted once over overlapping tiles, kept in grid buckets so
  a window query reads only the buckets it covers; saved as plain arrays with the map's
  georeference, so an index of another map (or built with other settings) is refused;
- `Registrar.register`: the frame is resized to the map's ground scale (features only match at
  compatible scales), then matched against every sector of the map at a cold start, or only
  against the window around a prior when tracking, so tracking cost does not grow with the map;
- a RANSAC homography whose projected frame quadrilateral must look like a camera footprint;
  a frame that fails comes back `ok=False` with the reason, never a guess.

Pixels are (u, v) = (column, row), pixel (0, 0) centred at (0.5, 0.5), in frames and maps alike.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Iterable, Iterator
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import cv2
import numpy as np
import pyproj
from tqdm import tqdm

from .camera import Intrinsics, apply_homography, pose_from_ground_homography
from .errors import InputError
from .fileio import atomic_path
from .geo import ReferenceMap
from .matchers import Features, Matcher, PairMatcher, make_matcher, radius_nms

INDEX_FORMAT = "keyregion-map-index"
INDEX_VERSION = 1
_PROBE_GRID = 4
_PROBE_PX = 16


# --------------------------------------------------------------------------------------------
# configuration (all knobs of this stage, in one place)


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

    def __post_init__(self) -> None:
        if self.tile_px < 64 or not 0.0 <= self.overlap < 0.9:
            raise InputError(f"index tiles must be >= 64 px with overlap in [0, 0.9), "
                             f"got {self.tile_px}, {self.overlap}")
        if self.levels < 1 or self.bucket_px < 8 or self.features_per_mpx <= 0:
            raise InputError("index levels must be >= 1, bucket_px >= 8 and features_per_mpx > 0")


@dataclass(frozen=True)
class RegistrarConfig:
    """Search, robust fit and sanity limits of `Registrar`.

    Frame scale: with the frame's ground sampling distance known the frame is resized to the
    map's; otherwise every scale of `scale_pyramid` (map px per frame px) is tried. Sanity
    limits describe a near-nadir footprint: the measured scale must be within
    `scale_tolerance` of the expected one, the quadrilateral convex and unmirrored, its aspect
    within `max_aspect_change` of the frame's and its corners within `max_corner_deviation_deg`
    of square. Inliers must also span `min_coverage` of the frame (convex hull area): matches
    bunched on one repeated structure (a parking lot like another) are how wrong cold-start
    locks looked on the benchmark (at most 12 % coverage; all true ones but one over 19 %). Tracking tests
    one hypothesis, next to the last fix, not the best of a whole map's sectors, so it asks
    only `min_track_coverage` (true tracked frames went down to 8 %). With these checks
    `min_inliers` = 12 recovered 200 ft frames that 15 lost, at the same accuracy.

    Model: a homography (8 DOF) needs many inliers to pin its perspective terms; where the
    other day's map leaves only a few true matches (parkland with other shadows) it fails
    while a similarity (4 DOF: scale, rotation, shift - right for a near-nadir camera) still
    finds the answer from `min_similarity_inliers`; it is then returned with
    `model="similarity"` (0 turns this fallback off).

    Search: a cold start tiles the map with square sectors of half-side `sector_factor` x the
    footprint's half-diagonal, overlapping so that every footprint lies wholly inside one;
    tracking searches the prior's window grown by `track_margin_px` (about 22 m at 0.15 m/px,
    two frames of 10 m/s flight at 1 fps). `rotations_deg` re-extracts the frame turned by
    quarter turns; the default is no sweep: SIFT is rotation invariant, and an engine that is
    not (`Matcher.rotation_invariant` False) names the turns a frame is described at
    (`frame_rotations_deg`). `recover_cold` lets `track` retry a lost frame with a cold start.
    """

    scale_pyramid: tuple[float, ...] = (1.0, 0.5, 0.25)
    rotations_deg: tuple[int, ...] = (0,)
    sector_factor: float = 2.0
    track_margin_px: float = 150.0
    max_upsample: float = 1.25
    ransac: str = "magsac"
    ransac_threshold_px: float = 3.0
    ransac_confidence: float = 0.999
    ransac_max_iters: int = 10000
    seed: int = 0
    min_inliers: int = 12
    min_similarity_inliers: int = 8
    min_coverage: float = 0.15
    min_track_coverage: float = 0.05
    scale_tolerance: float = 1.5
    max_aspect_change: float = 1.3
    max_corner_deviation_deg: float = 25.0
    recover_cold: bool = True

    def __post_init__(self) -> None:
        if self.ransac not in _RANSAC:
            raise InputError(f"unknown RANSAC {self.ransac!r}; choose one of {', '.join(_RANSAC)}")
        if any(r % 90 for r in self.rotations_deg) or not self.rotations_deg:
            raise InputError(f"rotations_deg must be multiples of 90, got {self.rotations_deg}")
        if not self.scale_pyramid or min(self.scale_pyramid) <= 0:
            raise InputError(f"scale_pyramid must be positive scales, got {self.scale_pyramid}")
        if self.sector_factor <= 1.0:
            raise InputError(f"sector_factor must be > 1 (a sector must hold a footprint), got {self.sector_factor}")


_RANSAC = {"magsac": cv2.USAC_MAGSAC, "ransac": cv2.RANSAC}


# --------------------------------------------------------------------------------------------
# the map index


@dataclass(frozen=True)
class MapWindow:
    """Features of one window query; `scanned` counts what the query read (its cost)."""

    indices: np.ndarray
    features: Features
    scanned: int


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

    def __init__(self, features: Features, levels: np.ndarray, meta: dict) -> None:
        self.meta = meta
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
        for level, i, j, nx, ny, tile, stride in tqdm(jobs, desc="index", unit="tile", disable=not progress):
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
        """Read an index; with `ref_map`/`matcher`, refuse one built for another map or engine."""
        path = Path(path)
        try:
            with np.load(path, allow_pickle=False) as data:
                meta = json.loads(str(data["meta"]))
                arrays = {k: data[k] for k in ("keypoints", "descriptors", "scores", "levels")}
        except (OSError, KeyError, ValueError) as exc:
            raise InputError(f"{path}: not a keyregion map index ({exc}); rebuild it") from None
        if meta.get("format") != INDEX_FORMAT or meta.get("version") != INDEX_VERSION:
            raise InputError(f"{path}: format {meta.get('format')} v{meta.get('version')} is not "
                             f"{INDEX_FORMAT} v{INDEX_VERSION}; rebuild the index")
        index = cls(Features(arrays["keypoints"], arrays["descriptors"], arrays["scores"]), arrays["levels"], meta)
        index.check(ref_map, matcher, source=str(path))
        return index

    def check(self, ref_map: ReferenceMap | None = None, matcher: Matcher | None = None, source: str = "index") -> None:
        """Raise InputError when this index does not describe `ref_map` as `matcher` sees it."""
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

    def matcher(self) -> Matcher:
        """The engine this index was built with, configured as it was."""
        fp = self.meta["matcher"]
        return make_matcher(fp["name"], **fp["config"], **fp["preprocess"])


# --------------------------------------------------------------------------------------------
# the registration record and its geometry helpers


@dataclass(frozen=True)
class Registration:
    """One frame's registration. `homography` maps frame pixels to map pixels (None unless
    ok); `scale` is map px per frame px and `rotation_deg` the direction of the frame's +u axis
    in the map, clockwise (on a north-up map with a nadir camera it is the heading); `model`
    says what was fitted ("similarity" when too few inliers pinned a homography) and
    `coverage` the share of the frame spanned by the inliers."""

    ok: bool
    reason: str = ""
    homography: np.ndarray | None = None
    inliers: int = 0
    matches: int = 0
    reprojection_rmse_px: float = math.nan
    scale: float = math.nan
    rotation_deg: float = math.nan
    seconds: float = 0.0
    mode: str = "cold"
    frame_size: tuple[int, int] = (0, 0)
    frame_features: int = 0
    map_features: int = 0
    level: int = 0
    model: str = "homography"
    coverage: float = 0.0


def frame_to_map_points(reg: Registration, uv: np.ndarray | tuple[float, float]) -> np.ndarray:
    """Map pixels of frame pixels (N, 2) or (2,)."""
    if not reg.ok or reg.homography is None:
        raise ValueError(f"frame is not registered ({reg.reason}); skip it")
    return apply_homography(reg.homography, uv)


def frame_center(reg: Registration) -> np.ndarray:
    """Map pixel seen at the frame's centre (W/2, H/2)."""
    w, h = reg.frame_size
    return frame_to_map_points(reg, (w / 2.0, h / 2.0))


@dataclass(frozen=True)
class CameraFix:
    """Where the camera was, from a registration: the map pixel straight below it, its height
    above the ground and the tilt of its optical axis from straight down."""

    u: float
    v: float
    height_m: float
    tilt_deg: float


def camera_position(reg: Registration, intrinsics: Intrinsics, ref_map: ReferenceMap) -> CameraFix:
    """Decompose the frame->map homography with the intrinsics (planar pose, Zhang 2000).

    Unlike the frame centre, the point below the camera does not move with attitude (at 300 ft
    a 1 deg tilt moves the centre 1.6 m). The perspective terms that carry the tilt are the
    least constrained part of a homography, so a fix whose `tilt_deg` or `height_m` is far
    from what the airframe and barometer say is unreliable; a similarity has no perspective
    terms and gives a nadir camera (the frame centre).
    """
    centre = frame_center(reg)
    e, n = ref_map.pixel_to_enu(centre[0] + np.array([0.0, 1.0, 0.0]), centre[1] + np.array([0.0, 0.0, 1.0]))
    jac = np.array([[e[1] - e[0], e[2] - e[0]], [n[1] - n[0], n[2] - n[0]]])
    # map pixel -> metres east/north of the centre's ground point (locally affine)
    to_local = np.vstack([np.column_stack([jac, -jac @ centre]), [0.0, 0.0, 1.0]])
    cam, rot = pose_from_ground_homography(intrinsics, np.linalg.inv(to_local @ reg.homography))
    tilt = math.degrees(math.acos(min(1.0, abs(rot[2, 2]))))  # optical axis vs the vertical
    u, v = ref_map.enu_to_pixel(e[0] + cam[0], n[0] + cam[1])
    return CameraFix(float(u), float(v), float(abs(cam[2])), tilt)


# --------------------------------------------------------------------------------------------
# the registrar


@dataclass(frozen=True)
class _View:
    """The frame's features at one (scale, rotation), in original frame pixels."""

    features: Features
    scale: float  # expected map px per frame px
    level: int


def _rotation_affine(k: int, w: int, h: int) -> np.ndarray:
    """2x3 map from rotated-image pixels back to the original image for k quarter turns clockwise."""
    return [np.array([[1.0, 0, 0], [0, 1, 0]]), np.array([[0.0, 1, 0], [-1, 0, h]]),
            np.array([[-1.0, 0, w], [0, -1, h]]), np.array([[0.0, -1, w], [1, 0, 0]])][k % 4]


_ROTATE = {1: cv2.ROTATE_90_CLOCKWISE, 2: cv2.ROTATE_180, 3: cv2.ROTATE_90_COUNTERCLOCKWISE}


class _Fitter:
    """The robust fit and its sanity checks, shared by the indexed and the windowed registrar."""

    config: RegistrarConfig

    def _fit_points(self, src: np.ndarray, dst: np.ndarray, expected_scale: float, base: dict) -> Registration:
        """A homography from frame pixels `src` to map pixels `dst`; when that fails, a similarity."""
        cfg = self.config
        base = {**base, "matches": len(src)}
        needed = max(4, min(cfg.min_inliers, cfg.min_similarity_inliers or cfg.min_inliers))
        if len(src) < needed:
            return Registration(False, f"{len(src)} matches < {needed}", **base)
        src, dst = np.asarray(src, np.float64), np.asarray(dst, np.float64)
        thr = cfg.ransac_threshold_px * 2.0**base["level"]
        cv2.setRNGSeed(cfg.seed)
        hom, _ = cv2.findHomography(src, dst, _RANSAC[cfg.ransac], thr, maxIters=cfg.ransac_max_iters,
                                    confidence=cfg.ransac_confidence)
        reg = self._verify(hom, src, dst, thr, cfg.min_inliers, expected_scale, base, "homography")
        if reg.ok or not cfg.min_similarity_inliers:
            return reg
        cv2.setRNGSeed(cfg.seed)
        sim, _ = cv2.estimateAffinePartial2D(src, dst, method=cv2.RANSAC, ransacReprojThreshold=thr,
                                             maxIters=cfg.ransac_max_iters, confidence=cfg.ransac_confidence)
        sim = None if sim is None else np.vstack([sim, [0.0, 0.0, 1.0]])
        fallback = self._verify(sim, src, dst, thr, cfg.min_similarity_inliers, expected_scale, base, "similarity")
        return fallback if fallback.ok else replace(reg, reason=f"{reg.reason}; similarity: {fallback.reason}")

    def _verify(self, hom: np.ndarray | None, src: np.ndarray, dst: np.ndarray, thr: float, min_inliers: int,
                expected_scale: float, base: dict, model: str) -> Registration:
        """Count inliers of a fitted model and check its footprint; ok only if both pass."""
        base = {**base, "model": model}
        if hom is None or not np.all(np.isfinite(hom)) or abs(hom[2, 2]) < 1e-12:
            return Registration(False, f"RANSAC found no {model}", **base)
        hom = hom / hom[2, 2]
        err = np.linalg.norm(cv2.perspectiveTransform(src[None], hom)[0] - dst, axis=1)
        inl = err <= thr
        base["inliers"] = int(inl.sum())
        if base["inliers"] < min_inliers:
            return Registration(False, f"{base['inliers']} inliers < {min_inliers}", **base)
        w, h = base["frame_size"]
        scale, rotation = _similarity_at(hom, w / 2.0, h / 2.0)
        hull = cv2.convexHull(src[inl].astype(np.float32))
        base.update(reprojection_rmse_px=float(np.sqrt(np.mean(err[inl] ** 2))), scale=scale, rotation_deg=rotation,
                    coverage=float(cv2.contourArea(hull)) / (w * h))
        min_coverage = self.config.min_coverage if base["mode"] == "cold" else self.config.min_track_coverage
        if base["coverage"] < min_coverage:
            return Registration(False, f"inliers span {base['coverage']:.0%} of the frame < {min_coverage:.0%}",
                                **base)
        reason = _footprint_problem(hom, base["frame_size"], expected_scale, self.config)
        return Registration(not reason, reason, None if reason else hom, **base)


class Registrar(_Fitter):
    """Registers frames to a `MapIndex` with one `Matcher` (the one the index was built with)."""

    def __init__(self, index: MapIndex, matcher: Matcher | None = None, config: RegistrarConfig | None = None) -> None:
        self.index = index
        self.matcher = index.matcher() if matcher is None else matcher
        index.check(matcher=self.matcher)
        self.config = config or RegistrarConfig()

    # -- frame side ---------------------------------------------------------------------------

    def _level_for(self, scale: float) -> tuple[int, float]:
        """Finest index level at which the frame needs at most `max_upsample`; the resize factor."""
        levels = range(self.index.n_levels)
        level = next((lv for lv in levels if scale / 2.0**lv <= self.config.max_upsample), levels[-1])
        return level, scale / 2.0**level

    def _turns(self, prior: tuple[float, float] | Registration | None) -> tuple[int, ...]:
        """Turns the frame is described at: none for a rotation-invariant engine; else the
        engine's sweep, or when tracking only its turn nearest the previous frame's heading
        (frames of one flight turn little between fixes; XFeat then extracts a quarter as much)."""
        if self.matcher.rotation_invariant:
            return (0,)
        turns = self.matcher.frame_rotations_deg
        if isinstance(prior, Registration):
            return (min(turns, key=lambda t: abs((t - prior.rotation_deg + 180.0) % 360.0 - 180.0)),)
        return turns

    def _views(self, frame: np.ndarray, scales: list[float], turns: tuple[int, ...]) -> list[_View]:
        h, w = frame.shape[:2]
        views = []
        for scale in scales:
            level, f = self._level_for(scale)
            size = (max(1, round(w * f)), max(1, round(h * f)))
            interp = cv2.INTER_AREA if f < 1 else cv2.INTER_LINEAR
            resized = cv2.resize(frame, size, interpolation=interp) if f != 1 else frame
            fx, fy = size[0] / w, size[1] / h
            for deg in self.config.rotations_deg:
                k = (deg // 90) % 4
                image = cv2.rotate(resized, _ROTATE[k]) if k else resized
                feats = self.matcher.extract_turned(image, turns)
                a = _rotation_affine(k, size[0], size[1])
                uv = feats.keypoints @ a[:, :2].T + a[:, 2]
                uv = uv / np.array([fx, fy])
                views.append(_View(Features(uv, feats.descriptors, feats.scores), scale, level))
        return views

    # -- map side -----------------------------------------------------------------------------

    def _footprint_radius(self, view: _View, frame_size: tuple[int, int]) -> float:
        return view.scale * math.hypot(*frame_size) / 2.0

    def _sector_centers(self, radius: float, footprint: float) -> list[tuple[float, float]]:
        step = 2.0 * (radius - footprint)
        nu = max(1, math.ceil(self.index.width / step))
        nv = max(1, math.ceil(self.index.height / step))
        return [((i + 0.5) * self.index.width / nu, (j + 0.5) * self.index.height / nv)
                for j in range(nv) for i in range(nu)]

    # -- geometry -----------------------------------------------------------------------------

    def _fit(self, view: _View, window: MapWindow, frame_size: tuple[int, int], mode: str) -> Registration:
        """Match, then fit a homography; when that fails, a similarity (see `RegistrarConfig`)."""
        base = {"mode": mode, "frame_size": frame_size, "frame_features": len(view.features),
                "map_features": len(window.features), "level": view.level}
        if len(view.features) == 0:
            return Registration(False, "no features in the frame (blank or featureless)", **base)
        if len(window.features) == 0:
            return Registration(False, "no map features in the searched window", **base)
        pairs = self.matcher.match(view.features, window.features)
        return self._fit_points(view.features.keypoints[pairs[:, 0]], window.features.keypoints[pairs[:, 1]],
                                view.scale, base)

    # -- entry points -------------------------------------------------------------------------

    def register(self, frame_rgb: np.ndarray, prior: tuple[float, float] | Registration | None = None,
                 frame_gsd_m: float | None = None) -> Registration:
        """Register one frame.

        Without `prior` every sector of the map is searched (cold start). With a map pixel
        (u, v) only the window around it is, large enough for the footprint at any heading;
        with the previous frame's `Registration` the window is its footprint's bounding box
        (smaller: the heading is known), and its scale stands in for an unknown frame GSD.
        Either way the window grows by `track_margin_px` for the motion between frames.
        """
        start = time.perf_counter()
        frame = _checked_frame(frame_rgb, frame_gsd_m)
        size = (frame.shape[1], frame.shape[0])
        cfg, mode = self.config, "cold" if prior is None else "track"
        if frame_gsd_m is not None:
            scales = [frame_gsd_m / self.index.gsd_m]
        elif isinstance(prior, Registration):
            scales = [prior.scale]
        else:
            scales = list(cfg.scale_pyramid)
        best: Registration | None = None
        for view in self._views(frame, scales, self._turns(prior)):
            footprint = self._footprint_radius(view, size)
            track_radius = footprint + cfg.track_margin_px
            if prior is None:
                radius = cfg.sector_factor * footprint
                windows = [(c, radius) for c in self._sector_centers(radius, footprint)]
            elif isinstance(prior, Registration):
                windows = [_footprint_window(prior, cfg.track_margin_px)]
            else:
                windows = [(prior, track_radius)]
            found = None
            for center, radius in windows:
                found = _better(found, self._fit(view, self.index.window(center, radius, view.level), size, mode))
            if prior is None and found.ok:
                # a sector only had to contain the footprint: re-match on the tracking window
                window = self.index.window(frame_center(found), track_radius, view.level)
                found = _better(found, self._fit(view, window, size, mode))
            best = _better(best, found)
        return replace(best, seconds=time.perf_counter() - start)

    def track(self, frames: Iterable[tuple[np.ndarray, float | None]]) -> Iterator[Registration]:
        """Register a sequence of (frame, frame_gsd_m), each searched around the last registered one."""
        tracker = Tracker(self)
        for frame, gsd in frames:
            yield tracker(frame, gsd)


def _checked_frame(frame_rgb: np.ndarray, frame_gsd_m: float | None) -> np.ndarray:
    frame = np.asarray(frame_rgb)
    if frame.ndim not in (2, 3) or frame.dtype != np.uint8 or min(frame.shape[:2]) < 16:
        raise InputError(f"expected a uint8 RGB or grey frame of at least 16x16, got {frame.dtype} {frame.shape}")
    if frame_gsd_m is not None and not frame_gsd_m > 0:
        raise InputError(f"frame_gsd_m must be > 0, got {frame_gsd_m}")
    return frame


COLD_START_HELP = ("a dense matcher has no map index to search from no prior: pass --init LAT,LON (a rough "
                   "start), or start the flight with an indexed engine (sift, xfeat) and hand over its fix")


class WindowRegistrar(_Fitter):
    """Registers frames with a detector-free `PairMatcher` (LoFTR) against map windows.

    There is no index: the map is rendered around a prior into the frame's own pixel grid
    (its ground scale, and its heading where the prior knows it), grown by `track_margin_px`
    map pixels on every side, and the two images are matched as a pair. The VNS report's
    findings are built in: compatible ground scales (the map is resampled to the frame's) and
    raw grey input (the engine's own `Preprocess`). A previous `Registration` gives one
    window, through its homography; a map pixel (u, v) gives one north-up-relative window per
    turn of the engine's `frame_rotations_deg` and needs the frame's ground resolution. A cold
    start without a prior is refused with `COLD_START_HELP`: sweeping a 500 m map at 0.15 m/px
    would take ~36 windows x 4 turns, about 10 min per frame for LoFTR on 2 cores.
    """

    def __init__(self, ref_map: ReferenceMap, matcher: PairMatcher, config: RegistrarConfig | None = None) -> None:
        self.ref_map, self.matcher = ref_map, matcher
        self.config = config or RegistrarConfig()

    def _hypotheses(self, prior: tuple[float, float] | Registration, size: tuple[int, int],
                    frame_gsd_m: float | None) -> tuple[list[np.ndarray], float] | str:
        """Frame px -> map px homographies to render windows with, and the expected scale; or why none."""
        if isinstance(prior, Registration):
            if not prior.ok:
                raise ValueError(f"a prior registration must be ok, got one that failed ({prior.reason})")
            return [prior.homography], prior.scale
        if frame_gsd_m is None:
            return "a position prior needs the frame's ground resolution (the barometric height)"
        scale = frame_gsd_m / self.ref_map.gsd_m
        w, h = size
        centre = np.array([[1.0, 0, -w / 2], [0, 1, -h / 2], [0, 0, 1]])
        hyps = []
        for deg in (0,) if self.matcher.rotation_invariant else self.matcher.frame_rotations_deg:
            c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
            hyps.append(np.array([[scale * c, -scale * s, prior[0]], [scale * s, scale * c, prior[1]], [0, 0, 1]])
                        @ centre)
        return hyps, scale

    def _window(self, hom: np.ndarray, size: tuple[int, int], margin: float) -> tuple[np.ndarray, np.ndarray]:
        """The map seen through `hom` over the frame grown by `margin` frame px, and the window
        px -> map px homography."""
        w, h = size
        to_map = hom @ np.array([[1.0, 0, -margin], [0, 1, -margin], [0, 0, 1]])
        out = (round(w + 2 * margin), round(h + 2 * margin))
        quad = apply_homography(to_map, np.array([[0.0, 0], [out[0], 0], [out[0], out[1]], [0, out[1]]]))
        u0, v0 = (max(0, math.floor(x)) for x in quad.min(axis=0))
        patch = self.ref_map.read_window(u0, v0, *quad.max(axis=0))
        if patch.size == 0:
            return np.zeros((out[1], out[0], 3), np.uint8), to_map
        # window px -> patch px, for OpenCV's integer pixel centres
        half = np.array([[1.0, 0, 0.5], [0, 1, 0.5], [0, 0, 1]])
        to_patch = np.linalg.inv(half) @ np.array([[1.0, 0, -u0], [0, 1, -v0], [0, 0, 1]]) @ to_map @ half
        window = cv2.warpPerspective(patch, to_patch, out, flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
        return window, to_map

    def register(self, frame_rgb: np.ndarray, prior: tuple[float, float] | Registration | None = None,
                 frame_gsd_m: float | None = None) -> Registration:
        """Register one frame in the window(s) around `prior` (see the class docstring)."""
        start = time.perf_counter()
        frame = _checked_frame(frame_rgb, frame_gsd_m)
        size = (frame.shape[1], frame.shape[0])
        base = {"mode": "cold" if prior is None else "track", "frame_size": size}
        found = COLD_START_HELP if prior is None else self._hypotheses(prior, size, frame_gsd_m)
        if isinstance(found, str):
            return Registration(False, found, seconds=time.perf_counter() - start, **base)
        hyps, scale = found
        best: Registration | None = None
        for hom in hyps:
            window, to_map = self._window(hom, size, self.config.track_margin_px / scale)
            kp_frame, kp_window, _ = self.matcher.match_pair(frame, window)
            reg = self._fit_points(kp_frame, apply_homography(to_map, kp_window).reshape(-1, 2), scale,
                                   {**base, "frame_features": len(kp_frame), "map_features": len(kp_window),
                                    "level": 0})
            best = _better(best, reg)
        return replace(best, seconds=time.perf_counter() - start)


class Tracker:
    """Registers successive frames of one flight: each frame is searched around the last
    registered one, or around `hint` (a map pixel: `--init`, the filter's prediction) before
    the first; a lost frame retries a cold start when `recover_cold` is set."""

    def __init__(self, registrar: Registrar | WindowRegistrar) -> None:
        self.registrar = registrar
        self.prior: Registration | None = None

    def __call__(self, frame: np.ndarray, frame_gsd_m: float | None = None,
                 hint: tuple[float, float] | None = None) -> Registration:
        reg = self.registrar.register(frame, self.prior if self.prior is not None else hint, frame_gsd_m)
        if not reg.ok and (self.prior is not None or hint is not None) and self.registrar.config.recover_cold:
            cold = self.registrar.register(frame, None, frame_gsd_m)
            reg = replace(cold, seconds=cold.seconds + reg.seconds) if cold.ok else reg
        if reg.ok:
            self.prior = reg
        return reg


def _footprint_window(reg: Registration, margin_px: float) -> tuple[np.ndarray, np.ndarray]:
    """Centre and half-sides of the bounding box of a registered frame's footprint, grown by
    `margin_px`."""
    if not reg.ok:
        raise ValueError(f"a prior registration must be ok, got one that failed ({reg.reason})")
    w, h = reg.frame_size
    quad = frame_to_map_points(reg, np.array([[0.0, 0.0], [w, 0.0], [w, h], [0.0, h]]))
    lo, hi = quad.min(axis=0), quad.max(axis=0)
    return (lo + hi) / 2.0, (hi - lo) / 2.0 + margin_px


def _better(a: Registration | None, b: Registration) -> Registration:
    """Prefer a registration that passed, then more inliers."""
    if a is None:
        return b
    return b if (b.ok, b.inliers) > (a.ok, a.inliers) else a


def _similarity_at(hom: np.ndarray, u: float, v: float) -> tuple[float, float]:
    """Scale (sqrt |det J|) and +u-axis direction (deg, clockwise in the map) of H at (u, v)."""
    p = hom @ np.array([u, v, 1.0])
    x, y = p[0] / p[2], p[1] / p[2]
    jac = np.array([[hom[0, 0] - x * hom[2, 0], hom[0, 1] - x * hom[2, 1]],
                    [hom[1, 0] - y * hom[2, 0], hom[1, 1] - y * hom[2, 1]]]) / p[2]
    return float(math.sqrt(abs(np.linalg.det(jac)))), float(math.degrees(math.atan2(jac[1, 0], jac[0, 0])) % 360.0)


def _footprint_problem(hom: np.ndarray, frame_size: tuple[int, int], expected_scale: float,
                       cfg: RegistrarConfig) -> str:
    """Why the projected frame quadrilateral cannot be a near-nadir footprint ('' if it can)."""
    w, h = frame_size
    corners = np.array([[0.0, 0.0, 1.0], [w, 0.0, 1.0], [w, h, 1.0], [0.0, h, 1.0]]) @ hom.T
    if np.any(corners[:, 2] <= 0):
        return "frame corners project behind the horizon"
    quad = corners[:, :2] / corners[:, 2:]
    edges = np.roll(quad, -1, axis=0) - quad
    cross = edges[:, 0] * np.roll(edges, -1, axis=0)[:, 1] - edges[:, 1] * np.roll(edges, -1, axis=0)[:, 0]
    if not np.all(cross > 0):
        return "footprint is mirrored, concave or self-intersecting" if np.any(cross < 0) else "footprint is degenerate"
    area = 0.5 * np.sum(quad[:, 0] * np.roll(quad[:, 1], -1) - np.roll(quad[:, 0], -1) * quad[:, 1])
    scale = math.sqrt(area / (w * h))
    tol = cfg.scale_tolerance
    if not expected_scale / tol <= scale <= expected_scale * tol:
        return f"footprint scale {scale:.3f} is not within x{tol} of the expected {expected_scale:.3f}"
    lengths = np.linalg.norm(edges, axis=1)
    aspect = (lengths[0] + lengths[2]) / (lengths[1] + lengths[3]) / (w / h)
    if not 1 / cfg.max_aspect_change <= aspect <= cfg.max_aspect_change:
        return f"footprint aspect changed x{aspect:.2f} (limit x{cfg.max_aspect_change})"
    cosines = np.sum(-np.roll(edges, 1, axis=0) * edges, axis=1) / (np.roll(lengths, 1) * lengths)
    deviation = np.max(np.abs(np.degrees(np.arccos(np.clip(cosines, -1, 1))) - 90.0))
    if deviation > cfg.max_corner_deviation_deg:
        return f"footprint corner off square by {deviation:.0f} deg (limit {cfg.max_corner_deviation_deg:.0f})"
    return ""


__all__ = ["COLD_START_HELP", "CameraFix", "IndexConfig", "MapIndex", "MapWindow", "Registrar", "RegistrarConfig",
           "Registration", "Tracker", "WindowRegistrar", "camera_position", "frame_center", "frame_to_map_points"]
