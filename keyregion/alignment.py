"""Frame alignment for kr-mosaic: the frames placed consistently with each other, GPS as a prior.

Telemetry places each photo by its own GPS fix, height and heading. Consumer GNSS wanders by
metres between photos taken minutes apart, and the logged height and focal length set every
footprint's size to within 10-20 %. Overlapping photos then disagree on where the ground is:
on brighton-beach a point seen by two photos came out 1-5 m apart (27 m where a line's yaw is
logged half a turn off), so the mosaic showed cars and road edges twice, and no line localized
against a mosaic of the others.

Here every placed frame gets a ground similarity (a turn and a shift about its footprint
centre, one scale for the whole flight) on top of its georeference, from the keypoints matched
between overlapping photos (self-calibration's, where it ran: `Calibration.photo_matches`), in two
steps:

1. **Turns**, averaged over the graph of matched pairs: each pair measures how far one frame
   is turned against the other; the turns that agree best with all pairs are found from a
   spanning tree and refined by least squares. That fixes them up to one common turn, which
   the compasses decide: each cluster of frames whose compasses agree proposes one, and the
   one whose step-2 fit meets best is kept (the GPS steps tell a line flown one way from one
   flown the other). A compass that is wrong for a whole line is overruled, even by 180
   degrees: on brighton-beach the reverse line's logged yaw (flight and gimbal alike) is turned
   half round against what its photos show (its clock is wrong too).
2. **Scale and shifts**: every keypoint matched between two overlapping frames must land on one
   ground point from both (`match_sigma_m`; a pair counts as at most `pair_matches` independent
   matches, since its matches share one model error), each frame's shift has the GPS's prior
   (`position_sigma_m`), and one scale corrects the logged height and focal length of the
   whole flight (brighton-beach: x0.88-x0.94 by split). The shifts are linear for a given scale, and the
   scale is searched; misfits count in the frames' own metres, or shrinking every frame would
   shrink every misfit and the fit would collapse toward a point.

The frames then fit each other to the matches' precision, while the flight as a whole stays
where the average of its GPS fixes puts it: alignment removes the GPS's noise between photos,
not the bias all of them share.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import numpy as np

from scipy.optimize import minimize_scalar

from .calibration import CalibrationConfig, Consistency, PairMatches, match_frames, overlapping_quads
from .camera import apply_homography
from .errors import InputError
from .flight import Flight, TelemetryRow
from .georeference import FrameGeoref
from .mosaic import frame_footprint


COMPASS_OVERRULED_DEG = 30.0  # kr-locate's own heading gate (RegistrarConfig.max_heading_error_deg)


@dataclass(frozen=True)
class AlignConfig:
    """Priors and robustness of the alignment; `matching` is how frames are paired and matched
    (`calibration.CalibrationConfig`: its engine, feature count, RANSAC in ground metres and
    minimum footprint overlap, shared with self-calibration)."""

    position_sigma_m: float = 3.0
    match_sigma_m: float = 0.3
    pair_matches: int = 20
    min_scale: float = 0.5
    max_scale: float = 2.0
    matching: CalibrationConfig = field(default_factory=CalibrationConfig)

    def __post_init__(self) -> None:
        if min(self.position_sigma_m, self.match_sigma_m) <= 0 or self.pair_matches < 1 \
                or not 0 < self.min_scale < 1 < self.max_scale:
            raise InputError("alignment sigmas must be > 0, pair_matches >= 1 and min_scale < 1 < max_scale")


@dataclass(frozen=True)
class FrameCorrection:
    """One frame's fitted correction: how far its footprint centre moved (m) and its turn (degrees,
    anticlockwise in east/north); the scale is the flight's (`Alignment.scale`)."""

    frame: int
    shift_m: float
    rotation_deg: float


@dataclass(frozen=True)
class Alignment:
    """The aligned georeferences, the flight's scale, and how far apart the two projections of each
    match were before and after (the seams' misfit)."""

    georefs: tuple[FrameGeoref, ...]
    corrections: tuple[FrameCorrection, ...]
    pairs: int
    matches: int
    before: Consistency
    after: Consistency
    scale: float = 1.0
    reason: str = ""  # why the fit was not used ('' if it was); the georeferences are then as given

    @property
    def overruled(self) -> list[int]:
        """Frames turned more than `COMPASS_OVERRULED_DEG` from their logged heading: their compass
        disagrees with what the overlapping photos show (a wrong yaw in the log)."""
        return [f.frame for f in self.corrections if abs(f.rotation_deg) > COMPASS_OVERRULED_DEG]

    def summary(self) -> dict:
        c = self.corrections
        return {"pairs": self.pairs, "matches": self.matches, "used": self.pairs > 0 and not self.reason,
                **({"reason": self.reason} if self.reason else {}), "compass_overruled": self.overruled,
                "misfit_before_m": {"median": round(self.before.median_m, 3), "p90": round(self.before.p90_m, 3)},
                "misfit_after_m": {"median": round(self.after.median_m, 3), "p90": round(self.after.p90_m, 3)},
                "median_shift_m": round(float(np.median([f.shift_m for f in c])), 3) if c else 0.0,
                "scale": round(self.scale, 4)}

    def line(self) -> str:
        """One line for a command's output."""
        s = self.summary()
        if not self.pairs:
            return "alignment: no overlapping frames matched, frames placed as georeferenced"
        if self.reason:
            return f"alignment not used ({self.reason}): frames placed as georeferenced"
        turned = self.overruled
        warn = (f"; the logged heading of {len(turned)} frame(s) ({', '.join(map(str, turned[:8]))}"
                f"{', …' if len(turned) > 8 else ''}) was overruled by their overlaps: check the log's yaw"
                if turned else "")
        return (f"alignment: {self.pairs} overlapping pairs, {self.matches} matches; matched points "
                f"{s['misfit_before_m']['median']:.2f} → {s['misfit_after_m']['median']:.2f} m apart (median); "
                f"frames moved {s['median_shift_m']:.2f} m, flight scaled ×{s['scale']:.3f}{warn}")


def _similarity(centre: np.ndarray, linear: np.ndarray, shift: np.ndarray) -> np.ndarray:
    """The 3×3 ground map g → centre + linear (g - centre) + shift."""
    out = np.eye(3)
    out[:2, :2] = linear
    out[:2, 2] = centre + shift - linear @ centre
    return out


def _wrap(rad: np.ndarray | float) -> np.ndarray | float:
    return (np.asarray(rad) + math.pi) % (2 * math.pi) - math.pi


def relative_turn(gi: np.ndarray, gj: np.ndarray) -> float:
    """The rotation (radians, anticlockwise) that best turns points `gj` onto `gi` about their centroids."""
    a, b = gi - gi.mean(axis=0), gj - gj.mean(axis=0)
    cross = float(np.sum(b[:, 0] * a[:, 1] - b[:, 1] * a[:, 0]))
    return math.atan2(cross, float(np.sum(b * a)))


def average_turns(n: int, turns: Sequence[tuple[int, int, float, float]]) -> tuple[np.ndarray, list[list[int]]]:
    """Each frame's rotation correction (radians) from pairwise turns (i, j, turn of j onto i, weight),
    so that correction_j - correction_i ≈ turn for every pair: a spanning tree from the best-connected
    frame, then a few rounds of wrapped least squares. Each connected part is fixed only up to a
    common offset (its root gets 0); the parts are returned too. Frames in no pair get 0."""
    theta, known = np.zeros(n), np.zeros(n, bool)
    edges: dict[int, list[tuple[int, float, float]]] = {k: [] for k in range(n)}
    for i, j, t, w in turns:
        edges[i].append((j, t, w))
        edges[j].append((i, -t, w))
    parts = []
    for root in sorted(range(n), key=lambda k: -sum(w for _, _, w in edges[k])):
        if known[root] or not edges[root]:
            continue
        part, queue = [root], [root]
        known[root] = True
        while queue:  # breadth first, strongest edges first
            k = queue.pop(0)
            for m, t, _ in sorted(edges[k], key=lambda e: -e[2]):
                if not known[m]:
                    theta[m], known[m] = theta[k] + t, True
                    part.append(m)
                    queue.append(m)
        index = {k: c for c, k in enumerate(part)}
        inner = [(index[i], index[j], t, w) for i, j, t, w in turns if i in index]
        for _ in range(3):
            normal = np.zeros((len(part), len(part)))
            normal[0, 0] = 1.0  # the gauge: the root does not move
            vector = np.zeros(len(part))
            for a, b, t, w in inner:
                r = float(_wrap(t - (theta[part[b]] - theta[part[a]])))
                normal[[a, b], [a, b]] += w
                normal[a, b] -= w
                normal[b, a] -= w
                vector[a] -= w * r
                vector[b] += w * r
            theta[part] += np.linalg.solve(normal, vector)
        parts.append(part)
    return theta, parts


def offset_candidates(angles: np.ndarray, tolerance_deg: float = 10.0) -> list[float]:
    """The common offsets (radians) worth trying for a part whose relative turns are `angles`: one
    per cluster of frames whose compasses agree with each other, most frames first (the frame's
    compass is right if the offset undoes its turn)."""
    tol = math.radians(tolerance_deg)
    wanted = np.asarray(_wrap(-np.asarray(angles)))
    found: list[tuple[int, float]] = []
    for a in wanted:
        if all(abs(float(_wrap(a - c))) > tol for _, c in found):
            near = wanted[np.abs(_wrap(wanted - a)) <= tol]
            found.append((len(near), float(_wrap(a + np.median(_wrap(near - a))))))
    return [c for _, c in sorted(found, key=lambda f: -f[0])]


def _shifts(k: float, n: int, pairs: Sequence[tuple[int, int, np.ndarray, np.ndarray, float]],
            config: AlignConfig) -> tuple[np.ndarray, float]:
    """The frames' shifts (N, 2) at flight scale `k`, and the fit's cost. A pair (i, j, mean offset
    between its frames' centres as the GPS places them, mean of its matches' turned in-frame offsets,
    weight) asks t_i - t_j = offset - k * mean; misfits count in the frames' own metres (over k):
    in ground metres, shrinking every frame would shrink every misfit, and the fit would collapse."""
    normal = np.eye(n) / config.position_sigma_m**2
    vector = np.zeros((n, 2))
    for i, j, offset, mean, w in pairs:
        w = w / k**2
        want = offset - k * mean
        normal[i, i] += w
        normal[j, j] += w
        normal[i, j] -= w
        normal[j, i] -= w
        vector[i] += w * want
        vector[j] -= w * want
    shifts = np.linalg.solve(normal, vector)
    cost = float(np.sum(shifts**2) / config.position_sigma_m**2)
    for i, j, offset, mean, w in pairs:
        cost += w / k**2 * float(np.sum((shifts[i] - shifts[j] - offset + k * mean) ** 2))
    return shifts, cost


def fit_corrections(centres: np.ndarray, matches: Sequence[tuple[int, int, np.ndarray, np.ndarray]],
                    turns: np.ndarray, config: AlignConfig = AlignConfig()) -> tuple[float, np.ndarray, float]:
    """The flight's scale and each frame's shift (N, 2) that make ground matches (frame i, frame j,
    ground points of i (M, 2), the same points of j) meet, with each frame turned by `turns`
    (radians) about its centre (`centres`, (N, 2)) and the shifts' GPS prior (see the module's
    docstring), and the fit's cost. The scale is searched over [`min_scale`, `max_scale`]; the shifts
    are linear."""
    pairs = []
    for i, j, gi, gj in matches:
        ri, rj = _rotation(turns[i]), _rotation(turns[j])
        mean = ((gi - centres[i]) @ ri.T - (gj - centres[j]) @ rj.T).mean(axis=0)
        pairs.append((i, j, centres[j] - centres[i], mean, min(len(gi), config.pair_matches) / config.match_sigma_m**2))
    n = len(centres)
    grid = np.exp(np.linspace(math.log(config.min_scale), math.log(config.max_scale), 61))
    costs = [_shifts(k, n, pairs, config)[1] for k in grid]
    best = int(np.argmin(costs))  # then refined inside the grid's best bracket
    bracket = (grid[max(best - 1, 0)], grid[min(best + 1, len(grid) - 1)])
    k = float(minimize_scalar(lambda k: _shifts(k, n, pairs, config)[1], bounds=bracket, method="bounded",
                              options={"xatol": 1e-5}).x)
    return (k, *_shifts(k, n, pairs, config))


def _rotation(rad: float) -> np.ndarray:
    c, s = math.cos(rad), math.sin(rad)
    return np.array([[c, -s], [s, c]])


def align_frames(flight: Flight, georefs: Sequence[FrameGeoref], rows: Sequence[TelemetryRow],
                 config: AlignConfig = AlignConfig(), progress: bool = False,
                 matches: Sequence[PairMatches] | None = None) -> Alignment:
    """`georefs` (one per row of `rows`, in the same order) with every placed frame corrected so that
    overlapping frames agree (see the module's docstring); frames that cannot be placed stay as they are.
    `matches` (their `a` and `b` frame numbers: `Calibration.photo_matches`) spares matching the photos
    again; without them, frames whose footprints overlap are matched here."""
    w, h = flight.camera.width, flight.camera.height
    footprints = {k: frame_footprint(g, w, h) for k, g in enumerate(georefs) if g.ok}
    placed = [k for k, quad in footprints.items() if quad is not None]
    none = Consistency.of(np.zeros(0))
    if len(placed) < 2:
        return Alignment(tuple(georefs), (), 0, 0, none, none)
    sub = [georefs[k] for k in placed]
    if matches is None:
        pairs = overlapping_quads([footprints[k] for k in placed], config.matching.min_overlap)
        found = match_frames(flight, [rows[k] for k in placed], pairs, config.matching, progress) if pairs else []
    else:
        index = {g.frame: i for i, g in enumerate(sub)}
        found = [PairMatches(index[m.a], index[m.b], m.uv_a, m.uv_b) for m in matches
                 if m.a in index and m.b in index]
    if not found:
        return Alignment(tuple(georefs), (), 0, 0, none, none)
    ground = [(m.a, m.b, sub[m.a].project(m.uv_a), sub[m.b].project(m.uv_b)) for m in found]
    centres = np.array([g.project(np.array([w / 2.0, h / 2.0])) for g in sub])
    turns, parts = average_turns(len(sub), [(i, j, relative_turn(gi, gj), float(len(gi)))
                                            for i, j, gi, gj in ground])
    for part in parts:
        # the part's offset: each cluster of agreeing compasses tried, and the one whose fit meets
        # best kept (GPS steps tell a line flown one way from one flown the other)
        relative = turns[part].copy()
        costs = {}
        for offset in offset_candidates(relative):
            turns[part] = _wrap(relative + offset)
            costs[offset] = fit_corrections(centres, ground, turns, config)[2]
        turns[part] = _wrap(relative + min(costs, key=costs.get))
    scale, shifts, _ = fit_corrections(centres, ground, turns, config)
    sims = [_similarity(c, scale * _rotation(t), d) for c, t, d in zip(centres, turns, shifts)]

    def misfit(transforms: Sequence[np.ndarray]) -> Consistency:
        d = [np.linalg.norm(apply_homography(transforms[i], gi) - apply_homography(transforms[j], gj), axis=1)
             for i, j, gi, gj in ground]
        return Consistency.of(np.concatenate(d))

    before, after = misfit([np.eye(3)] * len(sub)), misfit(sims)
    count = sum(len(m.uv_a) for m in found)
    reason = refusal(scale, before, after, config)
    if reason:  # never a worse mosaic than the log's
        return Alignment(tuple(georefs), (), len(found), count, before, before, reason=reason)
    aligned = list(georefs)
    for k, g, sim in zip(placed, sub, sims):
        hom = sim @ g.image_to_ground
        aligned[k] = replace(g, image_to_ground=hom / hom[2, 2])
    corrections = tuple(FrameCorrection(g.frame, float(np.hypot(*d)), math.degrees(t))
                        for g, t, d in zip(sub, turns, shifts))
    return Alignment(tuple(aligned), corrections, len(found), count, before, after, scale)


def refusal(scale: float, before: Consistency, after: Consistency, config: AlignConfig) -> str:
    """Why a fit is not used ('' if it is): its scale at the end of the searched range (the frames
    do not fit at any plausible scale), or matched points no closer than the log placed them."""
    if not config.min_scale * 1.02 < scale < config.max_scale / 1.02:
        return (f"the fitted scale ×{scale:.2f} is at the edge of the searched ×{config.min_scale:g}–"
                f"×{config.max_scale:g}: the overlaps fit no plausible height")
    if not after.median_m < before.median_m:
        return f"matched points came out no closer ({before.median_m:.2f} → {after.median_m:.2f} m apart)"
    return ""
