"""ilkeston (real DJI Mini 2 photos): self-calibration consistency and key-region localization.

    kr-eval real OUT --only ilkeston

1. `kr-import photos` turns the 20 photos into a flight folder at 1600 px (~0.1 m/px, what
   the car detector was trained at).
2. `kr-map --georef telemetry` on all of them reports the self-calibration figures: the
   same ground point projected from two photos, before (nadir from GPS, rel_alt and
   flight_yaw) and after, in-sample and on held-out matches.
3. A dictionary is mapped from some lines and the photos of another line, flown the other
   way, are localized GPS-denied (lat/lon blanked, height and heading kept) and scored
   against their EXIF GPS.
"""

from __future__ import annotations

import shutil
from dataclasses import replace
from pathlib import Path

from ..calibration import flight_lines
from ..flight import (
    TELEMETRY_COLUMNS,
    TRUTH_COLUMNS,
    Flight,
    TruthRow,
    write_metadata,
    write_rows,
)
from .runner import kr

# (lines mapped, line localized), lines numbered 1-4 as in the data's README (line 2 is one photo)
SPLITS = (((1, 3), 4), ((3, 4), 1))


def split_tag(mapped: tuple[int, ...], target: int) -> str:
    """The file-name stem of one split's outputs (`<tag>_track.png`, …)."""
    return f"map{''.join(map(str, mapped))}_loc{target}"


def sub_flight(flight: Flight, frames: list[int], out: Path, gps: bool = True) -> Path:
    """A flight folder of some of `flight`'s frames (numbers kept); without `gps` its lat/lon are blanked."""
    shutil.rmtree(out, ignore_errors=True)
    (out / "frames").mkdir(parents=True)
    rows = [r for r in flight.telemetry if r.frame in frames]
    for r in rows:
        shutil.copy(flight.frame_path(r.frame), out / "frames")
    write_rows(out / "telemetry.csv", rows if gps else [replace(r, lat=None, lon=None) for r in rows],
               TELEMETRY_COLUMNS)
    write_metadata(out, flight.camera, flight.fps, flight.source, f"frames {frames} of {flight.root}")
    return out


def write_truth(flight: Flight, frames: list[int], path: Path) -> Path:
    """The logged GPS of `frames` as a truth file (the consumer GNSS is the only truth there is)."""
    rows = [TruthRow(r.frame, r.time_s, r.lat, r.lon, r.alt_m, r.heading_deg) for r in flight.telemetry
            if r.frame in frames]
    write_rows(path, rows, TRUTH_COLUMNS)
    return path


def line_frames(flight: Flight) -> dict[int, list[int]]:
    """Frames per flight line, lines numbered from 1 in flight order."""
    lines = flight_lines([r.heading_deg for r in flight.telemetry])
    out: dict[int, list[int]] = {}
    for row, line in zip(flight.telemetry, lines):
        out.setdefault(int(line) + 1, []).append(row.frame)
    return out


def _fmt(c: dict) -> str:
    return f"{c['median_m']:.2f} / {c['p90_m']:.2f} ({c['matches']})"


def ilkeston_section(data: Path, work: Path) -> list[str]:
    """The ilkeston figures as Markdown lines: consistency before/after self-calibration, then localization."""
    work.mkdir(parents=True, exist_ok=True)
    flight_dir = work / "flight"
    kr("kr-import", "photos", str(data), str(flight_dir), "--max-width", "1600", "--overwrite")
    flight = Flight.open(flight_dir)
    full = kr("kr-map", str(flight_dir), "--georef", "telemetry", "-o", str(work / "all.json"), "--overwrite")
    cal = full["self_calibration"]
    held = cal["held_out"][cal["model"]]
    lines = ["### ilkeston: self-calibration of the unlogged camera attitude", "",
             f"Commands: `kr-import photos ilkeston FLIGHT --max-width 1600`, "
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
    lines += ["", *(f"Held out with the `{m}` model: opposite lines {_fmt(cal['held_out'][m]['opposite'])}." for m in other),
              "", "### ilkeston: key-region localization of a line flown the other way", "",
              "Dictionary: `kr-map MAPLINES --georef telemetry -o dict.json -q --json`; localization: "
              "`kr-locate LOCLINE --dictionary dict.json --k 1 --level-from-overlaps --truth truth.csv -q --json` with "
              "LOCLINE's lat/lon blanked (height and heading kept), its pitch/roll measured GPS-free from the "
              "ground-plane homographies between its own consecutive photos (`--level-from-overlaps`), and "
              "truth = its EXIF GPS. `--k 1`: with ~2 sightings per identity, 3 of 5 neighbours never agree.", "",
              "| mapped lines | localized line | identities | frames | lock rate | median error m | mean error m |",
              "|---|---|---|---|---|---|---|"]
    by_line = line_frames(flight)
    for mapped, target in SPLITS:
        tag = split_tag(mapped, target)
        map_dir = sub_flight(flight, [f for line in mapped for f in by_line[line]], work / f"{tag}_map")
        loc_dir = sub_flight(flight, by_line[target], work / f"{tag}_loc", gps=False)
        truth = write_truth(flight, by_line[target], work / f"{tag}_truth.csv")
        dictionary = work / f"{tag}.json"
        mapped_summary = kr("kr-map", str(map_dir), "--georef", "telemetry", "-o", str(dictionary), "--overwrite")
        t = kr("kr-locate", str(loc_dir), "--dictionary", str(dictionary), "--k", "1", "--level-from-overlaps",
               "--truth", str(truth), "-o", str(work / f"{tag}_track.csv"), "--overwrite")
        lines.append(f"| {' + '.join(map(str, mapped))} | {target} | {mapped_summary['identities']} | {t['frames']} | "
                     f"{t['lock_rate']:.0%} | {t.get('median_error_m', float('nan')):.1f} | "
                     f"{t.get('mean_error_m', float('nan')):.1f} |")
    return [*lines, ""]

