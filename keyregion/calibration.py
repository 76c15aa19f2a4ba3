"""Telemetry self-calibration: the camera attitude nobody logged, recovered from the photos.

A consumer drone's photo log gives a good position (GNSS) and height, but the camera's
attitude only roughly: a DJI Mini 2 writes gimbal angles of 0.00 while its camera looks up
to 30° forward, and its true heading drifts ±13° from the airframe's `FlightYawDegree`.
Projected as nadir cameras, one ground point lands ~65 m apart in photos of two opposite
flight lines (ilkeston). Overlapping photos fix that: a point matched between two photos
must project to one ground point from both. So

1. pairs are chosen by the overlap of their nadir footprints (opposite-line pairs too);
2. each pair is matched with a keypoint engine chosen by name (SIFT by default, which is
   rotation-invariant: a southbound photo is turned 180° to a northbound one; an engine that
   is not describes each photo at its `frame_rotations_deg`), and a seeded RANSAC homography;
3. a flight line whose logged heading is half a turn off what its photos show is turned round
   (`turned_lines`: no prior toward the log could undo that);
4. with the GPS positions held fixed, the attitudes are refined by robust least squares on
   the ground distance between the two projections of every inlier, with a weak prior
   toward the logged heading and attitude, plus one global ground-height offset (the
   take-off point is not the ground level; for a nadir camera this is the same unknown as
   a focal-length scale, so only one of the two is fitted) with a prior toward the logged
   height that only a flight's own evidence overcomes.

Two attitude models are fitted — free heading, pitch and roll per frame, or a heading per
frame with one mount tilt per flight line — each on one half of every pair's inliers and
scored on the other half; the better one by that held-out figure is refitted on all. The
result is plain data (`Calibration`), and `Calibration.apply` turns it into refined
telemetry rows that `--georef telemetry` poses its cameras from — unless the result is
implausible or pointless (`Calibration.reason`: a ground more than `MAX_SCALE_CHANGE` of
the logged height away, logged poses that already agree to within the GPS's own noise, or a
held-out figure no better than theirs), when the logged poses are kept: self-calibration
must never make a flight worse than its log.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, replace

import cv2
import numpy as np
from scipy.optimize import least_squares
from scipy.sparse import lil_matrix

from .camera import (
    BODY_FROM_NADIR_CAMERA,
    Intrinsics,
    Pose,
    footprint,
    image_to_ground,
)
from .errors import InputError
from .flight import Flight, TelemetryRow
from .geo import angle_between_deg
from .matchers import MATCHERS, Features, Matcher, make_matcher
from .progress import bar as progress_bar
from .robust import fit_homography

MODELS = ("frame", "line")
MAX_SCALE_CHANGE = 0.2  # of the logged height: beyond it a fit is not used, see `Calibration.reason`
GPS_NOISE_M = 1.0  # logged poses that agree to better than this (held-out median) are left as they are
TURN_GAIN = 0.5  # a flight line's logged heading is turned round only where that halves the matches' disagreement
HORIZON_PENALTY_M = 1e6  # every residual of a trial pose that sees a matched point above the horizon


@dataclass(frozen=True)
class CalibrationConfig:
    """Knobs of the self-calibration, with why.

    `min_overlap` 0.1: a forward tilt of 20° moves the real footprint ~40 m from the nadir
    guess, so pairs are taken generously and the matcher decides. `ransac_m` 0.4: the RANSAC
    threshold in ground metres (turned into pixels by the logged height), which keeps roofs
    (a few metres of parallax between lines) out of the ground-plane inliers. The heading
    prior of 15° is weak against hundreds of matches but keeps a frame with few matches
    from spinning; pitch and roll have a still weaker 30° prior toward the log.
    `ground_sigma` 0.02: the ground offset's prior toward the logged height, as a share of
    it. Photos of lines flown both ways fix the ground to centimetres (ilkeston: +16.4 ±
    0.07 m, unmoved by this prior), while frames that move a few pixels each (uas-columbus)
    barely see it: there the free offset drifted 26 m for 1 cm of held-out residual, which
    kr-locate then refuses as a height 25 % off its barometer. `engine`
    names the keypoint engine photos are matched with (`keyregion.matchers.MATCHERS`), at
    most `max_features` per photo and seeded by `seed` where it draws random numbers.
    """

    min_overlap: float = 0.1
    max_features: int = 4000
    ransac_m: float = 0.4
    min_inliers: int = 30
    max_matches_per_pair: int = 300
    heading_sigma_deg: float = 15.0
    attitude_sigma_deg: float = 30.0
    max_angle_deg: float = 40.0
    ground_sigma: float = 0.02
    loss: str = "soft_l1"
    f_scale_m: float = 1.0
    models: tuple[str, ...] = MODELS
    seed: int = 0
    engine: str = "sift"

    def __post_init__(self) -> None:
        unknown = sorted(set(self.models) - set(MODELS))
        if unknown or not self.models:
            raise InputError(f"self-calibration models {unknown or '()'}: choose from {', '.join(MODELS)}")
        if self.engine not in MATCHERS:
            raise InputError(f"self-calibration matches photos with a keypoint engine, not {self.engine!r}: "
                             f"choose one of {', '.join(sorted(MATCHERS))}")

    def matcher(self) -> Matcher:
        """The engine photos are matched with, its random draws (SIFT's FLANN trees) seeded by `seed`."""
        seed = {"seed": self.seed} if "seed" in MATCHERS[self.engine].options() else {}
        return make_matcher(self.engine, **seed)


@dataclass(frozen=True)
class PairMatches:
    """Inlier pixel correspondences between frames `a` and `b` (telemetry row indices)."""

    a: int
    b: int
    uv_a: np.ndarray
    uv_b: np.ndarray

    def subset(self, index: np.ndarray | slice) -> PairMatches:
        return PairMatches(self.a, self.b, self.uv_a[index], self.uv_b[index])


@dataclass(frozen=True)
class Consistency:
    """Ground distance between the two projections of one matched point: median, p90 (m)."""

    matches: int
    median_m: float
    p90_m: float

    @classmethod
    def of(cls, distances: np.ndarray) -> Consistency:
        if len(distances) == 0:
            return cls(0, math.nan, math.nan)
        return cls(len(distances), float(np.median(distances)), float(np.percentile(distances, 90)))


@dataclass(frozen=True)
class Figures:
    """Consistency on opposite-direction pairs (adjacent lines flown the other way) and within lines."""

    opposite: Consistency
    within: Consistency


def figure_of_merit(f: Figures) -> float:
    """The figure a fit is judged by: the opposite-line median where there are such pairs (they
    see an attitude error twice over), else the same-direction one."""
    return f.opposite.median_m if f.opposite.matches else f.within.median_m


@dataclass(frozen=True)
class FrameAttitude:
    """One frame's refined camera attitude (degrees) and its own match disagreement (m)."""

    frame: int
    heading_deg: float
    pitch_deg: float
    roll_deg: float
    pairs: int
    matches: int
    before_median_m: float
    after_median_m: float


@dataclass(frozen=True)
class Calibration:
    """What self-calibration found: per-frame attitudes, the ground offset and the figures.

    `ground_offset_m` is how far the ground lies above the height reference of `alt_m`
    (for a nadir camera the same as a focal scale of `focal_scale`); its 1-sigma from the
    fit's covariance says whether it was determined at all, beside the prior's
    `ground_prior_sigma_m`. `logged_held_out` scores the logged poses on the held-out half,
    the figure a fit must beat to be used.
    """

    model: str
    frames: tuple[FrameAttitude, ...]
    ground_offset_m: float
    ground_offset_sigma_m: float
    focal_scale: float
    pairs: int
    opposite_pairs: int
    matches: int
    before: Figures
    after: Figures
    held_out: dict[str, Figures]
    logged_held_out: Figures
    ground_prior_sigma_m: float
    turned_frames: tuple[int, ...] = ()
    """Frames of the flight lines whose logged heading was half a turn off what their photos show
    (`turned_lines`): the fit started from their heading turned round."""
    photo_matches: tuple[PairMatches, ...] = field(default=(), repr=False, compare=False)
    """The inlier matches the fit was made from, `a` and `b` as frame numbers: kr-mosaic's alignment
    fits the frames to each other from the same matches instead of matching the photos again."""

    @property
    def reason(self) -> str:
        """Why the fit is not used ('' when it is). A ground far from the log means the GPS steps and
        the image motion disagree about scale (a wrong focal length, or a GPS track interpolated from
        a log), and kr-locate would later refuse every fix whose height is 25 % off its barometer.
        Logged poses that agree to within `GPS_NOISE_M` leave nothing the overlaps can tell from the
        GPS's own error, which the fit holds fixed and would turn into attitude (uas-columbus: 0.4 m
        "refined" to 0.05 m, while kr-locate's fixes moved from 0.1 m to 0.4 m off the log). A
        held-out figure no better than the log's means the fit learnt nothing the log lacked."""
        if abs(self.focal_scale - 1.0) > MAX_SCALE_CHANGE:
            return (f"it put the ground {self.ground_offset_m:+.1f} m from the logged height (focal scale "
                    f"{self.focal_scale:.2f}, outside {1 - MAX_SCALE_CHANGE:.2f}-{1 + MAX_SCALE_CHANGE:.2f}): the GPS "
                    f"steps and the image motion disagree by more than {MAX_SCALE_CHANGE:.0%}; check the camera's "
                    "focal length (flight.json)")
        fitted, logged = figure_of_merit(self.held_out[self.model]), figure_of_merit(self.logged_held_out)
        if logged < GPS_NOISE_M:
            return (f"the logged poses already agree to {logged:.2f} m on held-out matches (median), within the "
                    f"GPS's own noise ({GPS_NOISE_M:g} m), which the overlaps cannot tell from an attitude error")
        if not fitted < logged:
            return f"its held-out median {fitted:.2f} m is no better than the logged poses' {logged:.2f} m"
        return ""

    @property
    def used(self) -> bool:
        """Whether `apply` refines rows (else the logged poses stand)."""
        return not self.reason

    def apply(self, row: TelemetryRow) -> TelemetryRow:
        """A telemetry row with its refined attitude and height; as logged where the fit is not used
        or did not see the frame."""
        f = next((f for f in self.frames if f.frame == row.frame), None)
        if not self.used or f is None or row.alt_m is None:
            return row
        return replace(row, heading_deg=f.heading_deg, pitch_deg=f.pitch_deg, roll_deg=f.roll_deg,
                       alt_m=row.alt_m - self.ground_offset_m)

    @property
    def warnings(self) -> list[str]:
        """What kr-map warns of: a logged heading turned round, a fit not used."""
        turned = [f"frames {_ranges(self.turned_frames)}: the logged heading is half a turn off what the photos "
                  "show (a line flown backwards, or a log written the wrong way round); self-calibration turned it "
                  "round"] if self.turned_frames and self.used else []
        if self.used:
            return turned
        return [f"self-calibration not used, the logged poses are (as with --no-self-calibrate): {self.reason}"]

    def summary(self) -> dict:
        """JSON-ready figures for kr-map's summary."""
        def fig(f: Figures) -> dict:
            return {k: {key: round(v, 2) for key, v in c.items()} for k, c in asdict(f).items()}
        return {"used": self.used, "reason": self.reason, "model": self.model, "pairs": self.pairs,
                "opposite_pairs": self.opposite_pairs, "matches": self.matches, "frames": len(self.frames),
                "ground_offset_m": round(self.ground_offset_m, 2),
                "ground_offset_sigma_m": round(self.ground_offset_sigma_m, 3),
                "ground_prior_sigma_m": round(self.ground_prior_sigma_m, 2),
                "focal_scale": round(self.focal_scale, 3), "turned_frames": list(self.turned_frames),
                "before": fig(self.before), "after": fig(self.after),
                "held_out": {k: fig(v) for k, v in self.held_out.items()},
                "logged_held_out": fig(self.logged_held_out)}


# -- geometry (pure functions) ------------------------------------------------------------------

def flight_lines(headings_deg: Sequence[float]) -> np.ndarray:
    """A line number per frame: a new line starts where the heading turns by more than 90°."""
    lines = np.zeros(len(headings_deg), int)
    for i in range(1, len(headings_deg)):
        turn = angle_between_deg(headings_deg[i], headings_deg[i - 1])
        lines[i] = lines[i - 1] + (turn > 90.0)
    return lines


def is_opposite(heading_a: float, heading_b: float) -> bool:
    """Flown the other way: headings more than 90° apart."""
    return angle_between_deg(heading_a, heading_b) > 90.0


def quad_overlap(a: np.ndarray, b: np.ndarray) -> float:
    """Share of the smaller of two convex ground quadrilaterals (4, 2) that the other one covers."""
    qa, qb = a.astype(np.float32), b.astype(np.float32)
    inter, _ = cv2.intersectConvexConvex(qa, qb)
    return float(inter) / min(cv2.contourArea(qa), cv2.contourArea(qb))


def footprint_overlap(camera: Intrinsics, a: Pose, b: Pose) -> float:
    """Share of the smaller of two camera footprints that the other one covers."""
    return quad_overlap(footprint(camera, a), footprint(camera, b))


def overlapping_quads(quads: Sequence[np.ndarray], min_overlap: float) -> list[tuple[int, int]]:
    """Every pair (i < j) of ground quadrilaterals that overlap by at least `min_overlap`."""
    return [(i, j) for i in range(len(quads)) for j in range(i + 1, len(quads))
            if quad_overlap(quads[i], quads[j]) >= min_overlap]


def overlapping_pairs(camera: Intrinsics, poses: Sequence[Pose], min_overlap: float) -> list[tuple[int, int]]:
    """Every pair (i < j) whose footprints overlap by at least `min_overlap`."""
    return overlapping_quads([footprint(camera, p) for p in poses], min_overlap)


def match_distances(camera: Intrinsics, poses: Sequence[Pose], matches: Sequence[PairMatches]) -> list[np.ndarray]:
    """Per pair, the ground distance between the two projections of each match."""
    return [np.linalg.norm(image_to_ground(camera, poses[m.a], m.uv_a) - image_to_ground(camera, poses[m.b], m.uv_b),
                           axis=1) for m in matches]


def figures(camera: Intrinsics, poses: Sequence[Pose], matches: Sequence[PairMatches],
            sides: Sequence[Pose] | None = None) -> Figures:
    """The consistency figures of `poses`, split by opposite / same-direction pairs (by the
    headings of `sides`, default `poses`: which pairs were flown opposite ways does not change
    with the poses scored)."""
    dist = match_distances(camera, poses, matches)
    sides = poses if sides is None else sides
    opposite = [is_opposite(sides[m.a].heading_deg, sides[m.b].heading_deg) for m in matches]
    pick = lambda want: np.concatenate([d for d, o in zip(dist, opposite) if o == want] or [np.zeros(0)])
    return Figures(Consistency.of(pick(True)), Consistency.of(pick(False)))


# -- the fit ------------------------------------------------------------------------------------

@dataclass(frozen=True)
class _Layout:
    """Where each unknown sits in the parameter vector of one attitude model."""

    model: str
    n_frames: int
    lines: np.ndarray

    @property
    def size(self) -> int:
        per_frame = 3 if self.model == "frame" else 1
        extra = 0 if self.model == "frame" else int(self.lines.max()) + 1
        return per_frame * self.n_frames + extra + 1

    def columns(self, frame: int) -> list[int]:
        """The parameters frame `frame`'s pose depends on (the ground offset is the last)."""
        f = self.n_frames
        own = [frame, f + frame, 2 * f + frame] if self.model == "frame" else [frame, f + int(self.lines[frame])]
        return [*own, self.size - 1]

    def poses(self, x: np.ndarray, logged: Sequence[Pose]) -> list[Pose]:
        """The poses of parameter vector x: angle offsets from the log, height less the ground offset."""
        f, dz = self.n_frames, x[-1]
        out = []
        for k, p in enumerate(logged):
            if self.model == "frame":
                dh, dp, dr = x[k], x[f + k], x[2 * f + k]
            else:
                dh, dp, dr = x[k], x[f + int(self.lines[k])], 0.0
            out.append(replace(p, heading_deg=p.heading_deg + dh, pitch_deg=p.pitch_deg + dp,
                               roll_deg=p.roll_deg + dr, height_m=p.height_m - dz))
        return out

    def prior_sigmas(self, config: CalibrationConfig, ground_sigma_m: float) -> np.ndarray:
        """1-sigma of each unknown's prior toward the log: the angles', then the ground offset's."""
        sig = np.full(self.size, config.attitude_sigma_deg)
        sig[:self.n_frames] = config.heading_sigma_deg
        sig[-1] = ground_sigma_m
        return sig


def _observations(matches: Sequence[PairMatches]) -> tuple[np.ndarray, np.ndarray, int]:
    """All match points, side a then side b: frame per point, pixels, and the match count."""
    frames = np.concatenate([np.full(len(m.uv_a), m.a) for m in matches] + [np.full(len(m.uv_b), m.b) for m in matches])
    uv = np.concatenate([m.uv_a for m in matches] + [m.uv_b for m in matches]).reshape(-1, 2)
    return frames.astype(int), uv, len(uv) // 2


def ground_prior_sigma(config: CalibrationConfig, logged: Sequence[Pose]) -> float:
    """The ground offset prior's 1-sigma in metres: `ground_sigma` of the median logged height."""
    return config.ground_sigma * float(np.median([p.height_m for p in logged]))


def fit_attitudes(camera: Intrinsics, logged: Sequence[Pose], lines: np.ndarray, matches: Sequence[PairMatches],
                  model: str, config: CalibrationConfig = CalibrationConfig()) -> tuple[list[Pose], float, float]:
    """Refined poses, the ground offset (m) and its 1-sigma, with positions held fixed.

    Residuals: the east/north disagreement of each match's two projections (metres, robust
    loss), then each angle's and the ground offset's departure from the log over its prior
    sigma.
    """
    layout = _Layout(model, len(logged), np.asarray(lines, int))
    frames, uv, n = _observations(matches)
    groups = [(f, np.flatnonzero(frames == f)) for f in np.unique(frames)]
    sigmas = layout.prior_sigmas(config, ground_prior_sigma(config, logged))

    def residuals(x: np.ndarray) -> np.ndarray:
        poses = layout.poses(x, logged)
        ground = np.empty_like(uv)
        try:
            for f, idx in groups:
                ground[idx] = image_to_ground(camera, poses[f], uv[idx])
        except ValueError:  # a trial step tilted a matched point above the horizon: make it costly, so it is refused
            return np.full(2 * n + layout.size, HORIZON_PENALTY_M)
        return np.concatenate([(ground[:n] - ground[n:]).ravel(), x / sigmas])

    sparsity = lil_matrix((2 * n + layout.size, layout.size), dtype=int)
    for row, (fa, fb) in enumerate(zip(frames[:n], frames[n:])):
        cols = sorted(set(layout.columns(fa)) | set(layout.columns(fb)))
        sparsity[2 * row, cols] = 1
        sparsity[2 * row + 1, cols] = 1
    for k in range(layout.size):
        sparsity[2 * n + k, k] = 1
    bound = np.full(layout.size, config.max_angle_deg)
    bound[-1] = 0.5 * min(p.height_m for p in logged)
    fit = least_squares(residuals, np.zeros(layout.size), jac_sparsity=sparsity, bounds=(-bound, bound),
                        loss=config.loss, f_scale=config.f_scale_m, x_scale=1.0, method="trf")
    jac = fit.jac.toarray() if hasattr(fit.jac, "toarray") else fit.jac
    cov = np.linalg.pinv(jac.T @ jac) * (2 * fit.cost / max(len(fit.fun) - layout.size, 1))
    return layout.poses(fit.x, logged), float(fit.x[-1]), float(math.sqrt(max(cov[-1, -1], 0.0)))


def _ranges(frames: Sequence[int]) -> str:
    """Frame numbers as runs: 6-11, 14."""
    runs: list[list[int]] = []
    for f in sorted(frames):
        if runs and f == runs[-1][-1] + 1:
            runs[-1].append(f)
        else:
            runs.append([f])
    return ", ".join(f"{r[0]}-{r[-1]}" if len(r) > 1 else str(r[0]) for r in runs)


def turned_round(poses: Sequence[Pose], lines: np.ndarray, turned: Sequence[int]) -> list[Pose]:
    """The poses with the heading of every frame of the `turned` lines turned by half a turn."""
    return [replace(p, heading_deg=(p.heading_deg + 180.0) % 360.0) if lines[k] in turned else p
            for k, p in enumerate(poses)]


def turned_lines(camera: Intrinsics, logged: Sequence[Pose], lines: np.ndarray,
                 matches: Sequence[PairMatches]) -> list[int]:
    """The flight lines whose logged heading is half a turn off what their photos show.

    A drone flown backwards down a line, or a log that writes the airframe's yaw where the camera
    faced the other way (brighton-beach line 2: its XMP says south-west, its photos are oriented
    like the north-east lines'), puts every photo of the line upside down about its GPS point:
    ~30 m of disagreement that the fit's heading prior (and bounds) cannot undo. Turning such a
    line round brings the projections together at once; so, greedily, the line whose turn most
    lowers the median disagreement of all matches is turned while that at least halves it
    (`TURN_GAIN`). A line that is right only ever gets worse turned: its own photos then
    disagree by twice their baselines.
    """
    current = match_distances(camera, logged, matches)

    def with_turned(turned: Sequence[int]) -> list[np.ndarray]:
        """Every pair's distances with `turned` lines turned round: the pairs the last of them touches are
        projected again, the others' are `current`'s (a 30-line survey would otherwise project every match
        30 times a step)."""
        poses = turned_round(logged, lines, turned)
        touched = [i for i, m in enumerate(matches) if lines[m.a] == turned[-1] or lines[m.b] == turned[-1]]
        out = list(current)
        for i, d in zip(touched, match_distances(camera, poses, [matches[i] for i in touched])):
            out[i] = d
        return out

    def median(distances: list[np.ndarray]) -> float:
        return float(np.median(np.concatenate(distances)))

    matched = sorted({int(lines[k]) for m in matches for k in (m.a, m.b)})
    turned: list[int] = []
    best = median(current)
    while len(turned) < len(matched) - 1:   # all of them turned is the log again, upside down
        trials = {line: with_turned([*turned, line]) for line in matched if line not in turned}
        line = min(trials, key=lambda t: median(trials[t]))
        if not median(trials[line]) < TURN_GAIN * best:
            break
        turned.append(line)
        current, best = trials[line], median(trials[line])
    return sorted(turned)


def _halves(matches: Sequence[PairMatches]) -> tuple[list[PairMatches], list[PairMatches]]:
    """Every pair's inliers split alternately: one half to fit, the other to score."""
    return [m.subset(slice(0, None, 2)) for m in matches], [m.subset(slice(1, None, 2)) for m in matches]


def calibrate_matches(camera: Intrinsics, rows: Sequence[TelemetryRow], logged: Sequence[Pose],
                      matches: Sequence[PairMatches], config: CalibrationConfig = CalibrationConfig()) -> Calibration:
    """Self-calibration from given matches: pick the model by the held-out figure, refit on all.

    `rows[k]` and `logged[k]` are frame k's telemetry and its logged pose; a match's `a`
    and `b` index them.
    """
    if not matches:
        raise InputError("self-calibration needs at least one pair of overlapping, matched frames")
    lines = flight_lines([p.heading_deg for p in logged])
    turned = turned_lines(camera, logged, lines, matches)
    start = turned_round(logged, lines, turned)
    fit_half, test_half = _halves(matches)
    held_out = {model: figures(camera, fit_attitudes(camera, start, lines, fit_half, model, config)[0], test_half,
                               start) for model in config.models}
    model = min(config.models, key=lambda m: figure_of_merit(held_out[m]))
    poses, offset, sigma = fit_attitudes(camera, start, lines, matches, model, config)
    before_d, after_d = match_distances(camera, logged, matches), match_distances(camera, poses, matches)
    frames = []
    for k, p in enumerate(poses):
        mine = [i for i, m in enumerate(matches) if k in (m.a, m.b)]
        if not mine:
            continue
        med = lambda d, mine=mine: float(np.median(np.concatenate([d[i] for i in mine])))
        frames.append(FrameAttitude(rows[k].frame, float(p.heading_deg), float(p.pitch_deg), float(p.roll_deg), len(mine),
                                    sum(len(matches[i].uv_a) for i in mine), med(before_d), med(after_d)))
    alt = float(np.median([p.height_m for p in logged]))
    return Calibration(model, tuple(frames), offset, sigma, (alt - offset) / alt, len(matches),
                       sum(is_opposite(start[m.a].heading_deg, start[m.b].heading_deg) for m in matches),
                       sum(len(m.uv_a) for m in matches), figures(camera, logged, matches, start),
                       figures(camera, poses, matches, start), held_out, figures(camera, logged, test_half, start),
                       ground_prior_sigma(config, logged), tuple(rows[k].frame for k in range(len(rows))
                                                                 if lines[k] in turned),
                       tuple(PairMatches(rows[m.a].frame, rows[m.b].frame, m.uv_a, m.uv_b) for m in matches))


# -- images → matches ---------------------------------------------------------------------------

def match_pair(matcher: Matcher, fa: Features, fb: Features, a: int, b: int, ransac_px: float,
               config: CalibrationConfig) -> PairMatches | None:
    """The engine's matches between two frames' features, kept when a seeded RANSAC homography
    finds `min_inliers` (the strongest `max_matches_per_pair` inliers, in a fixed order)."""
    idx = matcher.match(fa, fb)
    if len(idx) < config.min_inliers:
        return None
    src, dst = fa.keypoints[idx[:, 0]], fb.keypoints[idx[:, 1]]
    hom, mask = fit_homography(src, dst, ransac_px, config.seed, max_iters=5000, confidence=0.995, method="ransac")
    if hom is None or int(mask.sum()) < config.min_inliers:
        return None
    keep = np.flatnonzero(mask)
    strength = np.minimum(fa.scores[idx[keep, 0]], fb.scores[idx[keep, 1]])
    keep = np.sort(keep[np.argsort(-strength, kind="stable")[:config.max_matches_per_pair]])
    return PairMatches(a, b, src[keep].astype(float), dst[keep].astype(float))


def match_frames(flight: Flight, rows: Sequence[TelemetryRow], pairs: Sequence[tuple[int, int]],
                 config: CalibrationConfig = CalibrationConfig(), progress: bool = False) -> list[PairMatches]:
    """Match the given pairs of frames (`rows[k]` is frame k of a pair); the RANSAC threshold
    is `ransac_m` at the lower of the two logged heights."""
    matcher = config.matcher()
    needed = sorted({k for pair in pairs for k in pair})
    features = {k: matcher.extract_turned(flight.read_frame(rows[k].frame), matcher.frame_rotations_deg,
                                          config.max_features)
                for k in progress_bar(needed, desc="describe", unit="frame", disable=not progress)}
    px = lambda a, b: max(config.ransac_m * flight.camera.fx / min(rows[a].alt_m, rows[b].alt_m), 1.0)
    found = (match_pair(matcher, features[a], features[b], a, b, px(a, b), config)
             for a, b in progress_bar(pairs, desc="match", unit="pair", disable=not progress))
    return [m for m in found if m is not None]


def find_matches(flight: Flight, rows: Sequence[TelemetryRow], poses: Sequence[Pose],
                 config: CalibrationConfig = CalibrationConfig()) -> list[PairMatches]:
    """Match every pair of frames whose logged footprints overlap (`rows[k]` is the frame of `poses[k]`)."""
    return match_frames(flight, rows, overlapping_pairs(flight.camera, poses, config.min_overlap), config)


def self_calibrate(flight: Flight, rows: Sequence[TelemetryRow], poses: Sequence[Pose],
                   config: CalibrationConfig = CalibrationConfig()) -> Calibration | None:
    """Self-calibrate the logged poses of a flight's frames `rows` from their overlaps (None: no pair matched)."""
    matches = find_matches(flight, rows, poses, config)
    return calibrate_matches(flight.camera, rows, poses, matches, config) if matches else None


# -- GPS-denied: the camera's tilt from the ground plane alone ----------------------------------

def ground_normal_in_camera(camera: Intrinsics, m: PairMatches) -> np.ndarray | None:
    """The ground's up direction in camera `a`'s axes, from the plane homography of a pair.

    H = K (R - t nᵀ/d) K⁻¹ holds the plane normal n; of OpenCV's decompositions the ones
    with every point in front of the camera are kept, and of those the one nearest a
    camera looking down (the other is tied to the translation). Needs no position at all.
    """
    hom, _ = cv2.findHomography(m.uv_a, m.uv_b, 0)
    if hom is None:
        return None
    _, _, _, normals = cv2.decomposeHomographyMat(hom, camera.K)
    rays = np.column_stack([m.uv_a, np.ones(len(m.uv_a))]) @ np.linalg.inv(camera.K).T
    front = [n.ravel() for n in normals if np.all(rays @ n.ravel() > 0)]
    if not front:
        return None
    n = max(front, key=lambda n: n[2] / np.linalg.norm(n))
    return -n / np.linalg.norm(n)  # n points away from the camera, toward the ground


def level_from_up(up_camera: np.ndarray) -> tuple[float, float]:
    """(pitch, roll) in degrees of the Pose whose camera sees the ground's up as `up_camera`
    (tilt 0): up in the body is (sin p, -cos p sin r, -cos p cos r)."""
    up_body = BODY_FROM_NADIR_CAMERA @ up_camera
    pitch = math.degrees(math.asin(float(np.clip(up_body[0], -1.0, 1.0))))
    return pitch, math.degrees(math.atan2(-up_body[1], -up_body[2]))


def level_from_overlaps(camera: Intrinsics, matches: Sequence[PairMatches]) -> dict[int, tuple[float, float]]:
    """Each matched frame's (pitch, roll) relative to the ground: the median over its pairs, each
    pair seen from both ends. For a GPS-denied flight whose camera attitude was not logged."""
    found: dict[int, list[tuple[float, float]]] = {}
    for m in matches:
        for k, pair in ((m.a, m), (m.b, PairMatches(m.b, m.a, m.uv_b, m.uv_a))):
            up = ground_normal_in_camera(camera, pair)
            if up is not None:
                found.setdefault(k, []).append(level_from_up(up))
    return {k: (float(np.median([p for p, _ in v])), float(np.median([r for _, r in v]))) for k, v in found.items()}


def levelled_rows(flight: Flight, config: CalibrationConfig = CalibrationConfig()) -> tuple[TelemetryRow, ...]:
    """The flight's telemetry with pitch and roll measured from the ground plane seen by each frame
    and its next two of the same direction (`level_from_overlaps`); lat/lon are not used."""
    rows = list(flight.telemetry)
    pairs = [(k, k + d) for d in (1, 2) for k in range(len(rows) - d)
             if None not in (rows[k].heading_deg, rows[k + d].heading_deg, rows[k].alt_m, rows[k + d].alt_m)
             and not is_opposite(rows[k].heading_deg, rows[k + d].heading_deg)]
    level = level_from_overlaps(flight.camera, match_frames(flight, rows, pairs, config))
    return tuple(replace(r, pitch_deg=level[k][0], roll_deg=level[k][1]) if k in level else r
                 for k, r in enumerate(rows))
