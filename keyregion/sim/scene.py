"""Procedural layout of a suburban commercial area: roads, parking lots, buildings, trees.

Everything is in metres in a local east/north frame centred on the world (see
`keyregion.geo.LocalFrame`), so the layout is independent of the raster resolution it is
later rendered at. Parked cars are sampled from a real-world mix of body types and paint
colours, which is what makes re-identification hard: most cars are white, black, grey or
silver sedans and SUVs of nearly the same size.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field

import numpy as np

from ..text import typed

Point = tuple[float, float]

# Body types: share of a US parking lot, length and width ranges (m), roof height (m).
CAR_KINDS: dict[str, tuple[float, tuple[float, float], tuple[float, float], float]] = {
    "sedan": (0.33, (4.55, 4.95), (1.78, 1.86), 1.45),
    "suv": (0.34, (4.45, 5.10), (1.84, 2.00), 1.75),
    "pickup": (0.14, (5.30, 5.90), (2.00, 2.10), 1.90),
    "hatchback": (0.10, (3.95, 4.35), (1.74, 1.80), 1.50),
    "van": (0.09, (5.00, 5.20), (1.95, 2.00), 1.80),
}

# Paint colours: share (roughly the global/US mix) and a base sRGB value.
CAR_COLORS: dict[str, tuple[float, tuple[int, int, int]]] = {
    "white": (0.25, (232, 233, 230)),
    "black": (0.21, (22, 23, 26)),
    "grey": (0.17, (96, 99, 104)),
    "silver": (0.12, (170, 173, 176)),
    "blue": (0.09, (32, 62, 128)),
    "red": (0.08, (150, 22, 26)),
    "beige": (0.03, (190, 175, 145)),
    "brown": (0.02, (92, 62, 42)),
    "green": (0.015, (34, 78, 52)),
    "yellow": (0.01, (222, 182, 40)),
    "orange": (0.005, (210, 96, 28)),
}


@dataclass(frozen=True)
class Car:
    """A parked car on the ground: the key-region the whole method is about."""

    id: int
    e: float
    n: float
    heading_deg: float
    kind: str
    length_m: float
    width_m: float
    height_m: float
    color: str
    rgb: tuple[int, int, int]

    def to_json(self) -> dict:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(self).items()}

    @classmethod
    def from_json(cls, d: dict, where: str = "car") -> "Car":
        """Checked field by field (a ValueError names `where`): world files may be hand-edited."""
        return typed(cls, d, where)


@dataclass(frozen=True)
class Stall:
    """One painted parking space; a car parks at its centre facing `heading_deg` (nose in)."""

    e: float
    n: float
    heading_deg: float
    length_m: float = 5.5
    width_m: float = 2.7


@dataclass(frozen=True)
class Road:
    """A road as a centre polyline; `lanes` sets the lane markings painted on it."""

    points: tuple[Point, ...]
    width_m: float
    lanes: int


@dataclass(frozen=True)
class ParkingLot:
    """A paved rectangle (centre, size, rotation) and the stalls painted on it."""

    center: Point
    size: Point
    angle_deg: float
    stalls: tuple[Stall, ...]

    def corners(self) -> np.ndarray:
        return rect_corners(self.center, self.size, self.angle_deg)


@dataclass(frozen=True)
class Building:
    """A flat-roofed building footprint; its height sets the length of its shadow."""

    polygon: tuple[Point, ...]
    height_m: float
    roof: str  # "gravel" | "membrane" | "metal"
    hvac: tuple[Point, ...] = ()


@dataclass(frozen=True)
class Tree:
    e: float
    n: float
    radius_m: float
    height_m: float


@dataclass(frozen=True)
class Scene:
    """The static part of the world, shared by the flight day and the reference-map day."""

    width_m: float
    height_m: float
    roads: tuple[Road, ...]
    lots: tuple[ParkingLot, ...]
    buildings: tuple[Building, ...]
    trees: tuple[Tree, ...]
    driveways: tuple[Road, ...] = field(default=())

    @property
    def stalls(self) -> list[Stall]:
        return [s for lot in self.lots for s in lot.stalls]


def axes(angle_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """Unit vectors along (u) and across (v) a block oriented `angle_deg` from east, counter-clockwise."""
    a = math.radians(angle_deg)
    return np.array([math.cos(a), math.sin(a)]), np.array([-math.sin(a), math.cos(a)])


def heading_of(direction: Sequence[float]) -> float:
    """Car heading (clockwise from north) of an east/north direction vector."""
    return math.degrees(math.atan2(direction[0], direction[1])) % 360.0


def rect_corners(center: Point | np.ndarray, size: Point, angle_deg: float) -> np.ndarray:
    """Corners (4, 2) of a rectangle whose `size[0]` side runs along `angle_deg` (from east, CCW)."""
    u, v = axes(angle_deg)
    u, v = u * size[0] / 2, v * size[1] / 2
    c = np.asarray(center, dtype=float)
    return np.array([c - u - v, c + u - v, c + u + v, c - u + v])


def sample_car(rng: np.random.Generator, car_id: int, stall: Stall) -> Car:
    """A car of a realistic body type and colour parked in `stall` (nose in or backed in)."""
    kinds = list(CAR_KINDS)
    kind = kinds[rng.choice(len(kinds), p=_normalised([CAR_KINDS[k][0] for k in kinds]))]
    _, (l0, l1), (w0, w1), height = CAR_KINDS[kind]
    colors = list(CAR_COLORS)
    color = colors[rng.choice(len(colors), p=_normalised([CAR_COLORS[c][0] for c in colors]))]
    base = np.asarray(CAR_COLORS[color][1], dtype=float)
    rgb = tuple(int(v) for v in np.clip(base * rng.uniform(0.92, 1.06) + rng.normal(0, 4, 3), 0, 255))
    heading = stall.heading_deg + (180.0 if rng.random() < 0.15 else 0.0) + rng.normal(0, 2.0)
    along = rng.normal(0, 0.15)
    across = rng.normal(0, 0.12)
    h = math.radians(stall.heading_deg)
    e = stall.e + along * math.sin(h) + across * math.cos(h)
    n = stall.n + along * math.cos(h) - across * math.sin(h)
    return Car(
        id=car_id, e=round(float(e), 3), n=round(float(n), 3), heading_deg=round(heading % 360.0, 2), kind=kind,
        length_m=round(rng.uniform(l0, l1), 2), width_m=round(rng.uniform(w0, w1), 2),
        height_m=height, color=color, rgb=rgb,
    )


def park_cars(rng: np.random.Generator, lots: tuple[ParkingLot, ...], occupancy: float) -> list[Car]:
    """Fill about `occupancy` of the stalls; lots fill unevenly, and front rows first, as real ones do."""
    stalls = []
    for lot in lots:
        share = float(np.clip(rng.normal(occupancy, 0.15), 0.05, 0.98))
        rows = np.array([round(_along_across(lot, s)[1], 1) for s in lot.stalls])
        depth_rank = np.argsort(np.argsort(np.abs(rows - rows.min())))  # near rows fill first
        bias = 1.0 - 0.5 * depth_rank / max(1, len(rows) - 1)
        p = np.clip(share * bias / bias.mean(), 0, 1)
        stalls += [s for s, take in zip(lot.stalls, rng.random(len(p)) < p) if take]
    return [sample_car(rng, i, s) for i, s in enumerate(stalls)]


def _along_across(lot: ParkingLot, stall: Stall) -> tuple[float, float]:
    a = math.radians(lot.angle_deg)
    de, dn = stall.e - lot.center[0], stall.n - lot.center[1]
    return de * math.cos(a) + dn * math.sin(a), -de * math.sin(a) + dn * math.cos(a)


def _normalised(weights: list[float]) -> np.ndarray:
    w = np.asarray(weights, dtype=float)
    return w / w.sum()


_STALL_L, _AISLE = 5.5, 7.0
_ROW_PAIR = 2 * _STALL_L + _AISLE  # two rows of stalls sharing one aisle
_LOT_MARGIN = 6.0                  # curb clearance, both sides together


def _lot_stalls(center: Point, size: Point, angle_deg: float, stall_w: float = 2.7,
                stall_l: float = _STALL_L, aisle: float = _AISLE) -> tuple[Stall, ...]:
    """Double-loaded rows of stalls across a lot: row, aisle, row, row, aisle, row, …

    Rows run along the lot's long side (`size[0]`, direction `angle_deg`); cars in a row
    face across it, alternately toward the aisle on either side.
    """
    a = math.radians(angle_deg)
    ux, uy = math.cos(a), math.sin(a)          # along the rows
    vx, vy = -math.sin(a), math.cos(a)         # across the rows
    margin = _LOT_MARGIN / 2
    n_stalls = int((size[0] - 2 * margin) // stall_w)
    module = 2 * stall_l + aisle                # a row pair sharing one aisle
    n_modules = max(1, int((size[1] - 2 * margin + 1e-6) // module))
    used = n_modules * module
    stalls = []
    for m in range(n_modules):
        base = -used / 2 + m * module
        for offset, faces_plus_v in ((stall_l / 2, False), (stall_l + aisle + stall_l / 2, True)):
            off_v = base + offset
            # a nose-in car faces away from the aisle it drove in from
            heading = heading_of((vx, vy) if faces_plus_v else (-vx, -vy))
            for i in range(n_stalls):
                off_u = (i - (n_stalls - 1) / 2) * stall_w
                e = center[0] + off_u * ux + off_v * vx
                n = center[1] + off_u * uy + off_v * vy
                stalls.append(Stall(round(e, 3), round(n, 3), round(heading, 3), stall_l, stall_w))
    return tuple(stalls)


# ---------------------------------------------------------------- random patches (CarNet's training scenes)
# Pieces of a small random suburb patch at any orientation; `keyregion.bench.training` lays them out.

def stall_rows(rng: np.random.Generator, centre: np.ndarray, theta: float, length: float, pairs: int,
               half_extent: float) -> tuple[Stall, ...]:
    """Double-loaded stall rows of random size along the block's u axis, sometimes angled, kept near the patch."""
    u, v = axes(theta)
    stall_w, stall_l, aisle = rng.uniform(2.4, 3.1), rng.uniform(4.9, 6.0), rng.uniform(5.5, 8.0)
    slant = rng.choice([0.0, rng.uniform(25, 40)]) if rng.random() < 0.2 else 0.0
    pitch = stall_w / math.cos(math.radians(slant))
    module = 2 * stall_l + aisle
    stalls = []
    for m in range(pairs):
        base = -pairs * module / 2 + m * module
        for offset, sign in ((stall_l / 2, -1.0), (stall_l + aisle + stall_l / 2, 1.0)):
            facing = sign * (v * math.cos(math.radians(slant)) + u * math.sin(math.radians(slant)))
            for i in range(int(length // pitch)):
                p = centre + (i - (length // pitch - 1) / 2) * pitch * u + (base + offset) * v
                if np.all(np.abs(p) < half_extent + 3):
                    stalls.append(Stall(round(float(p[0]), 3), round(float(p[1]), 3), round(heading_of(facing), 2),
                                        round(stall_l, 2), round(stall_w, 2)))
    return tuple(stalls)


def scattered_cars(rng: np.random.Generator, centre: np.ndarray, u: np.ndarray, v: np.ndarray,
                   half_u: float, half_v: float, count: int) -> list[Car]:
    """Cars at any heading on open pavement (unmarked lots, depots), never overlapping each other."""
    cars: list[Car] = []
    for _ in range(count * 4):
        if len(cars) == count:
            break
        p = centre + rng.uniform(-half_u, half_u) * u + rng.uniform(-half_v, half_v) * v
        if all(math.hypot(p[0] - c.e, p[1] - c.n) > 5.6 for c in cars):
            cars.append(sample_car(rng, len(cars), Stall(float(p[0]), float(p[1]), float(rng.uniform(0, 360)))))
    return cars


def road_cars(rng: np.random.Generator, centre: np.ndarray, u: np.ndarray, v: np.ndarray, width: float,
              lanes: int, half_extent: float) -> list[Car]:
    """Traffic in the lanes (both directions); sometimes the outer lanes are curbside parking instead."""
    cars: list[Car] = []
    lane_w = width / lanes
    parked_outer = rng.random() < 0.3
    reach = half_extent * 1.5
    for k in range(lanes):
        direction = 1.0 if k >= lanes / 2 else -1.0
        parked = parked_outer and k in (0, lanes - 1)
        offset = -width / 2 + (k + 0.5) * lane_w + (0.25 * direction if parked else 0.0)
        density = rng.uniform(0.5, 1.0) if parked else rng.uniform(0.0, 1.0)
        s = -reach + rng.uniform(0, 10)
        while s < reach:
            if rng.random() < density:
                p = centre + s * u + offset * v
                cars.append(sample_car(rng, len(cars), Stall(float(p[0]), float(p[1]), heading_of(direction * u))))
            s += (rng.uniform(5.8, 8.0) if parked else rng.uniform(6.0, 9.0) + rng.exponential(6.0))
    return [c for c in cars if abs(c.e) < half_extent + 3 and abs(c.n) < half_extent + 3]


def generate_scene(rng: np.random.Generator, width_m: float = 500.0, height_m: float = 500.0) -> Scene:
    """A grid of arterial roads with commercial parcels (building + parking lot) between them."""
    hw, hh = width_m / 2, height_m / 2
    ew_n = rng.uniform(-0.15, 0.15) * height_m      # east-west arterial
    ns_e = rng.uniform(-0.15, 0.15) * width_m       # north-south arterial
    roads = [
        Road(((-hw - 20, ew_n), (hw + 20, ew_n)), 15.0, 4),
        Road(((ns_e, -hh - 20), (ns_e, hh + 20)), 11.0, 2),
    ]
    # a local collector road in each half, so parcels are not all the same shape
    side_n = ew_n + rng.choice([-1, 1]) * rng.uniform(0.28, 0.36) * height_m
    roads.append(Road(((-hw - 20, side_n), (hw + 20, side_n)), 8.0, 2))
    lots: list[ParkingLot] = []
    buildings: list[Building] = []
    driveways: list[Road] = []
    occupied: list[np.ndarray] = []
    # quadrant cells between the roads; each gets one or two parcels
    n_edges = sorted([-hh, ew_n, side_n, hh])
    e_edges = [-hw, ns_e, hw]
    for i in range(len(n_edges) - 1):
        for j in range(len(e_edges) - 1):
            cell = (e_edges[j] + 12, n_edges[i] + 12, e_edges[j + 1] - 12, n_edges[i + 1] - 12)
            road_edges = (j > 0, i > 0, j < len(e_edges) - 2, i < len(n_edges) - 2)  # west, south, east, north
            _fill_cell(rng, cell, road_edges, lots, buildings, driveways, occupied)
    trees = _plant_trees(rng, width_m, height_m, roads, occupied)
    return Scene(width_m, height_m, tuple(roads), tuple(lots), tuple(buildings), tuple(trees), tuple(driveways))


def _fill_cell(rng, cell, road_edges, lots, buildings, driveways, occupied) -> None:
    """Line a cell's long sides with parcels (a building beside its parking lot) facing a road.

    `road_edges` says which of the cell's west, south, east, north edges is a road.
    """
    x0, y0, x1, y1 = cell
    w, h = x1 - x0, y1 - y0
    if min(w, h) < 40:
        return
    horizontal = w >= h
    length, depth = (w, h) if horizontal else (h, w)
    low, high = (road_edges[1], road_edges[3]) if horizontal else (road_edges[0], road_edges[2])
    sides = tuple(side for side, road in ((0, low), (1, high)) if road) or (0,)
    if depth < 110 and len(sides) == 2:
        sides = (int(rng.integers(2)),)
    band = depth / len(sides)
    n_parcels = 1 if length < 170 else 2
    slot = length / n_parcels
    for side in sides:
        def place(a: float, d: float) -> tuple[float, float]:
            """Cell-local (along the road, depth from the facing road) → east, north."""
            dd = d if side == 0 else depth - d
            return (x0 + a, y0 + dd) if horizontal else (x0 + dd, y0 + a)

        def extent(along: float, deep: float) -> tuple[float, float]:
            return (along, deep) if horizontal else (deep, along)

        for p in range(n_parcels):
            if rng.random() < 0.25:
                continue  # an empty parcel: lawn and trees
            # paved to a whole number of row pairs (row, aisle, row: 18 m), as lots are designed
            pairs = max(1, round((min(band - 8, rng.uniform(0.5, 0.8) * band, 52.0) - _LOT_MARGIN) / _ROW_PAIR))
            while pairs > 1 and _LOT_MARGIN + _ROW_PAIR * pairs > band - 8:
                pairs -= 1
            lot_depth = _LOT_MARGIN + _ROW_PAIR * pairs
            lot_len = min(slot * rng.uniform(0.45, 0.65), 75.0)
            bld_len = slot - lot_len - rng.uniform(6, 12)
            bld_depth = min(band - 10, rng.uniform(25, 55))
            lot_first = rng.random() < 0.5
            lot_a = p * slot + (lot_len / 2 if lot_first else slot - lot_len / 2)
            bld_a = p * slot + (lot_len + 8 + bld_len / 2 if lot_first else 2 + bld_len / 2)
            lot_center = tuple(float(v) for v in place(lot_a, 4 + lot_depth / 2))
            # rows run parallel to the road frontage
            size, angle = (lot_len, lot_depth), (0.0 if horizontal else 90.0)
            stalls = _lot_stalls(lot_center, size, angle)
            if stalls:
                lot = ParkingLot(lot_center, size, angle, stalls)
                lots.append(lot)
                occupied.append(lot.corners())
                driveways.append(Road((lot_center, place(lot_a, -10)), 7.0, 0))  # out to the road
            if bld_len > 15:
                bld_center = place(bld_a, 4 + bld_depth / 2)
                bld_size = extent(bld_len, bld_depth)
                corners = rect_corners(bld_center, bld_size, 0.0)
                hvac = tuple(
                    (float(bld_center[0] + rng.uniform(-0.35, 0.35) * bld_size[0]),
                     float(bld_center[1] + rng.uniform(-0.35, 0.35) * bld_size[1]))
                    for _ in range(int(rng.integers(2, 7)))
                )
                buildings.append(Building(
                    tuple((float(x), float(y)) for x, y in corners), float(rng.uniform(5, 14)),
                    str(rng.choice(["gravel", "membrane", "metal"], p=[0.45, 0.4, 0.15])), hvac,
                ))
                occupied.append(corners)


def _plant_trees(rng, width_m, height_m, roads, occupied) -> list[Tree]:
    """Street trees along the roads and clumps in the open grass, never on pavement or roofs."""
    from matplotlib.path import Path  # point-in-polygon without a heavier dependency

    blocked = [(Path(c), c) for c in occupied]
    candidates = []
    for road in roads:
        (xa, ya), (xb, yb) = road.points[0], road.points[-1]
        length = math.hypot(xb - xa, yb - ya)
        dx, dy = (xb - xa) / length, (yb - ya) / length
        for side in (-1, 1):
            off = road.width_m / 2 + 5.0
            for s in np.arange(0, length, rng.uniform(14, 22)):
                candidates.append((xa + dx * s - side * dy * off, ya + dy * s + side * dx * off, 2.5, 4.5))
    for _ in range(int(width_m * height_m / 900)):
        cx, cy = rng.uniform(-width_m / 2, width_m / 2), rng.uniform(-height_m / 2, height_m / 2)
        for _ in range(int(rng.integers(1, 6))):
            candidates.append((cx + rng.normal(0, 6), cy + rng.normal(0, 6), 2.0, 5.0))
    trees = []
    for x, y, r0, r1 in candidates:
        radius = float(rng.uniform(r0, r1))
        if abs(x) > width_m / 2 or abs(y) > height_m / 2:
            continue
        if any(path.contains_point((x, y)) or _dist_to_polygon((x, y), c) < radius + 1.0 for path, c in blocked):
            continue
        if any(_dist_to_segment((x, y), r.points[0], r.points[-1]) < r.width_m / 2 + radius + 1.5 for r in roads):
            continue
        trees.append(Tree(round(float(x), 2), round(float(y), 2), round(radius, 2), round(radius * 1.6 + 3, 2)))
    return trees


def _dist_to_polygon(p: Point, corners: np.ndarray) -> float:
    return min(_dist_to_segment(p, corners[i], corners[(i + 1) % len(corners)]) for i in range(len(corners)))


def _dist_to_segment(p: Point, a: Point, b: Point) -> float:
    pa, ba = np.subtract(p, a), np.subtract(b, a)
    t = float(np.clip(np.dot(pa, ba) / np.dot(ba, ba), 0, 1))
    return float(np.linalg.norm(pa - t * ba))


def scene_to_json(scene: Scene) -> dict:
    """Plain lists and numbers, so a world file is data anyone can read back."""
    return asdict(scene)


def scene_from_json(d: dict, where: str = "scene") -> Scene:
    """The layout `scene_to_json` wrote, checked field by field (a ValueError names `where`)."""
    return typed(Scene, d, where)
