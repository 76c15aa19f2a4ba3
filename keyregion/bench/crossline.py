"""Cross-line keypoint localization against a mosaic of the flight's own other lines: the first
end-to-end keypoint benchmark on real imagery (issue #14), run by `kr-eval real`:

    kr-eval real OUT --only ilkeston-keypoints,brighton-beach-keypoints

No real flight here comes with a reference map, so one is made the way a user without one
would make it (README, `kr-mosaic`):

1. `kr-import photos DATA FLIGHT --max-width N` (as the key-region checks import it);
2. per split, the other flight lines mosaicked (`keyregion.mosaic`) from their **telemetry**
   georeferencing, self-calibrated from overlapping photos: the mapping lines' EXIF GPS is
   used, as a mapping flight may (no GPS-free way to place them exists without a map);
3. the split's line localized in keypoint mode against that mosaic by each engine, through
   `build_localizer` / `locate_flight` as kr-locate runs it, its lat/lon blanked (height and
   heading kept) and cold-started over the whole mosaic: it never sees its own GPS;
4. scored afterwards against its EXIF GPS (`flights.py`: lock rate, median / p90 error, wrong
   locks over `WRONG_LOCK_M` counted apart) and timed per frame.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..alignment import align_frames
from ..calibration import CalibrationConfig
from ..flight import Flight, TruthRow
from ..geo import LocalFrame, ReferenceMap
from ..georeference import flight_georeferencer
from ..localization import build_localizer, locate_flight
from ..mosaic import MosaicConfig, build_mosaic, georeference_frames
from ..registration import RegistrarConfig
from ..plots import plot_track, save_png
from ..tracks import TrackPoint, with_errors
from .flights import (WRONG_LOCK_M, Score, Split, cross_line_splits, exif_max_width, flight_photo_lines,
                      import_flight, line_summary, photo_names, score_track, sub_flight)
from .ilkeston import MAX_WIDTH as ILKESTON_WIDTH
from .tables import Column, Table

ENGINES = {"sift": ("sift", None, None), "sift --track-mpx 0": ("sift", RegistrarConfig(track_max_mpx=None), None),
           "xfeat": ("xfeat", None, None), "lightglue": ("lightglue", None, None),
           "sift --no-compass": ("sift", None, Flight.without_compass),
           "sift --images-only": ("sift", None, Flight.images_only)}
"""Row label → (engine, its registrar's settings (None: kr-locate's defaults), what is dropped from the
line's log as kr-locate's flag drops it (None: only its lat/lon)). SIFT with the tracking budget of the
default and with every frame at the mosaic's resolution; `--no-compass` only where a log's yaw is known
to be wrong (brighton-beach); `--images-only`: no height, heading or attitude either, the cold start
without priors."""
DEFAULT_ENGINES = ("sift", "sift --track-mpx 0", "xfeat", "lightglue", "sift --images-only")


@dataclass(frozen=True)
class Offsets:
    """A track's errors split along and across the way its truth travels: per positioned frame
    (m; + ahead of the truth, + right of it), with the truth's median speed (m/s). An error that is
    all along-track, ahead, and grows with the speed is most likely the GPS fix's age at the
    exposure, not the localizer's."""

    along_m: tuple[float, ...] = ()
    across_m: tuple[float, ...] = ()
    speed_mps: float = float("nan")

    @property
    def median_along_m(self) -> float:
        return float(np.median(self.along_m)) if self.along_m else float("nan")

    @property
    def median_across_m(self) -> float:
        return float(np.median(self.across_m)) if self.across_m else float("nan")


def track_offsets(points: Sequence[TrackPoint], truth: Sequence[TruthRow]) -> Offsets:
    """`Offsets` of a track against its truth; the way of travel at a frame is that from the truth
    before it to the truth after it (never the logged heading, which may be wrong)."""
    rows = sorted(truth, key=lambda r: r.time_s)
    if len(rows) < 2:
        return Offsets()
    frame = LocalFrame(rows[0].lat, rows[0].lon)
    en = np.array([frame.to_enu(r.lat, r.lon) for r in rows], float)
    steps = np.linalg.norm(np.diff(en, axis=0), axis=1)
    dt = np.diff([r.time_s for r in rows])
    at = {r.frame: k for k, r in enumerate(rows)}
    along, across = [], []
    for p in points:
        k = at.get(p.frame)
        if k is None or not p.has_position:
            continue
        way = en[min(k + 1, len(rows) - 1)] - en[max(k - 1, 0)]
        way = way / np.linalg.norm(way)
        err = np.array(frame.to_enu(p.lat, p.lon)) - en[k]
        along.append(float(err @ way))
        across.append(float(err[0] * way[1] - err[1] * way[0]))
    return Offsets(tuple(along), tuple(across), float(np.median(steps[dt > 0] / dt[dt > 0])) if np.any(dt > 0)
                   else float("nan"))


@dataclass
class EngineRun:
    """One engine on one split: the scored track, its seconds per frame and its picture."""

    engine: str
    split: Split
    points: list[TrackPoint]
    seconds_per_frame: float
    index_s: float
    png: Path
    offsets: Offsets = Offsets()

    @property
    def score(self) -> Score:
        return score_track(self.points)


def line_mosaic(flight: Flight, frames: list[int], out: Path,
                config: MosaicConfig = MosaicConfig()) -> tuple[Path, dict]:
    """The mosaic GeoTIFF of some of `flight`'s frames, placed from their telemetry (self-calibrated)
    and aligned to each other as kr-mosaic does, and its preview PNG beside it; with the mosaic's
    summary (the alignment's under "alignment", the self-calibration's under "calibration")."""
    lines = Flight.open(sub_flight(flight, frames, out.with_suffix("")))
    georef = flight_georeferencer("telemetry", lines, calibrate=CalibrationConfig())
    alignment = align_frames(lines, georeference_frames(lines, georef), lines.telemetry,
                             matches=georef.calibration.photo_matches if georef.calibration else None)
    mosaic = build_mosaic(lines, alignment.georefs, georef.frame, config)
    path = mosaic.write(out, config.jpeg_quality)
    save_png(out.with_suffix(".png"), mosaic.preview())
    calibration = georef.calibration.summary() if georef.calibration else {"used": False}
    return path, {**mosaic.summary(), "alignment": alignment.summary(), "calibration": calibration}


def truth_of(flight: Flight, frames: Sequence[int]) -> list[TruthRow]:
    """The logged (EXIF) GPS of `frames`: the truth, read only after localizing."""
    return [TruthRow(r.frame, r.time_s, r.lat, r.lon, r.alt_m, r.heading_deg) for r in flight.telemetry
            if r.frame in frames]


def locate_line(label: str, target: Path, ref_map: ReferenceMap, truth: list[TruthRow], png: Path,
                split: Split) -> EngineRun:
    """Localize a GPS-blanked line against `ref_map` with one keypoint engine (`ENGINES[label]`), as
    kr-locate does."""
    engine, registrar, drop = ENGINES[label]
    flight = Flight.open(target) if drop is None else drop(Flight.open(target))
    start = time.perf_counter()
    localizer = build_localizer(engine, flight.camera, ref_map=ref_map, registrar=registrar)
    index_s = time.perf_counter() - start
    start = time.perf_counter()
    points = [r.point for r in locate_flight(flight, localizer, progress=False)]
    per_frame = (time.perf_counter() - start) / max(len(points), 1)
    points = with_errors(points, truth)
    plot_track(png, points, truth, ref_map)
    return EngineRun(label, split, points, per_frame, index_s, png, track_offsets(points, truth))


COLUMNS = [Column("engine"), Column("mosaic lines"), Column("localized line"), Column("frames"),
           Column("lock rate", ".0%"), Column(f"wrong locks (> {WRONG_LOCK_M:g} m) / locks"),
           Column("wrong-lock rate", ".0%"),
           Column("median error m", ".2f"), Column("p90 error m", ".2f"),
           Column("along-track m (+ ahead)", "+.2f"), Column("across-track m (+ right)", "+.2f"),
           Column("speed m/s", ".1f"), Column("s / frame", ".2f"), Column("map index s", ".1f")]


def engine_rows(runs: Sequence[EngineRun]) -> list[list]:
    """A row per engine and split, then each engine's frames of every split pooled."""
    rows = []
    for engine in dict.fromkeys(r.engine for r in runs):
        mine = [r for r in runs if r.engine == engine]
        for r in mine:
            s = r.score
            o = r.offsets
            rows.append([engine, " + ".join(map(str, r.split.mapped)), str(r.split.target), s.frames, s.lock_rate,
                         f"{s.wrong_locks} / {s.locked}", s.wrong_lock_rate, s.median_m, s.p90_m, o.median_along_m,
                         o.median_across_m, o.speed_mps, r.seconds_per_frame, r.index_s])
        if len(mine) > 1:
            s = score_track([p for r in mine for p in r.points])
            o = Offsets(sum((r.offsets.along_m for r in mine), ()), sum((r.offsets.across_m for r in mine), ()))
            frames = sum(len(r.points) for r in mine)
            rows.append([engine, "all splits", ", ".join(str(r.split.target) for r in mine), s.frames, s.lock_rate,
                         f"{s.wrong_locks} / {s.locked}", s.wrong_lock_rate, s.median_m, s.p90_m, o.median_along_m,
                         o.median_across_m, None, sum(r.seconds_per_frame * len(r.points) for r in mine) / frames,
                         None])
    return rows


def _slug(label: str) -> str:
    return "_".join(label.replace("-", " ").split())


def keypoint_cross_line(name: str, flight: Flight, work: Path, engines: Sequence[str] = DEFAULT_ENGINES,
                        targets: Sequence[int] | None = None,
                        notes: Sequence[str] = ()) -> tuple[Table, list[EngineRun]]:
    """Each target line (default: every line of at least two photos) localized by every engine against a
    mosaic of all the other lines; the table and the runs (tracks, pictures under `work`)."""
    work.mkdir(parents=True, exist_ok=True)
    lines = flight_photo_lines(flight)
    runs, mosaics = [], []
    for split in cross_line_splits(lines, targets):
        mapped = [f for line in split.mapped for f in lines[line]]
        path, summary = line_mosaic(flight, mapped, work / f"{split.tag}_mosaic.tif")
        fit = summary["alignment"]
        aligned = (f"aligned on {fit['pairs']} pairs: matched points {fit['misfit_before_m']['median']:.2f} → "
                   f"{fit['misfit_after_m']['median']:.2f} m apart, scale ×{fit['scale']:.3f}" if fit["used"]
                   else f"alignment not used ({fit.get('reason', 'no overlapping frames matched')})")
        cal = summary["calibration"]
        turned = sorted({line for line, frames in lines.items() for f in cal.get("turned_frames", []) if f in frames})
        turned = (f", the logged heading of line {' + '.join(map(str, turned))} turned round by the self-calibration"
                  if cal["used"] and turned else "")
        mosaics.append(f"lines {' + '.join(map(str, split.mapped))}: {summary['placed_frames']}/{summary['frames']} "
                       f"photos, {summary['width']}×{summary['height']} px at {summary['gsd_m']} m/px "
                       f"({summary['crs']}), {aligned}{turned}")
        target = sub_flight(flight, list(lines[split.target]), work / f"{split.tag}_loc", gps=False)
        truth = truth_of(flight, lines[split.target])
        ref_map = ReferenceMap.open(path)
        runs += [locate_line(label, target, ref_map, truth, work / f"{split.tag}_{_slug(label)}_track.png", split)
                 for label in engines]
    c = flight.camera
    protocol = ("Per split: the other lines mosaicked by `kr-mosaic MAPLINES --georef telemetry` (self-calibrated, "
                "then aligned to each other; **the mapping lines' EXIF GPS places them**, as a mapping flight's GPS "
                "may), then the line localized "
                "by `kr-locate LINE --mode ENGINE --map MOSAIC.tif` with its lat/lon blanked (height and heading "
                "kept; `--images-only` rows: the whole log dropped, the scale searched), cold-started over the "
                "whole mosaic (a lost frame re-acquired in widened windows, then by a cold start; every registration through the quality gate of `RegistrarConfig`), scored afterwards "
                "against its EXIF GPS (consumer GNSS, a few metres: errors below ~2 m are GPS-limited). Errors over "
                "the frames with a position (lock or coast); a wrong lock is a locked frame more than "
                f"{WRONG_LOCK_M:g} m off. Along- and across-track: the median of each frame's error split along and "
                "across the way its truth travels (from the GPS before it to the GPS after it), and the truth's "
                "median speed; an error that is all along-track, ahead, and grows with the speed is most likely the "
                "age of the GPS fix at the exposure, which no localizer can remove. s / frame: wall time of the "
                "localization loop over the line's frames on this machine (shared, so an upper bound), the map "
                "index built before it and timed apart.")
    table = Table(f"{name.replace('-', '_')}_keypoints", f"Real flight: {name}, keypoint localization against a "
                  "mosaic of its other lines", f"kr-eval real OUT --only {name}-keypoints", list(COLUMNS),
                  engine_rows(runs),
                  notes=[f"Frames {c.width}×{c.height} px. " + line_summary(lines, photo_names(flight)), *notes,
                         "Mosaics: " + "; ".join(mosaics) + ".", protocol])
    return table, runs


def ilkeston_keypoints(data: Path, work: Path) -> list:
    """The ilkeston lines, each localized by every keypoint engine against a mosaic of the others."""
    flight = import_flight(data, work / "flight", ILKESTON_WIDTH)
    table, _ = keypoint_cross_line("ilkeston", flight, work, notes=[
        f"Photos imported at `--max-width {ILKESTON_WIDTH}`; line 2 (one photo) is only ever mosaicked."])
    return [table]


def brighton_keypoints(data: Path, work: Path) -> list:
    """The brighton-beach lines, each localized by every keypoint engine against a mosaic of the others."""
    width, how = exif_max_width(data)
    flight = import_flight(data, work / "flight", width)
    table, _ = keypoint_cross_line("brighton-beach", flight, work, (*DEFAULT_ENGINES, "sift --no-compass"), notes=[
        f"Import width from the EXIF: {how}.",
        "Line 2's logged yaw (XMP flight and gimbal yaw alike) is half a turn off what its photos show. Where line 2 "
        "is mapped, kr-mosaic's self-calibration finds that from the overlaps and turns it round; where it is "
        "localized, kr-locate refuses every fit of it for its heading (its own photos cannot tell), and "
        "`sift --no-compass` is kr-locate with the logged heading ignored."])
    return [table]
