"""`--mode fused` against one source at a time, and what odometry does while every fix is withheld.

A withheld stretch is made by `Withheld`, a localizer that answers "withheld" for frames in a
time window and passes every other frame to the real one: the frames are still read, detected
and matched frame to frame, only the fixes are taken away (what a drone sees over a lake or a
field with no car), so the growth of the error is odometry's alone.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from ..detection import detection_source
from ..dictionary import IdentityDictionary
from ..flight import Flight, read_truth
from ..geo import ReferenceMap
from ..localization import FUSED, Fix, Localizer, build_localizer, locate_flight
from ..odometry import VisualOdometry
from ..tracks import TrackPoint, with_errors


class Withheld:
    """`inner`, except that frames from `start_s` for `seconds` get no fix."""

    def __init__(self, inner: Localizer, start_s: float, seconds: float) -> None:
        self.inner, self.start_s, self.end_s = inner, start_s, start_s + seconds
        self.frame, self.needs_prior, self.source = inner.frame, inner.needs_prior, inner.source

    @property
    def warnings(self) -> list[str]:
        return self.inner.warnings

    def focus(self, row, prior, slicing):
        return self.inner.focus(row, prior, slicing)

    def locate(self, image, detections, row, prior=None, times=None) -> Fix:
        if self.start_s <= row.time_s < self.end_s:
            return Fix(False, "withheld")
        return self.inner.locate(image, detections, row, prior, times)


@dataclass(frozen=True)
class Gap:
    """The error over a withheld stretch: at its last fix before, its worst inside, how many of
    its frames still had a position, and the growth (worst − before)."""

    before_m: float
    worst_m: float
    positioned: int
    frames: int

    @property
    def growth_m(self) -> float:
        return self.worst_m - self.before_m


def withheld_run(flight_path: Path, dictionary: Path, ref_map: Path, index: Path, start_s: float, seconds: float,
                 odometry: bool) -> tuple[list[TrackPoint], Gap]:
    """Flight `flight_path` localized with key-region + SIFT fallback (+ odometry), every fix
    withheld from `start_s` for `seconds`; its track against truth and the gap's errors."""
    flight = Flight.open(flight_path)
    localizer = build_localizer(FUSED, flight.camera, dictionary=IdentityDictionary.load(dictionary),
                                ref_map=ReferenceMap.open(ref_map), index=index)
    results = locate_flight(flight, Withheld(localizer, start_s, seconds), detection_source(flight.frame_names),
                            progress=False, odometry=VisualOdometry(flight.camera) if odometry else None)
    points = with_errors([r.point for r in results], read_truth(flight_path / "truth.csv"))
    inside = [p for p in points if start_s <= p.time_s < start_s + seconds]
    before = [p for p in points if p.time_s < start_s and p.error_m is not None]
    errors = [p.error_m for p in inside if p.error_m is not None]
    return points, Gap(before[-1].error_m if before else float("nan"), max(errors, default=float("nan")),
                       len(errors), len(inside))
