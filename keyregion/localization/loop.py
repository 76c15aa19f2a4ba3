"""The flight loop: every frame in order → detections → `Fix` → Kalman filter → track point.

It yields as it goes (MAVLink streams each point as it is made). The filter's time step is
the logged frame time. Only height and attitude are read from the telemetry; its lat/lon and
the flight's truth never reach the estimate.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field

import numpy as np

from ..detection.sliced import Detection
from ..errors import InputError
from ..filtering import FilterConfig, Measurement, TrackFilter
from ..flight import Flight, frame_name
from ..progress import bar as progress_bar
from ..registration import COLD_START_HELP
from ..tracks import TrackPoint
from .localizers import Localizer, Prior
from .pose import Fix

INIT_SIGMA_M = 50.0
"""1-sigma of a rough start position a person gives (`--init`): a guess from a map, not a fix."""

Detections = Callable[[str, np.ndarray | None], list[Detection]]


@dataclass(frozen=True)
class FrameResult:
    """What one frame produced: the raw fix, the filtered track point, and each stage's seconds."""

    fix: Fix
    point: TrackPoint
    seconds: dict[str, float] = field(default_factory=dict)


def locate_flight(flight: Flight, localizer: Localizer, detections: Detections | None = None,
                  filter_config: FilterConfig | None = None, init_latlon: tuple[float, float] | None = None,
                  progress: bool = True) -> Iterator[FrameResult]:
    """Localize every frame in order and filter the fixes (see the module docstring).

    `init_latlon`, a rough start position the user gives, is the prior until the first lock;
    a localizer that `needs_prior` is refused without one (before any frame is read)."""
    if localizer.needs_prior and init_latlon is None:
        raise InputError(COLD_START_HELP)
    init = None if init_latlon is None else Prior(tuple(map(float, localizer.frame.to_enu(*init_latlon))), INIT_SIGMA_M)
    return _frames(flight, localizer, detections, TrackFilter(filter_config), init, progress)


def _frames(flight: Flight, localizer: Localizer, detections: Detections | None, track: TrackFilter,
            init: Prior | None, progress: bool) -> Iterator[FrameResult]:
    bar = progress_bar(flight.telemetry, desc="kr-locate", unit="frame", disable=not progress)
    locked, status, heading = 0, "nofix", None
    for row in bar:
        image = flight.read_frame(row.frame)
        start = time.perf_counter()
        dets = detections(frame_name(row.frame), image) if detections is not None else []
        seconds = {"detect": time.perf_counter() - start}
        near = track.predict(row.time_s) if status in ("lock", "coast") else None
        if near is not None:
            prior = Prior(tuple(near[0]), math.sqrt(np.trace(near[1]) / 2), heading)
        else:
            prior = init if locked == 0 else None
        fix = localizer.locate(image, dets, row, prior, seconds)
        start = time.perf_counter()
        measurement = Measurement(fix.e, fix.n, fix.sigma_m, fix.heading_deg, fix.trusted) if fix.ok else None
        state = track.step(row.time_s, measurement)
        seconds["filter"] = time.perf_counter() - start
        point = state.to_track_point(row.frame, localizer.frame, alt_m=row.alt_m if row.alt_m else
                                     (fix.height_m if fix.ok else None), matches=fix.matches, inliers=fix.inliers)
        status, heading = point.status, point.heading_deg
        locked += status == "lock"
        bar.set_postfix(locked=locked)
        yield FrameResult(fix, point, seconds)


def stage_seconds(results: Sequence[FrameResult]) -> dict[str, float]:
    """Median seconds per frame of each stage (detect, encode, match, pose, register, filter)."""
    stages: dict[str, list[float]] = {}
    for result in results:
        for name, value in result.seconds.items():
            stages.setdefault(name, []).append(value)
    return {name: round(float(np.median(v)), 4) for name, v in stages.items()}
