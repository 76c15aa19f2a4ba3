"""Flight paths over an area: a lawnmower for mapping, a loop and a meander for localization.

A path is a smooth polyline in the local east/north frame, flown at constant ground speed;
the vehicle's nose follows the path tangent, as a multirotor on an autopilot mission does.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

Area = tuple[float, float, float, float]  # e_min, n_min, e_max, n_max (m)

PATHS = ("lawnmower", "loop", "meander")


@dataclass(frozen=True)
class Path:
    """A densely sampled smooth path with its cumulative arc length."""

    points: np.ndarray  # (N, 2) east, north
    s: np.ndarray       # (N,) arc length from the start (m)

    @property
    def length_m(self) -> float:
        return float(self.s[-1])

    def at(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Positions (M, 2) and headings (deg, clockwise from north) at arc lengths `s`."""
        s = np.clip(np.asarray(s, dtype=float), 0.0, self.length_m)
        e = np.interp(s, self.s, self.points[:, 0])
        n = np.interp(s, self.s, self.points[:, 1])
        ds = 2.0  # heading from a short chord, so corner smoothing shows as a gradual turn
        e1 = np.interp(np.minimum(s + ds, self.length_m), self.s, self.points[:, 0])
        n1 = np.interp(np.minimum(s + ds, self.length_m), self.s, self.points[:, 1])
        e0 = np.interp(np.maximum(s - ds, 0.0), self.s, self.points[:, 0])
        n0 = np.interp(np.maximum(s - ds, 0.0), self.s, self.points[:, 1])
        heading = np.degrees(np.arctan2(e1 - e0, n1 - n0)) % 360.0
        return np.stack([e, n], axis=1), heading


def make_path(kind: str, area: Area, spacing_m: float, rng: np.random.Generator) -> Path:
    """The named path over `area`; `spacing_m` is the lawnmower's line spacing."""
    if kind == "lawnmower":
        waypoints = lawnmower_waypoints(area, spacing_m)
    elif kind == "loop":
        waypoints = loop_waypoints(area)
    elif kind == "meander":
        waypoints = meander_waypoints(area, rng)
    else:
        raise ValueError(f"unknown path {kind!r}; choose one of {', '.join(PATHS)}")
    return smooth_path(waypoints)


def lawnmower_waypoints(area: Area, spacing_m: float) -> np.ndarray:
    """Back-and-forth lines along the area's longer side, `spacing_m` apart."""
    e0, n0, e1, n1 = area
    along_east = (e1 - e0) >= (n1 - n0)
    lo, hi = (n0, n1) if along_east else (e0, e1)
    count = max(2, int(math.ceil((hi - lo) / spacing_m)) + 1)
    offsets = np.linspace(lo, hi, count)
    pts = []
    for i, off in enumerate(offsets):
        a, b = ((e0, e1) if along_east else (n0, n1))[:: 1 if i % 2 == 0 else -1]
        pts += [(a, off), (b, off)] if along_east else [(off, a), (off, b)]
    return np.asarray(pts, dtype=float)


def loop_waypoints(area: Area) -> np.ndarray:
    """A closed racetrack inset into the area, flown once clockwise."""
    e0, n0, e1, n1 = area
    ce, cn = (e0 + e1) / 2, (n0 + n1) / 2
    he, hn = (e1 - e0) * 0.38, (n1 - n0) * 0.38
    corners = [(ce - he, cn - hn), (ce - he, cn + hn), (ce + he, cn + hn), (ce + he, cn - hn)]
    return np.asarray(corners + corners[:1], dtype=float)


def meander_waypoints(area: Area, rng: np.random.Generator, count: int = 7) -> np.ndarray:
    """A wandering path through random waypoints that sweeps across the area from west to east."""
    e0, n0, e1, n1 = area
    es = np.linspace(e0, e1, count) + rng.uniform(-0.04, 0.04, count) * (e1 - e0)
    ns = n0 + (n1 - n0) * (0.5 + 0.42 * np.sin(np.linspace(0, 2.5 * np.pi, count) + rng.uniform(0, 2 * np.pi)))
    return np.stack([np.clip(es, e0, e1), np.clip(ns, n0, n1)], axis=1)


def smooth_path(waypoints: np.ndarray, turn_radius_m: float = 12.0, iterations: int = 4,
                step_m: float = 0.5) -> Path:
    """Round each corner within about `turn_radius_m` and resample at `step_m`.

    Chaikin corner cutting only bends where neighbouring segments are not collinear, so
    extra points `turn_radius_m` either side of each corner confine the rounding there.
    """
    pts = [np.asarray(waypoints[0], dtype=float)]
    for a, b in zip(waypoints[:-1], waypoints[1:]):
        a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
        d = min(turn_radius_m, np.linalg.norm(b - a) / 2) / max(np.linalg.norm(b - a), 1e-9)
        pts += [a + d * (b - a), b - d * (b - a), b]
    pts = np.asarray(pts)
    for _ in range(iterations):
        q = 0.75 * pts[:-1] + 0.25 * pts[1:]
        r = 0.25 * pts[:-1] + 0.75 * pts[1:]
        pts = np.vstack([pts[:1], np.stack([q, r], axis=1).reshape(-1, 2), pts[-1:]])
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    fine = np.arange(0.0, s[-1] + step_m, step_m)
    fine[-1] = min(fine[-1], s[-1])
    dense = np.stack([np.interp(fine, s, pts[:, 0]), np.interp(fine, s, pts[:, 1])], axis=1)
    return Path(dense, fine)
