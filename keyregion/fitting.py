"""The robust frame→map fit: its record (`Registration`), the seeded homography fit with its
similarity fallback (`HomographyFitter`) and the footprint geometry that sanity-checks it.

Its own module so that the fit is one piece both registrars compose, while `registration.py`
keeps the search (which views of the frame, which map windows), tracking and the factory.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

import cv2
import numpy as np

from .camera import apply_homography
from .geo import angle_between_deg
from .robust import fit_homography, fit_similarity

if TYPE_CHECKING:
    from .registration import RegistrarConfig


@dataclass(frozen=True)
class Registration:
    """One frame's registration. `homography` maps frame pixels to map pixels (None unless
    ok); `scale` is map px per frame px and `rotation_deg` the direction of the frame's +u axis
    in the map, clockwise (on a north-up map with a nadir camera it is the heading); `model`
    says what was fitted ("similarity" when too few inliers pinned a homography),
    `coverage` the share of the frame spanned by the inliers, and `compass_off_deg` how far the
    rotation is from the compass for a fit that passed every other check (NaN: no compass, or
    another check refused it), so a fit the compass alone refused can be told apart."""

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
    compass_off_deg: float = math.nan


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
class Expected:
    """What the flight says a registration should show, without GPS: the frame's scale (map px
    per frame px: the barometer's ground resolution over the map's, or the last fix's) and,
    where a compass gives one, the direction of the frame's +u axis in the map (`rotation_deg`
    of `Registration`; on a north-up map, the heading)."""

    scale: float
    rotation_deg: float | None = None


class HomographyFitter:
    """The robust frame→map fit and its sanity checks, which both registrars hold.

    A homography first; when that fails, a similarity (see `RegistrarConfig`). Every draw is
    seeded by `config.seed`, so a frame registers the same way whatever ran before.
    """

    def __init__(self, config: RegistrarConfig) -> None:
        self.config = config

    def fit(self, src: np.ndarray, dst: np.ndarray, expected: Expected, base: dict) -> Registration:
        """A model from frame pixels `src` to map pixels `dst` (N, 2), gated against `expected`;
        `base` holds the `Registration` fields the caller knows (mode, frame_size, level,
        feature counts)."""
        cfg = self.config
        base = {**base, "matches": len(src)}
        needed = max(4, min(cfg.min_inliers, cfg.min_similarity_inliers or cfg.min_inliers))
        if len(src) < needed:
            return Registration(False, f"{len(src)} matches < {needed}", **base)
        src, dst = np.asarray(src, np.float64), np.asarray(dst, np.float64)
        thr = cfg.ransac_threshold_px * 2.0**base["level"]
        hom, _ = fit_homography(src, dst, thr, cfg.seed, cfg.ransac_max_iters, cfg.ransac_confidence, cfg.ransac)
        reg = self._verify(hom, src, dst, thr, cfg.min_inliers, expected, base, "homography")
        if reg.ok or not cfg.min_similarity_inliers:
            return reg
        sim, _ = fit_similarity(src, dst, thr, cfg.seed, cfg.ransac_max_iters, cfg.ransac_confidence)
        sim = None if sim is None else np.vstack([sim, [0.0, 0.0, 1.0]])
        fallback = self._verify(sim, src, dst, thr, cfg.min_similarity_inliers, expected, base, "similarity")
        return fallback if fallback.ok else replace(reg, reason=f"{reg.reason}; similarity: {fallback.reason}")

    def _verify(self, hom: np.ndarray | None, src: np.ndarray, dst: np.ndarray, thr: float, min_inliers: int,
                expected: Expected, base: dict, model: str) -> Registration:
        """Count inliers of a fitted model and pass it through the gate; ok only if it passes."""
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
        scale, rotation = similarity_at(hom, w / 2.0, h / 2.0)
        hull = cv2.convexHull(src[inl].astype(np.float32))
        base.update(reprojection_rmse_px=float(np.sqrt(np.mean(err[inl] ** 2))), scale=scale, rotation_deg=rotation,
                    coverage=float(cv2.contourArea(hull)) / (w * h))
        # `gate_problem` in two steps: what passes every other check is told how far the compass is
        reason = gate_problem(hom, Registration(False, **base), replace(expected, rotation_deg=None), self.config)
        if not reason and expected.rotation_deg is not None:
            base["compass_off_deg"] = angle_between_deg(rotation, expected.rotation_deg)
            reason = compass_problem(rotation, expected, self.config)
        return Registration(not reason, reason, None if reason else hom, **base)


def better(a: Registration | None, b: Registration) -> Registration:
    """Prefer a registration that passed, then more inliers."""
    if a is None:
        return b
    return b if (b.ok, b.inliers) > (a.ok, a.inliers) else a


def jacobian_at(hom: np.ndarray, u: float, v: float) -> np.ndarray:
    """The 2x2 local affine part of H at frame pixel (u, v)."""
    p = hom @ np.array([u, v, 1.0])
    x, y = p[0] / p[2], p[1] / p[2]
    return np.array([[hom[0, 0] - x * hom[2, 0], hom[0, 1] - x * hom[2, 1]],
                     [hom[1, 0] - y * hom[2, 0], hom[1, 1] - y * hom[2, 1]]]) / p[2]


def similarity_at(hom: np.ndarray, u: float, v: float) -> tuple[float, float]:
    """Scale (sqrt |det J|) and +u-axis direction (deg, clockwise in the map) of H at (u, v)."""
    jac = jacobian_at(hom, u, v)
    return float(math.sqrt(abs(np.linalg.det(jac)))), float(math.degrees(math.atan2(jac[1, 0], jac[0, 0])) % 360.0)


def gate_problem(hom: np.ndarray, reg: Registration, expected: Expected, config: RegistrarConfig) -> str:
    """The per-frame quality gate: why a fitted model with its inliers counted (`reg`'s
    statistics) is no lock ('' if it is one). Every check of a registration is here, its
    limits in `RegistrarConfig`: enough of the matches agree (`min_inlier_ratio`) and span the
    frame (`min_coverage`, `min_track_coverage` when tracking), they agree closely
    (`max_rmse_px` at level 0), the local affine part is well conditioned (singular values
    within x`max_anisotropy`: 1/cos of the camera's tilt, x1.1 at 25 deg), the footprint is a
    camera view of the expected scale (`footprint_problem`) and turned as the compass says
    (`max_heading_error_deg`)."""
    cfg = config
    ratio = reg.inliers / max(reg.matches, 1)
    if ratio < cfg.min_inlier_ratio:
        return f"{reg.inliers} of {reg.matches} matches agree ({ratio:.1%} < {cfg.min_inlier_ratio:.1%})"
    min_coverage = cfg.min_coverage if reg.mode == "cold" else cfg.min_track_coverage
    if reg.coverage < min_coverage:
        return f"inliers span {reg.coverage:.0%} of the frame < {min_coverage:.0%}"
    max_rmse = cfg.max_rmse_px * 2.0**reg.level
    if reg.reprojection_rmse_px > max_rmse:
        return f"inliers reproject to {reg.reprojection_rmse_px:.1f} px RMS > {max_rmse:.1f}"
    w, h = reg.frame_size
    sv = np.linalg.svd(jacobian_at(hom, w / 2.0, h / 2.0), compute_uv=False)
    if not sv[1] > 0 or sv[0] / sv[1] > cfg.max_anisotropy:
        return f"homography is ill-conditioned (singular values {sv[0]:.3g} / {sv[1]:.3g})"
    reason = footprint_problem(hom, reg.frame_size, expected.scale, scale_tolerance=cfg.scale_tolerance,
                               max_aspect_change=cfg.max_aspect_change,
                               max_corner_deviation_deg=cfg.max_corner_deviation_deg)
    return reason or compass_problem(reg.rotation_deg, expected, cfg)


def compass_problem(rotation_deg: float, expected: Expected, config: RegistrarConfig) -> str:
    """Why a registration's rotation cannot be the frame's under the compass ('' if it can, or
    without a compass): more than `max_heading_error_deg` apart."""
    if expected.rotation_deg is None or config.max_heading_error_deg is None:
        return ""
    if angle_between_deg(rotation_deg, expected.rotation_deg) > config.max_heading_error_deg:
        return f"heading {rotation_deg:.0f} deg disagrees with the compass's {expected.rotation_deg:.0f} deg"
    return ""


def footprint_problem(hom: np.ndarray, frame_size: tuple[int, int], expected_scale: float, *,
                      scale_tolerance: float, max_aspect_change: float, max_corner_deviation_deg: float) -> str:
    """Why the projected frame quadrilateral cannot be a near-nadir footprint ('' if it can):
    in front of the camera, convex and unmirrored, its scale within x`scale_tolerance` of the
    expected one, its aspect within x`max_aspect_change` of the frame's and its corners within
    `max_corner_deviation_deg` of square."""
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
    tol = scale_tolerance
    if not expected_scale / tol <= scale <= expected_scale * tol:
        return f"footprint scale {scale:.3f} is not within x{tol} of the expected {expected_scale:.3f}"
    lengths = np.linalg.norm(edges, axis=1)
    aspect = (lengths[0] + lengths[2]) / (lengths[1] + lengths[3]) / (w / h)
    if not 1 / max_aspect_change <= aspect <= max_aspect_change:
        return f"footprint aspect changed x{aspect:.2f} (limit x{max_aspect_change})"
    cosines = np.sum(-np.roll(edges, 1, axis=0) * edges, axis=1) / (np.roll(lengths, 1) * lengths)
    deviation = np.max(np.abs(np.degrees(np.arccos(np.clip(cosines, -1, 1))) - 90.0))
    if deviation > max_corner_deviation_deg:
        return f"footprint corner off square by {deviation:.0f} deg (limit {max_corner_deviation_deg:.0f})"
    return ""


__all__ = ["Expected", "HomographyFitter", "Registration", "better", "compass_problem", "footprint_problem",
           "frame_center", "frame_to_map_points", "gate_problem", "jacobian_at", "similarity_at"]
