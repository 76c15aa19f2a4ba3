"""The flight loop: every frame in order → detections → `Fix` → Kalman filter → track point.

It yields as it goes (MAVLink streams each point as it is made). The filter's time step is
the logged frame time. Only height and attitude are read from the telemetry; its lat/lon and
the flight's truth never reach the estimate.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from ..detection.sliced import Detection
from ..errors import InputError
from ..filtering import FilterConfig, Measurement, TrackFilter
from ..flight import Flight, TelemetryRow, frame_name
from ..geo import compass_turn
from ..progress import bar as progress_bar
from ..registration import COLD_START_HELP
from ..threads import per_frame_threads
from ..tracks import TrackPoint
from .localizers import Localizer, Prior
from .pose import Fix

if TYPE_CHECKING:
    from ..odometry import VisualOdometry

INIT_SIGMA_M = 50.0
"""1-sigma of a rough start position a person gives (`--init`): a guess from a map, not a fix."""

TURNED_COMPASS_FRAMES = 3
"""Frames whose only fit the compass refused half a turn away before kr-locate says the log may be turned round."""
TURNED_WITHIN_DEG = 30.0
"""How near half a turn from the compass such a fit must be."""

Detections = Callable[..., list[Detection]]
"""Frame file name, pixels and (where the source has `slicing`) a window → that frame's detections."""


@dataclass(frozen=True)
class FrameResult:
    """What one frame produced: the raw fix, the filtered track point, each stage's seconds, the
    detections the fix was made from, and the frame itself (for a consumer that draws it: drop
    it before keeping results, a flight's frames do not fit in memory)."""

    fix: Fix
    point: TrackPoint
    seconds: dict[str, float] = field(default_factory=dict)
    detections: tuple[Detection, ...] = ()
    image: np.ndarray | None = field(default=None, repr=False, compare=False)


def locate_flight(flight: Flight, localizer: Localizer, detections: Detections | None = None,
                  filter_config: FilterConfig | None = None, init_latlon: tuple[float, float] | None = None,
                  progress: bool = True, odometry: VisualOdometry | None = None) -> Iterator[FrameResult]:
    """Localize every frame in order and filter the fixes (see the module docstring).

    `init_latlon`, a rough start position the user gives, is the prior until the first lock;
    a localizer that `needs_prior` is refused without one (before any frame is read). With
    `odometry`, each frame's motion since the last one is fused too (`--mode fused`)."""
    return locate_frames(flight.read_ahead(flight.telemetry), localizer, detections, filter_config, init_latlon,
                         progress, total=len(flight.telemetry), odometry=odometry)


def locate_frames(frames: Iterable[tuple[TelemetryRow, np.ndarray]], localizer: Localizer,
                  detections: Detections | None = None, filter_config: FilterConfig | None = None,
                  init_latlon: tuple[float, float] | None = None, progress: bool = True,
                  total: int | None = None, odometry: VisualOdometry | None = None) -> Iterator[FrameResult]:
    """`locate_flight` over any source of (telemetry row, frame) pairs in time order: a flight
    folder read ahead, or a live stream (`total` None: the progress bar counts up)."""
    if localizer.needs_prior and init_latlon is None:
        raise InputError(COLD_START_HELP)
    init = None if init_latlon is None else Prior(tuple(map(float, localizer.frame.to_enu(*init_latlon))), INIT_SIGMA_M)
    return _frames(frames, localizer, detections, TrackFilter(filter_config), init, progress, total, odometry)


def _frames(frames: Iterable[tuple[TelemetryRow, np.ndarray]], localizer: Localizer, detections: Detections | None,
            track: TrackFilter, init: Prior | None, progress: bool, total: int | None,
            odometry: VisualOdometry | None) -> Iterator[FrameResult]:
    with per_frame_threads():   # see threads.py
        bar = progress_bar(frames, desc="kr-locate", unit="frame", total=total, disable=not progress)
        locked, status, heading, compass = 0, "nofix", None, None
        for row, image in bar:
            start = time.perf_counter()
            displacement = odometry.measure(image, row) if odometry is not None else None
            odometry_s = time.perf_counter() - start
            # at a turn a prior that kept the old heading put every car of the frame metres from where it is,
            # and the constant-velocity prediction itself lands metres off
            turn, compass = compass_turn(compass, row.heading_deg), row.heading_deg
            if odometry is not None and odometry.heading_deg is not None:
                heading = odometry.heading_deg   # this frame's, turned on from the last one's
            elif heading is not None:
                heading = (heading + turn) % 360.0
            near = track.predict(row.time_s, turn) if status in ("lock", "coast") else None
            if near is not None:
                prior = Prior(tuple(near[0]), math.sqrt(np.trace(near[1]) / 2), heading)
            else:
                prior = init if locked == 0 else None
            fix, dets, seconds = _locate(localizer, detections, frame_name(row.frame), image, row, prior)
            if odometry is not None:
                seconds["odometry"] = odometry_s
            start = time.perf_counter()
            measurement = Measurement(fix.e, fix.n, fix.sigma_m, fix.heading_deg, fix.trusted) if fix.ok else None
            state = track.step(row.time_s, measurement, displacement, turn)
            seconds["filter"] = time.perf_counter() - start
            if odometry is not None and state.accepted and math.isfinite(fix.heading_deg):
                odometry.anchor(fix.heading_deg)
            point = state.to_track_point(row.frame, localizer.frame, alt_m=row.alt_m if row.alt_m else
                                         (fix.height_m if fix.ok else None), matches=fix.matches, inliers=fix.inliers,
                                         sources=_sources(localizer, fix, state), reason=_reason(fix, state))
            status, heading = point.status, point.heading_deg
            locked += status == "lock"
            bar.set_postfix(locked=locked)
            yield FrameResult(fix, point, seconds, tuple(dets), image)


def _sources(localizer: Localizer, fix: Fix, state) -> str:
    """What the filter took in this frame, '+'-joined: the fix's kind and/or "odometry"."""
    kind = "keypoints" if fix.model.startswith("keypoints-") else localizer.source
    return "+".join([kind] * state.accepted + ["odometry"] * state.moved)


def _reason(fix: Fix, state) -> str:
    """Why the frame took no fix in (empty where one was accepted)."""
    if state.accepted:
        return ""
    if not fix.ok:
        return fix.reason or "no fix"
    if state.innovation_m is None:
        return "not taken in by the filter"
    return f"the filter's gate: {state.innovation_m:.1f} m from its prediction"


def _locate(localizer: Localizer, detections: Detections | None, name: str, image: np.ndarray, row, prior: Prior | None
            ) -> tuple[Fix, list[Detection], dict[str, float]]:
    """One frame's fix: detections in the localizer's focus window first, where it has one;
    a window that gives no fix is followed by the whole frame (re-acquisition, one more pass)."""
    slicing = getattr(detections, "slicing", None)
    window = localizer.focus(row, prior, slicing) if slicing is not None else None
    seconds: dict[str, float] = {}
    fix, dets = _attempt(localizer, detections, name, image, row, prior, window, seconds)
    if window is not None and not fix.ok:
        again: dict[str, float] = {}
        fix, dets = _attempt(localizer, detections, name, image, row, prior, None, again)
        seconds = {**seconds, **{k: seconds.get(k, 0.0) + v for k, v in again.items()}}
    return fix, dets, seconds


def _attempt(localizer: Localizer, detections: Detections | None, name: str, image: np.ndarray, row,
             prior: Prior | None, window, seconds: dict[str, float]) -> tuple[Fix, list[Detection]]:
    start = time.perf_counter()
    if detections is None:
        dets = []
    else:
        dets = detections(name, image) if window is None else detections(name, image, window)
    seconds["detect"] = time.perf_counter() - start
    return localizer.locate(image, dets, row, prior, seconds), dets


def compass_warnings(results: Sequence[FrameResult]) -> list[str]:
    """The line kr-locate warns with where, on `TURNED_COMPASS_FRAMES` frames or more, the compass alone
    refused a fit half a turn (within `TURNED_WITHIN_DEG`) from it. That is what a heading logged the wrong way round
    looks like (brighton-beach's reverse line: its XMP says south-west, its photos face north-east);
    the compass keeps guarding (a symmetric scene can fit turned round too), the user decides."""
    turned = [r.point.frame for r in results if r.fix.compass_off_deg > 180.0 - TURNED_WITHIN_DEG]
    if len(turned) < TURNED_COMPASS_FRAMES:
        return []
    return [f"{len(turned)} frames (from frame {turned[0]}) fitted the map half a turn from the logged heading and "
            "were refused for it: if the log's heading is wrong (a line flown backwards, a camera facing back), "
            "localize with --no-compass"]


def stage_seconds(results: Sequence[FrameResult]) -> dict[str, float]:
    """Median seconds per frame of each stage (detect, encode, match, pose, register, filter)."""
    stages: dict[str, list[float]] = {}
    for result in results:
        for name, value in result.seconds.items():
            stages.setdefault(name, []).append(value)
    return {name: round(float(np.median(v)), 4) for name, v in stages.items()}
