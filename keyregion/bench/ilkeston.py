"""ilkeston (real DJI Mini 2 photos): self-calibration consistency and key-region localization.

    kr-eval real OUT --only ilkeston

1. `kr-import photos` turns the 20 photos into a flight folder at 1600 px (~0.1 m/px, what
   the car detector was trained at).
2. `kr-map --georef telemetry` on all of them reports the self-calibration figures: the
   same ground point projected from two photos, before (nadir from GPS, rel_alt and
   flight_yaw) and after, in-sample and on held-out matches.
3. Every line of at least two photos is localized from a dictionary of all the other lines
   (`flights.py`: lat/lon blanked, height and heading kept, scored against the EXIF GPS).
   Line 2 is a single photo, taken on the turn from line 1 to line 3: it is mapped with the
   others but never localized (nothing to level it from, no track to filter).
"""

from __future__ import annotations

from pathlib import Path

from .flights import CrossLine, cross_line, import_flight
from .runner import kr

MAX_WIDTH = 1600  # 4000 px at ~110 m (fx 2667 px): 0.10 m/px


def _fmt(c: dict) -> str:
    return f"{c['median_m']:.2f} / {c['p90_m']:.2f} ({c['matches']})"


def calibration_lines(flight_dir: Path, work: Path) -> list[str]:
    """The consistency of one ground point seen from two photos, before and after self-calibration, as Markdown."""
    full = kr("kr-map", str(flight_dir), "--georef", "telemetry", "-o", str(work / "all.json"), "--overwrite")
    cal = full["self_calibration"]
    held = cal["held_out"][cal["model"]]
    lines = ["### ilkeston: self-calibration of the unlogged camera attitude", "",
             f"Commands: `kr-import photos ilkeston FLIGHT --max-width {MAX_WIDTH}`, "
             "`kr-map FLIGHT --georef telemetry -o all.json -q --json` (self-calibration is on by default). "
             f"{cal['pairs']} overlapping pairs matched ({cal['opposite_pairs']} between lines flown opposite ways), "
             f"{cal['matches']} inlier matches; model `{cal['model']}` (chosen by the held-out figure); "
             f"ground {cal['ground_offset_m']:+.1f} ± {cal['ground_offset_sigma_m']:.2f} m from the take-off "
             f"height (focal scale {cal['focal_scale']:.3f}).", "",
             "Distance between the two ground projections of one matched point, median / p90 m (matches):", "",
             "| pairs | nadir from GPS + rel_alt + flight_yaw | self-calibrated | held out (fit on half the inliers, "
             "scored on the other half) |",
             "|---|---|---|---|"]
    for key, name in (("opposite", "opposite lines"), ("within", "same direction")):
        lines.append(f"| {name} | {_fmt(cal['before'][key])} | {_fmt(cal['after'][key])} | {_fmt(held[key])} |")
    other = [m for m in cal["held_out"] if m != cal["model"]]
    return [*lines, "", *(f"Held out with the `{m}` model: opposite lines {_fmt(cal['held_out'][m]['opposite'])}."
                          for m in other), ""]


def ilkeston_parts(data: Path, work: Path) -> tuple[list[str], CrossLine]:
    """The self-calibration lines and the cross-line localization of every line from the others."""
    work.mkdir(parents=True, exist_ok=True)
    flight = import_flight(data, work / "flight", MAX_WIDTH)
    lines = calibration_lines(flight.root, work)
    return lines, cross_line("ilkeston", "every line localized from the others", flight, work,
                             [f"Photos imported at `--max-width {MAX_WIDTH}`. Line 2 is a single photo (taken on "
                              "the turn from line 1 to line 3): it is mapped with the others but never localized "
                              "(no photo of its own line to level it from, no track to filter)."])


def ilkeston_section(data: Path, work: Path) -> list:
    """The ilkeston check of `kr-eval real`: consistency before/after self-calibration, then localization."""
    lines, cross = ilkeston_parts(data, work)
    return [*lines, cross.table]
