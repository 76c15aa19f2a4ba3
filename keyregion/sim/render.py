"""Procedural nadir orthophotos of a `Scene`: the flight day, the reference-map day, and their cars.

Everything is drawn as albedo in world metres and lit once at the end, so two days of the same
scene differ only in what really changes between days: sun direction and shadows, exposure,
tint, haze, the mowing pattern and sensor grain. Permanent detail (tree crowns, cracks, stains,
rooftop units) is seeded from the scene itself, so a map made on another day still shares
keypoints with the flight. The ground is rendered in tiles: low-resolution noise fields are
sampled with `warpAffine` (tiles join seamlessly) and polygons are filled with sub-pixel
vertices. Cars are composited from antialiased per-kind templates warped into place.
"""

from __future__ import annotations

import math
import os
import zlib
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass
from functools import lru_cache
from typing import Iterator, NamedTuple, Sequence

import cv2
import numpy as np

from ..text import typed
from .scene import CAR_KINDS, Car, ParkingLot, Road, Scene

SHIFT = 6                                   # fractional bits of polygon vertices
TILE, PAD = 1024, 16                        # tile size and the overlap that hides blur seams
AMP_MAX = 0.4                               # texture amplitudes are stored as uint8 over this range
HAZE_RGB = np.array([150, 160, 170], np.float32)
SHADOW_TINT = np.array([1.04, 1.0, 0.86], np.float32)   # skylight keeps shadows a little blue
SKY = np.array([0.58, 0.66, 0.78], np.float32)          # what paint and glass reflect


@dataclass(frozen=True)
class Light:
    """The sun and camera of one day; the scene itself never changes between days."""

    sun_azimuth_deg: float
    sun_elevation_deg: float
    exposure: float = 1.0
    tint: tuple[float, float, float] = (1.0, 1.0, 1.0)
    shadow_strength: float = 0.55
    haze: float = 0.0

    def to_json(self) -> dict:
        return {**asdict(self), "tint": list(self.tint)}

    @classmethod
    def from_json(cls, d: dict, where: str = "light") -> "Light":
        """Checked field by field (a ValueError names `where`): world files may be hand-edited."""
        return typed(cls, d, where)

    @property
    def sun(self) -> np.ndarray:
        """Unit vector toward the sun in (east, north, up)."""
        a, el = math.radians(self.sun_azimuth_deg), math.radians(max(self.sun_elevation_deg, 3.0))
        return np.array([math.sin(a) * math.cos(el), math.cos(a) * math.cos(el), math.sin(el)])

    def shadow_offset(self, height_m: float) -> np.ndarray:
        """Where the shadow of a point `height_m` up lands relative to its foot: h / tan(elevation) away."""
        s = self.sun
        return -s[:2] / s[2] * height_m

    def gains(self) -> tuple[np.ndarray, np.ndarray]:
        """Per-channel gain on sunlit albedo, and the part of it a full shadow removes."""
        lit = self.exposure * np.asarray(self.tint, np.float32) * (1.0 - self.haze)
        return lit, lit * np.minimum(self.shadow_strength * SHADOW_TINT, 0.95)


def world_to_pixel(e, n, width_m: float, height_m: float, gsd_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Local metres → (col, row) in pixel-corner convention: pixel (0, 0) spans [0, 1)²."""
    return (np.asarray(e, float) + width_m / 2) / gsd_m, (height_m / 2 - np.asarray(n, float)) / gsd_m


def _mat(rgb: tuple[int, int, int], fine: float, mid: float, low: float) -> tuple[float, ...]:
    """Fill value for the (albedo, texture) images: amplitudes of grain, 0.4–2 m blotches, 2–40 m tone."""
    return (*map(float, rgb), *(a / AMP_MAX * 255 for a in (fine, mid, low)))


GRASS_AMP = _mat((0, 0, 0), 0.09, 0.05, 0.0)[3:]
CONCRETE, JOINT = _mat((186, 183, 175), 0.05, 0.04, 0.05), _mat((128, 126, 120), 0.04, 0.0, 0.0)
MULCH, TAR = _mat((74, 58, 44), 0.2, 0.08, 0.0), _mat((40, 40, 42), 0.06, 0.0, 0.0)
ROAD, PATCH = _mat((84, 84, 86), 0.06, 0.045, 0.035), _mat((72, 72, 74), 0.13, 0.04, 0.0)
LOT = _mat((100, 98, 95), 0.06, 0.04, 0.045)
PARAPET = _mat((188, 184, 176), 0.06, 0.03, 0.0)
ROOFS = {"gravel": _mat((150, 145, 134), 0.13, 0.05, 0.04), "membrane": _mat((224, 226, 224), 0.015, 0.025, 0.05),
         "metal": _mat((170, 173, 175), 0.02, 0.02, 0.03)}
SEAM = {"gravel": _mat((141, 137, 127), 0.12, 0.04, 0.0), "membrane": _mat((206, 208, 206), 0.01, 0.0, 0.0),
        "metal": _mat((204, 206, 206), 0.02, 0.0, 0.0)}
RIB_SHADE, VENT = _mat((112, 115, 118), 0.02, 0.0, 0.0), _mat((62, 62, 64), 0.0, 0.0, 0.0)
HVAC_EDGE, HVAC_TOP = _mat((118, 120, 120), 0.02, 0.0, 0.0), _mat((196, 198, 196), 0.02, 0.02, 0.0)
FAN, HUB = _mat((48, 50, 52), 0.08, 0.0, 0.0), _mat((150, 152, 152), 0.0, 0.0, 0.0)
TREE_AMP = np.array(_mat((0, 0, 0), 0.16, 0.0, 0.04)[3:], np.float32)
LEAVES = np.array([(64, 88, 42), (72, 96, 48), (58, 80, 44), (82, 100, 52), (70, 86, 56)], np.float32)
WHITE, YELLOW = np.array([232, 232, 226], np.float32), np.array([214, 170, 52], np.float32)
TAIL_LIGHT = np.array([0.36, 0.07, 0.07], np.float32)


# ---------------------------------------------------------------- geometry (world metres)

def _left(d: np.ndarray) -> np.ndarray:
    return np.array([-d[1], d[0]])


def _rect(c: np.ndarray, a: np.ndarray, b: np.ndarray, a0: float, a1: float, b0: float, b1: float) -> np.ndarray:
    """Corners of {c + a·x + b·y : a0 ≤ x ≤ a1, b0 ≤ y ≤ b1}."""
    return np.array([c + a * x + b * y for x, y in ((a0, b0), (a1, b0), (a1, b1), (a0, b1))])


def _frame(poly: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, float, float]:
    """Centre, long and short axes and half sizes of a rectangular footprint (as the scene makes them)."""
    e0, e1 = poly[1] - poly[0], poly[2] - poly[1]
    if np.linalg.norm(e0) < np.linalg.norm(e1):
        e0, e1 = e1, e0
    long = e0 / np.linalg.norm(e0)
    return poly.mean(0), long, _left(long), float(np.linalg.norm(e0)) / 2, float(np.linalg.norm(e1)) / 2


def _grow(poly: np.ndarray, d: float) -> np.ndarray:
    c, a, b, ha, hb = _frame(poly)
    return _rect(c, a, b, -ha - d, ha + d, -hb - d, hb + d)


def _ellipse(c, a: float, b: float, axis, k: int = 28, wobble: np.ndarray | None = None) -> np.ndarray:
    """An ellipse with semi-axis `a` along `axis`; `wobble` (two phases) makes it lumpy like foliage."""
    t = np.linspace(0, 2 * np.pi, k, endpoint=False)[:, None]
    r = 1.0 if wobble is None else 1 + 0.1 * np.sin(3 * t + wobble[0]) + 0.07 * np.sin(5 * t + wobble[1])
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    return np.asarray(c, float) + r * (a * np.cos(t) * axis + b * np.sin(t) * _left(axis))


def _hull(*point_sets: np.ndarray) -> np.ndarray:
    """Convex hull; of a footprint and its copy moved by a shadow offset, it is a prism's shadow."""
    return cv2.convexHull(np.vstack(point_sets).astype(np.float32)).reshape(-1, 2).astype(float)


def _crack(rng: np.random.Generator, c: np.ndarray, a: np.ndarray, b: np.ndarray,
           box: tuple[float, float, float, float], length: float, width: float = 0.035) -> np.ndarray:
    """A sealed crack: a thin polygon around a slowly turning random walk, kept inside the pavement `box`."""
    a0, a1, b0, b1 = box
    steps = int(rng.integers(6, 18))
    heading = np.cumsum(rng.normal(0, 0.35, steps)) + rng.uniform(0, 2 * np.pi)
    walk = np.cumsum(np.stack([np.cos(heading), np.sin(heading)], 1) * length / steps, 0)
    local = np.clip([rng.uniform(a0, a1), rng.uniform(b0, b1)] + np.vstack([[0, 0], walk]), [a0, b0], [a1, b1])
    pts = c + local[:, :1] * a + local[:, 1:] * b
    t = np.gradient(pts, axis=0)
    nrm = np.stack([-t[:, 1], t[:, 0]], 1) / (np.linalg.norm(t, axis=1, keepdims=True) + 1e-9) * width / 2
    return np.vstack([pts + nrm, (pts - nrm)[::-1]])


def _segments(road: Road) -> Iterator[tuple[np.ndarray, np.ndarray, float]]:
    pts = np.asarray(road.points, float)
    for a, b in zip(pts[:-1], pts[1:]):
        length = float(np.linalg.norm(b - a))
        yield a, (b - a) / length, length


# ---------------------------------------------------------------- scene → shapes and noise fields

class _Shapes:
    """Polygons in world metres, each with a fill value; culled per tile by bounding box."""

    def __init__(self) -> None:
        self.polys: list[np.ndarray] = []
        self.values: list[tuple[float, ...]] = []
        self.boxes = np.zeros((0, 4))

    def add(self, poly: np.ndarray, value: tuple[float, ...]) -> None:
        self.polys.append(np.asarray(poly, float))
        self.values.append(value)

    def freeze(self) -> None:
        if self.polys:
            self.boxes = np.array([[*p.min(0), *p.max(0)] for p in self.polys])


def _noise(rng: np.random.Generator, shape: tuple[int, int], sizes_px: Sequence[float]) -> np.ndarray:
    """Smooth unit-variance noise: octaves with feature sizes `sizes_px`, weighted toward the coarse."""
    out = np.zeros(shape, np.float32)
    for size in sizes_px:
        grid = rng.standard_normal((int(shape[0] / size) + 3, int(shape[1] / size) + 3)).astype(np.float32)
        out += cv2.resize(grid, shape[::-1], interpolation=cv2.INTER_CUBIC) * math.sqrt(size)
    return (out - out.mean()) / (out.std() + 1e-6)


class _Field(NamedTuple):
    """A raster over the world plus a margin, sampled by tiles at any resolution."""

    data: np.ndarray
    res_m: float
    margin_m: float


def _scene_key(scene: Scene) -> int:
    """A stable seed from the layout, so permanent details match on every day's render."""
    text = f"{scene.width_m:.1f},{scene.height_m:.1f};" + ";".join(f"{t.e:.2f},{t.n:.2f}" for t in scene.trees)
    return zlib.crc32(text.encode())


class _Layout:
    """Everything the tiles draw, built once per render from the scene, the sun and the seed."""

    MARGIN = 6.0

    def __init__(self, scene: Scene, light: Light, gsd: float, seed: int) -> None:
        self.scene, self.light = scene, light
        fixed = np.random.default_rng(_scene_key(scene))
        fine = max(0.2, gsd)      # no field finer than the pixels (the same fields for every gsd up to 0.2 m)
        self.low = self._field(fixed, 5 * fine, (40, 15, 6, 2.5))
        self.mid = self._field(fixed, fine, (2.0, 0.9, 0.4))
        self.grass = self._grass(np.random.default_rng([seed, 1]), 1.25 * fine)
        self.ground, self.grime, self.white, self.yellow = _Shapes(), _Shapes(), _Shapes(), _Shapes()
        self.shade, self.tree_shade, self.roofs, self.footprints = _Shapes(), _Shapes(), _Shapes(), _Shapes()
        _add_roads(self, fixed)
        _add_lots(self, fixed)
        _add_buildings(self, fixed)
        self.trees = _add_trees(self, fixed)
        self.tree_boxes = np.array([[t.e - r, t.n - r, t.e + r, t.n + r] for t, _, _, r in self.trees]).reshape(-1, 4)
        for shapes in (self.ground, self.grime, self.white, self.yellow, self.shade, self.tree_shade, self.roofs,
                       self.footprints):
            shapes.freeze()

    def _shape(self, res: float) -> tuple[int, int]:
        return (math.ceil((self.scene.height_m + 2 * self.MARGIN) / res),
                math.ceil((self.scene.width_m + 2 * self.MARGIN) / res))

    def _field(self, rng: np.random.Generator, res: float, sizes_m: Sequence[float]) -> _Field:
        return _Field(_noise(rng, self._shape(res), [max(1.5, size / res) for size in sizes_m]), res, self.MARGIN)

    def _grass(self, rng: np.random.Generator, res: float) -> _Field:
        """Lawn albedo of the day: two greens, dry patches, and mowing stripes whose direction varies by area."""
        h, w = self._shape(res)
        W, H = self.scene.width_m, self.scene.height_m
        tone, dry = (_noise(rng, (h, w), [max(1.5, m / res) for m in sizes]) for sizes in ((30, 10, 4), (25, 7.5, 2.5)))
        e = (np.arange(w, dtype=np.float32) + 0.5) * res - self.MARGIN - W / 2
        n = H / 2 + self.MARGIN - (np.arange(h, dtype=np.float32) + 0.5) * res
        coarse = np.full(((h + 7) // 8, (w + 7) // 8), 255, np.uint8)     # mowing zones: nearest of a few seeds
        count = max(4, int(W * H / 2500))
        coarse[rng.integers(0, coarse.shape[0], count), rng.integers(0, coarse.shape[1], count)] = 0
        labels = cv2.distanceTransformWithLabels(coarse, cv2.DIST_L2, 5, labelType=cv2.DIST_LABEL_PIXEL)[1]
        zone = cv2.resize(labels.astype(np.float32), (w, h), interpolation=cv2.INTER_NEAREST).astype(np.int32)
        angle = np.radians(rng.choice([0.0, 90.0, 45.0], count + 1, p=[0.4, 0.4, 0.2]) + rng.normal(0, 6, count + 1))
        cos, sin = np.cos(angle).astype(np.float32), np.sin(angle).astype(np.float32)
        across = e[None, :] * cos[zone] + n[:, None] * sin[zone]
        stripe = np.tanh(2.5 * np.sin(np.pi * across / rng.uniform(1.2, 1.6)))
        green = np.array([78, 98, 52], np.float32) + np.clip(0.5 + 0.35 * tone, 0, 1)[..., None] * [22, 16, 10]
        d = np.clip(dry - 1.2, 0, 0.6)[..., None]
        rgb = (green * (1 - d) + np.array([148, 138, 94]) * d) * (1 + 0.045 * stripe[..., None] * (1 - d))
        return _Field(np.clip(rgb, 0, 255).astype(np.uint8), res, self.MARGIN)


def _add_roads(lay: _Layout, rng: np.random.Generator) -> None:
    """Curbs and sidewalks, then driveways, then asphalt with patches, sealed cracks and markings."""
    roads = [r for r in lay.scene.roads if r.lanes > 0]
    for road in roads:
        hw = road.width_m / 2
        for p, d, length in _segments(road):
            lay.ground.add(_rect(p, d, _left(d), 0, length, -hw - 0.5, hw + 0.5), CONCRETE)   # gutter and curb
            for o0, o1 in ((-hw - 3.8, -hw - 1.8), (hw + 1.8, hw + 3.8)):
                lay.ground.add(_rect(p, d, _left(d), 0, length, o0, o1), CONCRETE)
                for s in np.arange(0, length, 1.5):      # slabs of slightly different tone, and their joints
                    tone = rng.uniform(0.94, 1.05)
                    slab = (*(c * tone for c in CONCRETE[:3]), *CONCRETE[3:])
                    lay.ground.add(_rect(p, d, _left(d), s, s + 1.5, o0, o1), slab)
                    lay.ground.add(_rect(p, d, _left(d), s - 0.015, s + 0.015, o0, o1), JOINT)
    for lot in lay.scene.lots:
        lay.ground.add(_grow(_paved(lot), 0.3), CONCRETE)
    for drive in lay.scene.driveways:
        for p, d, length in _segments(drive):
            lay.ground.add(_rect(p, d, _left(d), 0, length, -drive.width_m / 2, drive.width_m / 2), LOT)
    for road in roads:
        hw = road.width_m / 2
        for p, d, length in _segments(road):
            lay.ground.add(_rect(p, d, _left(d), 0, length, -hw + 0.3, hw - 0.3), ROAD)
            for s in rng.uniform(0, length, int(length / 60)):
                o = rng.uniform(-hw + 1, hw - 3)
                lay.ground.add(_rect(p, d, _left(d), s, s + rng.uniform(1.5, 5), o, o + rng.uniform(1, 2.5)), PATCH)
            for _ in range(int(length / 40)):
                lay.ground.add(_crack(rng, p, d, _left(d), (0, length, -hw + 0.5, hw - 0.5), rng.uniform(2, 6)), TAR)
            _add_markings(lay, road, p, d, length)


def _crossings(p: np.ndarray, d: np.ndarray, length: float, others: Sequence[Road]):
    """(station, half-width along this segment, side, road) for every road or driveway that meets it."""
    for other in others:
        for q, e, olen in _segments(other):
            den = d[0] * e[1] - d[1] * e[0]
            if abs(den) < 1e-6:
                continue
            s = ((q - p)[0] * e[1] - (q - p)[1] * e[0]) / den
            t = ((q - p)[0] * d[1] - (q - p)[1] * d[0]) / den
            if -other.width_m <= s <= length + other.width_m and -30 <= t <= olen + 30:
                far = q if abs(t) > abs(t - olen) else q + e * olen
                yield s, other.width_m / 2 / abs(den), float(np.sign(np.dot(far - p, _left(d)))), other


def _painted(length: float, gaps: list[tuple[float, float]], dash: float = 0.0, period: float = 0.0):
    """Painted intervals along [0, length] (dashes if `period`), interrupted by `gaps`."""
    for a in (np.arange(0.0, length, period) if period else [0.0]):
        b = a + dash if period else length
        for g0, g1 in sorted(g for g in gaps if g[1] > a and g[0] < b):
            if g0 > a:
                yield a, g0
            a = max(a, g1)
        if b > a:
            yield a, b


def _add_markings(lay: _Layout, road: Road, p: np.ndarray, d: np.ndarray, length: float) -> None:
    """US markings: yellow centre, white lane lines and edges, crosswalks and stop lines at junctions."""
    hw, nrm = road.width_m / 2, _left(d)
    junctions, drives = [], {-1.0: [], 1.0: []}
    others = [r for r in (*lay.scene.roads, *lay.scene.driveways) if r is not road]
    for s, half, side, other in _crossings(p, d, length, others):
        if other.lanes == 0:
            drives.get(side, []).append((s - half - 1.0, s + half + 1.0))   # edge line opens for a driveway
            continue
        junctions.append((s - half - 9.3, s + half + 9.3))
        for sign in (-1, 1):
            walk = s + sign * (half + 2.8)                  # in line with the crossing road's sidewalk
            for o in np.arange(-hw + 0.8, hw - 0.6, 1.2):
                lay.white.add(_rect(p, d, nrm, walk - 1.5, walk + 1.5, o, o + 0.6), (255,))
            stop = s + sign * (half + 5.0)                  # across the lanes driving toward the junction
            lay.white.add(_rect(p, d, nrm, stop - 0.25, stop + 0.25, *sorted((0.0, sign * (hw - 0.6)))), (255,))

    def line(sink: _Shapes, o: float, gaps: list, dash: float = 0.0, period: float = 0.0) -> None:
        for a, b in _painted(length, gaps, dash, period):
            sink.add(_rect(p, d, nrm, a, b, o - 0.055, o + 0.055), (255,))

    if road.lanes >= 4:
        for o in (-0.16, 0.16):
            line(lay.yellow, o, junctions)
        for o in (-hw / 2, hw / 2):
            line(lay.white, o, junctions, 3.0, 12.0)
    else:
        line(lay.yellow, 0.0, junctions, 3.0, 12.0)
    for side in (-1.0, 1.0):
        line(lay.white, side * (hw - 0.6), junctions + drives[side])
        lay.grime.add(_rect(p, d, nrm, 0, length, *sorted((side * (hw - 0.55), side * (hw - 0.3)))), (70,))
    for k in range(road.lanes):                             # drips along the middle of each lane
        o = -hw + (k + 0.5) * road.width_m / road.lanes
        lay.grime.add(_rect(p, d, nrm, 0, length, o - 0.45, o + 0.45), (30,))


def _paved(lot: ParkingLot) -> np.ndarray:
    """The lot rectangle, grown to cover every stall (a shallow lot can hold a row too deep for it)."""
    a = math.radians(lot.angle_deg)
    u, v = np.array([math.cos(a), math.sin(a)]), np.array([-math.sin(a), math.cos(a)])
    c = np.asarray(lot.center, float)
    lo, hi = -np.asarray(lot.size) / 2, np.asarray(lot.size) / 2
    for st in lot.stalls:
        rel = (np.array([st.e, st.n]) - c) @ np.stack([u, v], 1)
        reach = max(st.length_m, st.width_m) / 2 + 1.0
        lo, hi = np.minimum(lo, rel - reach), np.maximum(hi, rel + reach)
    return _rect(c, u, v, lo[0], hi[0], lo[1], hi[1])


def _add_lots(lay: _Layout, rng: np.random.Generator) -> None:
    """Asphalt of varying age (old is paler with worn paint), sealed cracks, stall lines, oil stains."""
    for lot in lay.scene.lots:
        corners = _paved(lot)
        age = rng.uniform(0, 1)
        lay.ground.add(corners, (*(np.array([64, 64, 66]) * (1 - age) + np.array([116, 113, 108]) * age), *LOT[3:]))
        c, long, short, hl, hs = _frame(corners)
        inside = (-hl + 0.3, hl - 0.3, -hs + 0.3, hs - 0.3)
        for _ in range(int(lot.size[0] * lot.size[1] / 500)):
            lay.ground.add(_crack(rng, c, long, short, inside, rng.uniform(3, 9)), TAR)
        painted = set()
        for st in lot.stalls:
            h = math.radians(st.heading_deg)
            f, r = np.array([math.sin(h), math.cos(h)]), np.array([math.cos(h), -math.sin(h)])
            c, hl, hw = np.array([st.e, st.n]), st.length_m / 2, st.width_m / 2
            for a, b in ((c - f * hl - r * hw, c + f * hl - r * hw), (c - f * hl + r * hw, c + f * hl + r * hw),
                         (c + f * hl - r * hw, c + f * hl + r * hw)):   # both sides and the head end
                key = tuple(sorted((tuple(np.round(a, 2)), tuple(np.round(b, 2)))))
                if key not in painted:                     # neighbours share a line: paint it once
                    painted.add(key)
                    length = float(np.linalg.norm(b - a))
                    lay.white.add(_rect(a, (b - a) / length, _left((b - a) / length), 0, length, -0.05, 0.05),
                                  (255 * (1 - 0.45 * age),))
            if rng.random() < 0.7:
                size = rng.uniform(0.3, 0.7)
                lay.grime.add(_ellipse(c + f * rng.uniform(0.6, 1.4) + r * rng.normal(0, 0.25), size * 1.3, size, f),
                              (rng.uniform(50, 150),))


def _add_buildings(lay: _Layout, rng: np.random.Generator) -> None:
    """Planting beds, cast shadows, parapets and their shadow on the roof, roof texture, HVAC units, vents."""
    light = lay.light
    for b in lay.scene.buildings:
        poly = np.asarray(b.polygon, float)
        lay.ground.add(_grow(poly, 1.0), MULCH)
        lay.shade.add(_hull(poly, poly + light.shadow_offset(b.height_m)), (255,))
    for b in lay.scene.buildings:
        poly = np.asarray(b.polygon, float)
        inner = _grow(poly, -0.35)
        c, long, short, hl, hs = _frame(inner)
        lay.roofs.add(poly, PARAPET)
        lay.roofs.add(inner, ROOFS[b.roof])
        lay.shade.add(poly, (0,))
        lay.footprints.add(poly, (0,))
        _roof_pattern(lay, inner, b.roof, rng)
        dp = light.shadow_offset(0.9)
        for p, q in zip(inner, np.roll(inner, -1, 0)):
            if np.dot((p + q) / 2 - c, dp) < 0:         # a parapet facing the sun shades a strip inside it
                lay.shade.add(np.array([p, q, q + dp, p + dp]), (255,))
        for centre in np.asarray(b.hvac, float).reshape(-1, 2):
            size_l, size_s, height = rng.uniform(2, 4), rng.uniform(1.5, 2.8), rng.uniform(1.0, 1.8)
            box = _rect(centre, long, short, -size_l / 2, size_l / 2, -size_s / 2, size_s / 2)
            lay.shade.add(_hull(box, box + light.shadow_offset(height)), (255,))
            lay.shade.add(box, (0,))
            lay.roofs.add(box, HVAC_EDGE)
            lay.roofs.add(_grow(box, -0.07), HVAC_TOP)
            fans, radius = (1 if size_l < 3 else 2), min(size_s * 0.32, 0.6)
            for k in range(fans):
                fc = centre + long * (k - (fans - 1) / 2) * size_l / 2
                lay.roofs.add(_ellipse(fc, radius, radius, long), FAN)
                lay.roofs.add(_ellipse(fc, radius * 0.3, radius * 0.3, long, 12), HUB)
        for _ in range(int(rng.integers(3, 9))):
            r = rng.uniform(0.1, 0.25)
            spot = c + long * rng.uniform(-0.8, 0.8) * hl + short * rng.uniform(-0.8, 0.8) * hs
            lay.roofs.add(_ellipse(spot, r, r, long, 12), VENT)


def _roof_pattern(lay: _Layout, inner: np.ndarray, roof: str, rng: np.random.Generator) -> None:
    """Membrane seams every roll width, standing seams on metal, a few darker swirls on gravel."""
    c, long, short, hl, hs = _frame(inner)
    if roof == "membrane":
        for s in np.arange(-hs + 3.0, hs, 3.05):
            lay.roofs.add(_rect(c, long, short, -hl, hl, s - 0.05, s + 0.05), SEAM[roof])
    elif roof == "metal":
        away = 0.07 if np.dot(lay.light.shadow_offset(1.0), long) > 0 else -0.07
        for x in np.arange(-hl + 0.3, hl, 0.6):          # each rib: a lit crest and a shaded flank
            lay.roofs.add(_rect(c, long, short, x - 0.035, x + 0.035, -hs, hs), SEAM[roof])
            lay.roofs.add(_rect(c, long, short, x + away - 0.035, x + away + 0.035, -hs, hs), RIB_SHADE)
    else:
        for _ in range(int(hl * hs / 75)):
            centre = c + long * rng.uniform(-hl, hl) + short * rng.uniform(-hs, hs)
            lay.roofs.add(_ellipse(centre, rng.uniform(2, 6), rng.uniform(1, 3), long), SEAM[roof])


def _add_trees(lay: _Layout, rng: np.random.Generator) -> list[tuple]:
    """Crowns as clusters of spherical lobes; each lobe casts a lumpy elliptical shadow, the trunk a bar."""
    sun, trees = lay.light.sun, []
    away = -sun[:2] / (np.linalg.norm(sun[:2]) + 1e-9)
    for t in sorted(lay.scene.trees, key=lambda t: t.height_m):     # taller crowns cover lower ones
        k = int(rng.integers(5, 10))
        ang, dist = rng.uniform(0, 2 * np.pi, k), t.radius_m * rng.uniform(0.2, 0.55, k)
        dist[0] = 0.0
        radius = np.minimum(t.radius_m * rng.uniform(0.45, 0.68, k), t.radius_m * 1.05 - dist)
        radius[0] = 0.72 * t.radius_m
        top = t.height_m * rng.uniform(0.86, 1.0, k) - 0.3 * dist
        lobes = np.stack([t.e + dist * np.cos(ang), t.n + dist * np.sin(ang), radius, top], 1)
        for le, ln, r, z in lobes:      # a sphere's shadow: r across the sun, r / sin(elevation) along it
            centre = np.array([le, ln]) + lay.light.shadow_offset(z - r)
            lay.tree_shade.add(_ellipse(centre, r / sun[2], r, away, 36, rng.uniform(0, 2 * np.pi, 2)), (255,))
        trunk = float(np.linalg.norm(lay.light.shadow_offset(t.height_m * 0.45)))
        lay.tree_shade.add(_rect(np.array([t.e, t.n]), away, _left(away), 0, trunk, -0.15, 0.15), (255,))
        reach = float(np.max(dist + radius)) + 0.5
        trees.append((t, lobes, LEAVES[rng.integers(len(LEAVES))] * rng.uniform(0.88, 1.1), reach))
    return trees


# ---------------------------------------------------------------- tiles

class _Tile:
    """A padded window of the output: texture fields, albedo, texture amplitudes, shadow and grime layers."""

    def __init__(self, lay: _Layout, gsd: float, core: tuple[int, int, int, int], seed: int) -> None:
        self.lay, self.gsd = lay, gsd
        self.x0, self.y0, self.w, self.h = core[0] - PAD, core[1] - PAD, core[2] + 2 * PAD, core[3] + 2 * PAD
        self.mid, self.low, self.base = self.sample(lay.mid), self.sample(lay.low), self.sample(lay.grass)
        self.grain = np.random.default_rng([seed, 2, core[0], core[1]]).standard_normal((self.h, self.w), np.float32)
        self.amp = np.empty((self.h, self.w, 3), np.uint8)
        self.amp[:] = GRASS_AMP
        self.shade, self.tree_shade, self.grime = (np.zeros((self.h, self.w), np.uint8) for _ in range(3))
        e0, n1 = self.x0 * gsd - lay.scene.width_m / 2, lay.scene.height_m / 2 - self.y0 * gsd
        self.box = (e0, n1 - self.h * gsd, e0 + self.w * gsd, n1)

    def sample(self, field: _Field) -> np.ndarray:
        k = self.gsd / field.res_m
        m = np.float32([[k, 0, ((self.x0 + 0.5) * self.gsd + field.margin_m) / field.res_m - 0.5],
                        [0, k, ((self.y0 + 0.5) * self.gsd + field.margin_m) / field.res_m - 0.5]])
        return cv2.warpAffine(field.data, m, (self.w, self.h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                              borderMode=cv2.BORDER_REFLECT)

    def visible(self, boxes: np.ndarray) -> np.ndarray:
        e0, n0, e1, n1 = self.box
        return np.nonzero((boxes[:, 0] < e1) & (boxes[:, 2] > e0) & (boxes[:, 1] < n1) & (boxes[:, 3] > n0))[0]

    def fill(self, shapes: _Shapes, *images: np.ndarray) -> None:
        """Fill the visible shapes; each image takes the next channels of every shape's value."""
        W, H = self.lay.scene.width_m, self.lay.scene.height_m
        for i in self.visible(shapes.boxes):
            poly, value, c = shapes.polys[i], shapes.values[i], 0
            col, row = world_to_pixel(poly[:, 0], poly[:, 1], W, H, self.gsd)   # cv2 puts pixel centres on integers
            pts = np.round(np.stack([col - self.x0 - 0.5, row - self.y0 - 0.5], 1) * (1 << SHIFT)).astype(np.int32)
            for img in images:
                k = img.shape[2] if img.ndim == 3 else 1
                cv2.fillPoly(img, [pts], value[c:c + k], cv2.LINE_AA, SHIFT)
                c += k

    def paint_markings(self) -> None:
        """Blend white and yellow paint into the albedo, thinner where it is worn."""
        white, yellow = np.zeros((self.h, self.w), np.uint8), np.zeros((self.h, self.w), np.uint8)
        self.fill(self.lay.white, white)
        self.fill(self.lay.yellow, yellow)
        x, y, w, h = cv2.boundingRect(cv2.max(white, yellow))
        if w:
            sl = np.s_[y:y + h, x:x + w]
            wear = np.clip(0.85 + 0.3 * self.mid[sl] + 0.04 * self.grain[sl], 0, 1) / 255
            base = self.base[sl].astype(np.float32)
            for mask, rgb in ((white[sl], WHITE), (yellow[sl], YELLOW)):
                base += (rgb - base) * (mask * wear)[..., None]
            self.base[sl] = np.clip(base, 0, 255).astype(np.uint8)

    def draw_tree(self, tree, lobes: np.ndarray, leaf: np.ndarray, reach: float) -> None:
        """A lumpy crown shaded from its own height field: lit toward the sun, dark in the gaps."""
        gsd, W, H = self.gsd, self.lay.scene.width_m, self.lay.scene.height_m
        (c0, c1), (r0, r1) = world_to_pixel(tree.e + np.array([-reach, reach]), tree.n + np.array([reach, -reach]),
                                            W, H, gsd)
        x0, y0 = max(int(c0) - self.x0, 0), max(int(r0) - self.y0, 0)
        x1, y1 = min(int(c1) + 1 - self.x0, self.w), min(int(r1) + 1 - self.y0, self.h)
        if x1 - x0 < 2 or y1 - y0 < 2:    # a sliver in the padding never reaches the core
            return
        sl = np.s_[y0:y1, x0:x1]
        e = (self.x0 + np.arange(x0, x1, dtype=np.float32) + 0.5) * gsd - W / 2
        n = H / 2 - (self.y0 + np.arange(y0, y1, dtype=np.float32) + 0.5) * gsd
        sigma = max(0.5, 0.07 / gsd)         # leaf clusters: grain blurred to ~15 cm, back to unit variance
        leaves = cv2.GaussianBlur(self.grain[sl], (0, 0), sigma) * np.float32(2 * math.sqrt(math.pi) * sigma)
        jag = 0.2 * self.mid[sl] + 0.1 * leaves
        height, alpha = np.zeros((2, y1 - y0, x1 - x0), np.float32)
        for le, ln, r, z in lobes:
            d = np.sqrt((e[None, :] - le) ** 2 + (n[:, None] - ln) ** 2) + jag
            alpha = np.maximum(alpha, np.clip((r - d) / gsd + 0.5, 0, 1))
            height = np.maximum(height, z - r + np.sqrt(np.clip(r * r - d * d, 0, None)))
        height = cv2.GaussianBlur(height + 0.15 * self.mid[sl] + 0.12 * leaves, (0, 0), max(0.5, 0.05 / gsd))
        gy, gx = np.gradient(height, gsd)                     # rows run south
        sun, k = self.lay.light.sun, self.lay.light.shadow_strength
        lam = np.clip((-gx * sun[0] + gy * sun[1] + sun[2]) / np.sqrt(gx * gx + gy * gy + 1), 0, None) / sun[2]
        low = float(np.min(lobes[:, 3] - lobes[:, 2]))
        ao = 0.45 + 0.55 * np.clip((height - low) / (lobes[:, 3].max() - low + 1e-3), 0, 1)
        a = alpha[..., None]
        shade = ((1 - k) + k * np.minimum(lam, 1.6)) * ao
        self.base[sl] = np.clip(self.base[sl] * (1 - a) + leaf * shade[..., None] * a, 0, 255).astype(np.uint8)
        self.amp[sl] = (self.amp[sl] * (1 - a) + TREE_AMP * a).astype(np.uint8)
        for layer in (self.shade, self.tree_shade, self.grime):   # the crown carries its own shading
            layer[sl] = (layer[sl] * (1 - alpha)).astype(np.uint8)

    def render(self) -> tuple[np.ndarray, np.ndarray]:
        """Draw every layer, then light it: albedo × texture × (sun − shadow), plus haze. Returns (RGB, shadow)."""
        lay, gsd = self.lay, self.gsd
        self.fill(lay.ground, self.base, self.amp)
        self.fill(lay.grime, self.grime)
        self.grime = cv2.GaussianBlur(self.grime, (0, 0), max(0.7, 0.2 / gsd))
        self.paint_markings()
        self.fill(lay.shade, self.shade)
        self.fill(lay.tree_shade, self.tree_shade)
        self.fill(lay.footprints, self.tree_shade)      # crowns are lower than roofs
        self.fill(lay.roofs, self.base, self.amp)
        for i in self.visible(lay.tree_boxes):
            self.draw_tree(*lay.trees[i])
        amp = self.amp.astype(np.float32) * (AMP_MAX / 255)
        texture = 1 + amp[..., 0] * self.grain * float(np.clip(0.05 / gsd, 0.35, 1.2))   # grain averages out
        texture += amp[..., 1] * self.mid + amp[..., 2] * self.low - self.grime * (0.003 * (0.7 + 0.3 * self.mid))
        shade = np.maximum(self.shade, self.tree_shade * np.clip(0.82 + 0.3 * self.mid, 0.5, 1.0))   # dappled
        shade = cv2.GaussianBlur(shade.astype(np.float32), (0, 0), max(0.6, 0.06 / gsd)) / 255       # penumbra
        lit, removed = lay.light.gains()
        rgb = self.base * texture[..., None]
        rgb *= lit - removed * shade[..., None]
        rgb += lay.light.haze * HAZE_RGB
        core = np.s_[PAD:self.h - PAD, PAD:self.w - PAD]
        return np.clip(rgb[core], 0, 255).astype(np.uint8), (shade[core] * 255).astype(np.uint8)


def _render_ground(scene: Scene, light: Light, gsd_m: float, seed: int,
                   keep_shadow: bool = False) -> tuple[np.ndarray, np.ndarray | None]:
    lay = _Layout(scene, light, gsd_m, seed)
    h, w = round(scene.height_m / gsd_m), round(scene.width_m / gsd_m)
    out = np.empty((h, w, 3), np.uint8)
    shadow = np.empty((h, w), np.uint8) if keep_shadow else None

    def tile(core: tuple[int, int, int, int]) -> None:
        x, y, cw, ch = core
        rgb, shade = _Tile(lay, gsd_m, core, seed).render()
        out[y:y + ch, x:x + cw] = rgb
        if shadow is not None:
            shadow[y:y + ch, x:x + cw] = shade

    cores = [(x, y, min(TILE, w - x), min(TILE, h - y)) for y in range(0, h, TILE) for x in range(0, w, TILE)]
    with ThreadPoolExecutor(max_workers=min(4, os.cpu_count() or 1)) as pool:   # numpy and cv2 release the GIL
        list(pool.map(tile, cores))
    return out, shadow


def render_ground(scene: Scene, light: Light, gsd_m: float, seed: int) -> np.ndarray:
    """The orthophoto without cars: RGB uint8, round(H/gsd) × round(W/gsd); the same arguments give the same bytes."""
    return _render_ground(scene, light, gsd_m, seed)[0]


def render_day(scene: Scene, cars: Sequence[Car], light: Light, gsd_m: float, seed: int) -> np.ndarray:
    """Ground plus cars; cars parked in a building's or tree's shadow are darkened with it."""
    image, shadow = _render_ground(scene, light, gsd_m, seed, keep_shadow=True)
    _draw_cars(image, cars, light, gsd_m, scene.width_m, scene.height_m, shadow)
    return image
# ---------------------------------------------------------------- cars

# Stations from the nose as shares of the length: windscreen base, roof front, roof rear,
# rear-glass base; then the cabin's share of the width. A pickup's bed follows its cab.
_CABIN = {"sedan": (0.31, 0.47, 0.72, 0.86, 0.80), "suv": (0.27, 0.40, 0.90, 0.96, 0.86),
          "hatchback": (0.30, 0.48, 0.84, 0.94, 0.84), "van": (0.15, 0.31, 0.96, 0.99, 0.90),
          "pickup": (0.28, 0.39, 0.56, 0.60, 0.86)}
_OPTIONS = {"sunroof": {"sedan": 0.25, "suv": 0.35, "hatchback": 0.15}, "rails": {"suv": 0.6, "van": 0.3}}
_EXTRAS = {"glass": ("sunroof",), "trim": ("rails", "fin", "bed"), "head": (), "tail": ()}  # optional parts


def _car_axes(heading_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """Unit vectors (east, north) toward the nose and to the right of a car heading clockwise from north."""
    h = math.radians(heading_deg)
    return np.array([math.sin(h), math.cos(h)]), np.array([math.cos(h), -math.sin(h)])


def _box(u, v, cu: float, cv: float, hu: float, hv: float, r) -> np.ndarray:
    """Signed distance (m) to a rounded rectangle centred at (cu, cv) with half sizes (hu, hv)."""
    qu, qv = np.abs(u - cu) - hu + r, np.abs(v - cv) - hv + r
    return np.hypot(np.maximum(qu, 0), np.maximum(qv, 0)) + np.minimum(np.maximum(qu, qv), 0) - r


def _capsule(u, v, a: tuple[float, float], b: tuple[float, float], r: float) -> np.ndarray:
    ba = np.subtract(b, a)
    t = np.clip(((u - a[0]) * ba[0] + (v - a[1]) * ba[1]) / float(ba @ ba), 0, 1)
    return np.hypot(u - a[0] - t * ba[0], v - a[1] - t * ba[1]) - r


def _pair(fn, *args, **kw) -> np.ndarray:
    """Union of a shape and its mirror image across the car's centre line (v → −v)."""
    return np.minimum(fn(*args, **kw), fn(args[0], -args[1], *args[2:], **kw))


class _Template(NamedTuple):
    """One body type drawn once in its own frame (rows run nose → tail) at twice the output resolution."""

    length: float
    width: float
    half_u: float
    half_v: float
    layers: dict
    rows: dict      # the template rows each part covers, so parts are painted only there


@lru_cache(maxsize=32)
def _car_template(kind: str, ppm: float) -> _Template:
    _, (l0, l1), (w0, w1), h = CAR_KINDS[kind]
    L, W = (l0 + l1) / 2, (w0 + w1) / 2
    half_u, half_v, px = L / 2 + 0.12, W / 2 + 0.3, 1 / ppm
    u = (half_u - (np.arange(round(2 * half_u * ppm)) + 0.5) * px)[:, None].astype(np.float32)
    v = ((np.arange(round(2 * half_v * ppm)) + 0.5) * px - half_v)[None, :].astype(np.float32)

    def cov(sd: np.ndarray, r: float = 1.0) -> np.ndarray:  # analytic antialiasing; thin lines fade
        return np.clip(0.5 - sd / px, 0, 1) * min(1.0, 2 * r / px)

    ws, rf, rr, rg, share = _CABIN[kind]
    u_ws, u_rf, u_rr, u_rg = (L / 2 - f * L for f in (ws, rf, rr, rg))
    cabin_hw = share * W / 2
    roof_hw = cabin_hw - 0.13
    taper = 1 - 0.09 * np.clip((u - 0.1 * L) / (0.4 * L), 0, 1) ** 1.5
    body = _box(u, v / taper, 0, 0, L / 2, W / 2, np.where(u > 0, 0.5, 0.32 if kind in ("sedan", "hatchback") else 0.2))
    mirror = _pair(_box, u, v, u_ws - 0.1, W / 2 + 0.07, 0.09, 0.12, 0.05)
    cabin = _box(u, v, (u_ws + u_rg) / 2, 0, (u_ws - u_rg) / 2, cabin_hw, 0.22)
    roof = _box(u, v, (u_rf + u_rr) / 2, 0, (u_rf - u_rr) / 2, roof_hw, 0.15)
    u_b = u_rf - 0.42 * (u_rf - u_rr)
    pillars = np.minimum.reduce([
        _pair(_capsule, u, v, (u_ws, cabin_hw * 0.97), (u_rf, roof_hw), 0.045),
        _pair(_capsule, u, v, (u_rg, cabin_hw * 0.95), (u_rr, roof_hw), 0.1 if kind in ("sedan", "pickup") else 0.06),
        _pair(_capsule, u, v, (u_b, roof_hw), (u_b, cabin_hw), 0.05)])
    bed = _box(u, v, (u_rg - 0.12 - L / 2 + 0.12) / 2, 0, (u_rg - 0.12 + L / 2 - 0.12) / 2, W / 2 - 0.13, 0.04)
    seams = np.minimum.reduce([
        _pair(_capsule, u, v, (u_ws - 0.05, W / 2 - 0.2), (L / 2 - 0.2, W / 2 - 0.28), 0.012),
        _capsule(u, v, (L / 2 - 0.16, -W / 2 + 0.3), (L / 2 - 0.16, W / 2 - 0.3), 0.012),
        _capsule(u, v, (u_rg - 0.06, -W / 2 + 0.25), (u_rg - 0.06, W / 2 - 0.25), 0.012)])
    # a height field for shading: rounded shoulders, the greenhouse rising to the roof, a sunken bed
    belt = np.interp(u.ravel(), [-L / 2, u_rg, u_ws, L / 2], [0.6 * h, 0.66 * h, 0.67 * h, 0.56 * h])[:, None]
    z_body = belt - 0.25 * (1 - np.clip(-body / 0.35, 0, 1)) ** 2 - 0.07 * (v / (W / 2)) ** 2
    z_top = np.interp(u.ravel(), [u_rg, u_rr, u_rf, u_ws], [0.64 * h, h, h, 0.67 * h])[:, None]
    z_top = z_top - 0.05 * (v / roof_hw) ** 2
    side = np.clip(-cabin / (cabin_hw - roof_hw + 0.05), 0, 1) ** 0.7
    height = np.where(cabin < 0, np.maximum(z_body, z_body + (z_top - z_body) * side), z_body)
    if kind == "pickup":
        height -= cov(bed) * (0.45 - 0.012 * np.cos(2 * np.pi * v / 0.2))
    height = cv2.GaussianBlur(height.astype(np.float32), (0, 0), max(0.5, 0.035 * ppm))
    d_row, d_col = np.gradient(height, px)
    norm = np.sqrt(d_row ** 2 + d_col ** 2 + 1)
    windscreen = np.clip((u_ws - u) / (u_ws - u_rf), 0, 1)      # dashboard dark, seats lighter
    layers = {
        "alpha": cov(np.minimum(body, mirror)), "nv": -d_col / norm, "nu": d_row / norm, "nz": 1 / norm,
        "fresnel": 0.04 + 0.96 * (1 - 1 / norm) ** 5, "ao": 0.7 + 0.3 * np.clip(-body / 0.12, 0, 1),
        "interior": np.where(u > u_rf, 0.06 + 0.09 * windscreen, np.where(u < u_rr, 0.07, 0.12)) + 0 * v,
        "glass": cov(cabin) * (1 - cov(roof)) * (1 - cov(pillars)),
        "trim": cov(_capsule(u, v, (u_ws - 0.03, -cabin_hw * 0.7), (u_ws - 0.02, cabin_hw * 0.6), 0.02), 0.02),
        "head": cov(_pair(_box, u, v, L / 2 - 0.14, W / 2 - 0.3, 0.09, 0.22, 0.06)),
        "tail": cov(_pair(_box, u, v, -L / 2 + 0.07, W / 2 - 0.22, 0.05, 0.2, 0.03)),
        "seam": cov(seams, 0.012),
        "sunroof": cov(_box(u, v, u_rf - 0.45, 0, 0.33, roof_hw * 0.6, 0.05)),
        "rails": cov(_pair(_capsule, u, v, (u_rf - 0.1, roof_hw - 0.07), (u_rr + 0.1, roof_hw - 0.07), 0.03), 0.03),
        "fin": cov(_box(u, v, u_rr + 0.15, 0, 0.08, 0.03, 0.03)),
        "bed": cov(bed) if kind == "pickup" else np.zeros_like(body),
    }
    layers = {k: np.ascontiguousarray(a, np.float32) for k, a in layers.items()}
    rows = {}
    for name, a in layers.items():
        used = np.nonzero(a.any(axis=1))[0]
        rows[name] = slice(int(used[0]), int(used[-1]) + 1) if len(used) else slice(0, 0)
    return _Template(L, W, half_u, half_v, layers, rows)


def _soft_clip(x: np.ndarray, knee: float = 0.8) -> np.ndarray:
    """Roll highlights off toward 1 instead of clipping, so white paint keeps its shading."""
    over = np.maximum(x - knee, 0)
    return np.minimum(x, knee) + over / (1 + over / (1 - knee))


def _sharpen(x: np.ndarray, doublings: int) -> np.ndarray:
    """x ** (2 ** doublings) by squaring: a specular lobe at a fraction of `np.power`'s cost."""
    for _ in range(doublings):
        x = x * x
    return x


def _car_rgba(car: Car, light: Light, tm: _Template) -> np.ndarray:
    """Premultiplied lit colour (0–255) and alpha of one car in its template frame."""
    rng = np.random.default_rng([car.id, 0xCA5])   # the same car looks the same on every day
    t, rows = tm.layers, tm.rows
    fwd, right = _car_axes(car.heading_deg)
    sun = light.sun
    s = np.array([sun[:2] @ right, sun[:2] @ fwd, sun[2]])
    half = (s + [0, 0, 1]) / np.linalg.norm(s + [0, 0, 1])
    k = light.shadow_strength
    dot = lambda v: t["nv"] * np.float32(v[0]) + t["nu"] * np.float32(v[1]) + t["nz"] * np.float32(v[2])  # noqa: E731
    shade = ((1 - k) + np.float32(k / s[2]) * np.maximum(dot(s), 0))[..., None]
    glint = np.clip(dot(half), 0, 1)[..., None]
    sky = t["fresnel"][..., None] * SKY
    paint = np.asarray(car.rgb, np.float32) / 255 * np.float32(rng.uniform(0.97, 1.02))
    col = paint * (shade * t["ao"][..., None])
    col += 0.8 * sky + np.float32(0.3 * k) * _sharpen(glint, 5)
    tint = np.float32(rng.uniform(0.75, 1.25))
    options = {"sunroof": rng.random() < _OPTIONS["sunroof"].get(car.kind, 0),
               "rails": rng.random() < _OPTIONS["rails"].get(car.kind, 0), "fin": rng.random() < 0.5,
               "bed": rng.random() < 0.7}
    parts = [("glass", lambda r: (tint * t["interior"][r])[..., None] * shade[r] + 1.6 * sky[r]
              + np.float32(1.2 * k) * _sharpen(glint[r], 7)),
             ("trim", lambda r: 0.07 * shade[r] + 0.5 * sky[r]),
             ("head", lambda r: 0.5 * shade[r] + 0.5 * _sharpen(glint[r], 4)),
             ("tail", lambda r: TAIL_LIGHT * shade[r])]
    for name, colour in parts:
        mask = t[name] + sum((t[o] for o in _EXTRAS[name] if options[o]), np.float32(0))
        r = slice(min(rows[n].start for n in (name, *_EXTRAS[name])), max(rows[n].stop for n in (name, *_EXTRAS[name])))
        col[r] += (colour(r) - col[r]) * np.minimum(mask[r], 1)[..., None]
    col *= 1 - 0.45 * t["seam"][..., None]
    col = _soft_clip(col * (np.float32(light.exposure) * np.asarray(light.tint, np.float32))) * 255
    a = t["alpha"][..., None]
    return np.concatenate([col * a, a], axis=2)


def _car_outline(car: Car, light: Light) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """World footprint with mirrors, the body's contact rim, and the convex shadow of body and greenhouse."""
    fwd, right = _car_axes(car.heading_deg)
    c = np.array([car.e, car.n])
    rect = lambda hu, hv, cu=0.0: _rect(c, fwd, right, cu - hu, cu + hu, -hv, hv)  # noqa: E731
    ws, _, _, rg, share = _CABIN[car.kind]
    l, w = car.length_m, car.width_m
    cabin = rect(l * (rg - ws) / 2, share * w / 2 - 0.13, l / 2 - l * (ws + rg) / 2)
    body = rect(l / 2 - 0.1, w / 2 - 0.05)
    shadow = _hull(body + light.shadow_offset(0.35), body + light.shadow_offset(0.7 * car.height_m),
                   cabin + light.shadow_offset(car.height_m))
    return rect(l / 2 + 0.1, w / 2 + 0.3), rect(l / 2 + 0.05, w / 2 + 0.06), shadow


def _draw_car(image: np.ndarray, car: Car, light: Light, gsd: float, W: float, H: float,
              ppm: float, ground_shadow: np.ndarray | None) -> None:
    footprint, body, shadow = _car_outline(car, light)
    cols, rows = world_to_pixel(*np.vstack([footprint, shadow]).T, W, H, gsd)
    blur = max(0.7, 0.1 / gsd)
    m = int(3 * blur) + 2
    x0, y0 = max(int(cols.min()) - m, 0), max(int(rows.min()) - m, 0)
    x1, y1 = min(int(cols.max()) + m + 1, image.shape[1]), min(int(rows.max()) + m + 1, image.shape[0])
    if x1 <= x0 or y1 <= y0:
        return
    pw, ph = x1 - x0, y1 - y0
    mask = np.zeros((ph, pw), np.uint8)
    for poly, value in ((body, 160), (shadow, 255)):     # a contact rim, then the cast shadow
        pts = (np.stack(world_to_pixel(*poly.T, W, H, gsd), 1) - [x0 + 0.5, y0 + 0.5]) * (1 << SHIFT)
        cv2.fillPoly(mask, [np.round(pts).astype(np.int32)], value, cv2.LINE_AA, SHIFT)
    mask = cv2.GaussianBlur(mask, (0, 0), blur).astype(np.float32) / 255
    lit, removed = light.gains()
    dim = removed / np.maximum(lit, 1e-6)
    ground = np.zeros((ph, pw), np.float32) if ground_shadow is None else ground_shadow[y0:y1, x0:x1] / np.float32(255)
    fac = 1 - dim * np.clip(mask - ground, 0, 1)[..., None]
    patch = image[y0:y1, x0:x1].astype(np.float32) * fac + light.haze * HAZE_RGB * (1 - fac)
    # the body: template → world → this patch at twice its resolution, then averaged down
    tm = _car_template(car.kind, ppm)
    fwd, right = _car_axes(car.heading_deg)
    a1 = np.array([[1 / ppm, 0, 0.5 / ppm - tm.half_v], [0, -1 / ppm, tm.half_u - 0.5 / ppm], [0, 0, 1]])
    sw, sl = car.width_m / tm.width, car.length_m / tm.length
    a2 = np.array([[sw * right[0], sl * fwd[0], car.e], [sw * right[1], sl * fwd[1], car.n], [0, 0, 1]])
    a3 = np.array([[2 / gsd, 0, 2 * (W / 2 / gsd - x0) - 0.5], [0, -2 / gsd, 2 * (H / 2 / gsd - y0) - 0.5], [0, 0, 1]])
    big = cv2.warpAffine(_car_rgba(car, light, tm), (a3 @ a2 @ a1)[:2], (2 * pw, 2 * ph), flags=cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    small = cv2.resize(big, (pw, ph), interpolation=cv2.INTER_AREA)
    col, a = small[..., :3], small[..., 3:]
    col *= (1 - light.haze) * (1 - dim * ground[..., None])
    patch = patch * (1 - a) + col + light.haze * HAZE_RGB * a
    image[y0:y1, x0:x1] = np.clip(patch, 0, 255).astype(np.uint8)


def _draw_cars(image: np.ndarray, cars: Sequence[Car], light: Light, gsd_m: float, width_m: float,
               height_m: float, ground_shadow: np.ndarray | None) -> None:
    ppm = float(np.clip(round(1.4 / gsd_m), 8, 90))
    for car in cars:
        _draw_car(image, car, light, gsd_m, width_m, height_m, ppm, ground_shadow)


def draw_cars(image: np.ndarray, cars: Sequence[Car], light: Light, gsd_m: float, width_m: float,
              height_m: float) -> None:
    """Composite cars into an orthophoto in place: soft shadow first, then the antialiased body."""
    _draw_cars(image, cars, light, gsd_m, width_m, height_m, None)
