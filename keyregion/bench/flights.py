"""Cross-line key-region localization of a real photo survey, run the way a user runs it
(README, "Your own flight"), shared by the ilkeston and brighton-beach checks of `kr-eval real`:

1. `kr-import photos DATA FLIGHT --max-width N` (N puts the ground at about 0.1 m/px);
2. per split, `kr-map MAPLINES --georef telemetry` on some flight lines;
3. `kr-locate LOCLINE --dictionary … --k 1 --level-from-overlaps --truth …` on another line,
   its lat/lon blanked (height and heading kept);
4. scored against the photos' own EXIF GPS: lock rate, error, and the locks that are wrong
   (more than `WRONG_LOCK_M` off), counted on their own rather than folded into a mean.

Flight lines are read in photo-name order (the camera's counter), a new line where the heading
turns round, never from the capture clock: a camera clock can be wrong for a whole line.
"""

from __future__ import annotations

import math
import shutil
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from ..calibration import flight_lines
from ..flight import TELEMETRY_COLUMNS, TRUTH_COLUMNS, Flight, TruthRow, write_metadata, write_rows
from ..importers.common import PHOTO_SUFFIXES, image_folder
from ..importers.photos import photo_camera, read_photo
from ..tracks import TrackPoint, read_track_csv
from .runner import kr
from .tables import Column, Table

WRONG_LOCK_M = 10.0  # a lock this far from the EXIF GPS (a few metres good) is on the wrong cars
MIN_LINE_PHOTOS = 2  # a line is localized only with a neighbour to level from and a track to filter


def sub_flight(flight: Flight, frames: list[int], out: Path, gps: bool = True) -> Path:
    """A flight folder of some of `flight`'s frames (numbers and photo names kept); without `gps`
    its lat/lon are blanked."""
    shutil.rmtree(out, ignore_errors=True)
    (out / "frames").mkdir(parents=True)
    rows = [r for r in flight.telemetry if r.frame in frames]
    for r in rows:
        shutil.copy(flight.frame_path(r.frame), out / "frames")
    write_rows(out / "telemetry.csv", rows if gps else [replace(r, lat=None, lon=None) for r in rows],
               TELEMETRY_COLUMNS)
    kept = [f for f in flight.meta.get("frames", []) if f.get("frame") in frames]
    write_metadata(out, flight.camera, flight.fps, flight.source, f"frames {frames} of {flight.root}",
                   **({"frames": kept} if kept else {}))
    return out


def write_truth(flight: Flight, frames: list[int], path: Path) -> Path:
    """The logged GPS of `frames` as a truth file (the consumer GNSS is the only truth there is)."""
    rows = [TruthRow(r.frame, r.time_s, r.lat, r.lon, r.alt_m, r.heading_deg) for r in flight.telemetry
            if r.frame in frames]
    write_rows(path, rows, TRUTH_COLUMNS)
    return path


# -- flight lines and splits --------------------------------------------------------------------

def photo_names(flight: Flight) -> dict[int, str]:
    """Frame number → the photo's file name, from what `kr-import photos` wrote in flight.json
    (the frame number itself where it is not there)."""
    names = {int(f["frame"]): str(f["file"]) for f in flight.meta.get("frames", []) if f.get("file")}
    return {r.frame: names.get(r.frame, f"{r.frame:06d}") for r in flight.telemetry}


def photo_lines(names: Mapping[int, str], headings: Mapping[int, float]) -> dict[int, list[int]]:
    """Frames per flight line, lines numbered from 1: photos in name order, a new line where the
    heading turns by more than 90° (the capture time is never used)."""
    order = sorted(names, key=lambda f: (names[f], f))
    out: dict[int, list[int]] = {}
    for frame, line in zip(order, flight_lines([headings[f] for f in order])):
        out.setdefault(int(line) + 1, []).append(frame)
    return out


def flight_photo_lines(flight: Flight) -> dict[int, list[int]]:
    """`photo_lines` of an imported photo flight."""
    return photo_lines(photo_names(flight), {r.frame: r.heading_deg for r in flight.telemetry})


@dataclass(frozen=True)
class Split:
    """The lines mapped into one dictionary and the line localized from it."""

    mapped: tuple[int, ...]
    target: int

    @property
    def tag(self) -> str:
        """The file-name stem of the split's outputs (`<tag>_track.png`, …)."""
        return f"map{''.join(map(str, self.mapped))}_loc{self.target}"


def cross_line_splits(lines: Mapping[int, Sequence[int]], targets: Sequence[int] | None = None,
                      min_photos: int = MIN_LINE_PHOTOS) -> list[Split]:
    """Each target line (default: every line of at least `min_photos` photos) localized from all the
    other lines; a shorter line is only ever mapped."""
    chosen = [t for t in lines if len(lines[t]) >= min_photos] if targets is None else list(targets)
    return [Split(tuple(line for line in lines if line != t), t) for t in chosen]


# -- scoring ------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Score:
    """A localized line against its truth. Errors are over the frames with a position (lock or
    coast), as kr-locate reports them; wrong locks are locked frames more than `wrong_m` off."""

    frames: int
    locked: int
    wrong_locks: int
    errors_m: tuple[float, ...] = ()
    wrong_m: float = WRONG_LOCK_M

    @property
    def lock_rate(self) -> float:
        return self.locked / self.frames if self.frames else 0.0

    @property
    def wrong_lock_rate(self) -> float:
        """Wrong locks over locks (NaN without a lock: no lock is neither right nor wrong)."""
        return self.wrong_locks / self.locked if self.locked else math.nan

    @property
    def median_m(self) -> float:
        return float(np.median(self.errors_m)) if self.errors_m else math.nan

    @property
    def mean_m(self) -> float:
        return float(np.mean(self.errors_m)) if self.errors_m else math.nan

    @property
    def p90_m(self) -> float:
        return float(np.percentile(self.errors_m, 90)) if self.errors_m else math.nan


def score_track(points: Sequence[TrackPoint], wrong_m: float = WRONG_LOCK_M) -> Score:
    """Lock rate, errors and wrong locks of a scored track (kr-locate --truth fills `error_m`)."""
    locked = [p for p in points if p.status == "lock"]
    errors = tuple(float(p.error_m) for p in points if p.has_position and p.error_m is not None)
    wrong = sum(p.error_m is not None and p.error_m > wrong_m for p in locked)
    return Score(len(points), len(locked), wrong, errors, wrong_m)


# -- map these lines, locate that line, score it ------------------------------------------------

@dataclass
class LineRun:
    """One split as run: what was mapped, the localized line's track and its pictures."""

    split: Split
    mapped_photos: int
    identities: int
    points: list[TrackPoint]
    names: dict[int, str]  # frame → photo name
    track: Path
    warnings: list[str] = field(default_factory=list)
    chain_frames: int = 1  # kr-locate --chain-frames
    compass: bool = True  # False: kr-locate --no-compass

    @property
    def line(self) -> str:
        """The localized line as the table names it."""
        return str(self.split.target) + ("" if self.compass else " (--no-compass)")

    @property
    def score(self) -> Score:
        return score_track(self.points)

    @property
    def pictures(self) -> dict[str, Path]:
        """kr-locate's track over the identities and its error over time."""
        return {"track": self.track.with_suffix(".png"),
                "errors": self.track.with_name(self.track.stem + "_errors.png")}


def import_flight(data: Path, out: Path, max_width: int) -> Flight:
    """`kr-import photos DATA OUT --max-width N`, the user's first step (DATA or DATA/images)."""
    kr("kr-import", "photos", str(data), str(out), "--max-width", str(max_width), "--overwrite")
    return Flight.open(out)


CHAINS = (1, 3)  # kr-locate on its own photos one by one, and with the matches of the last 3 chained


def run_split(flight: Flight, lines: Mapping[int, Sequence[int]], split: Split, work: Path,
              chains: Sequence[int] = CHAINS, no_compass: bool = False) -> list[LineRun]:
    """Map the split's lines with `kr-map --georef telemetry`, localize its target line with its
    lat/lon blanked (`kr-locate --k 1 --level-from-overlaps`, once per `--chain-frames` of `chains`,
    and with `no_compass` once more photo by photo with `--no-compass`) and read back the scored tracks."""
    mapped = [f for line in split.mapped for f in lines[line]]
    target = list(lines[split.target])
    map_dir = sub_flight(flight, mapped, work / f"{split.tag}_map")
    loc_dir = sub_flight(flight, target, work / f"{split.tag}_loc", gps=False)
    truth = write_truth(flight, target, work / f"{split.tag}_truth.csv")
    dictionary = work / f"{split.tag}.json"
    m = kr("kr-map", str(map_dir), "--georef", "telemetry", "-o", str(dictionary), "--overwrite")
    runs = []
    for chain, compass in [*((c, True) for c in chains), *([(1, False)] if no_compass else [])]:
        stem = split.tag + ("" if chain == 1 else f"_chain{chain}") + ("" if compass else "_nocompass")
        track = work / f"{stem}_track.csv"
        t = kr("kr-locate", str(loc_dir), "--dictionary", str(dictionary), "--k", "1", "--level-from-overlaps",
               "--chain-frames", str(chain), "--truth", str(truth), "-o", str(track), "--overwrite",
               *([] if compass else ["--no-compass"]))
        runs.append(LineRun(split, len(mapped), int(m["identities"]), read_track_csv(track), photo_names(flight),
                            track, [*m.get("warnings", []), *t.get("warnings", [])], chain, compass))
    return runs


COLUMNS = [Column("mapped lines"), Column("localized line"), Column("frames chained"), Column("photos mapped / localized"),
           Column("identities"), Column("lock rate", ".0%"), Column(f"wrong locks (> {WRONG_LOCK_M:g} m) / locks"),
           Column("wrong-lock rate", ".0%"), Column("median error m", ".1f"), Column("mean error m", ".1f"),
           Column("p90 error m", ".1f")]


def score_row(mapped: str, target: str, chain: int, photos: str, identities: int | None, s: Score) -> list:
    return [mapped, target, chain, photos, identities, s.lock_rate, f"{s.wrong_locks} / {s.locked}", s.wrong_lock_rate,
            s.median_m, s.mean_m, s.p90_m]


def table_rows(runs: Sequence[LineRun]) -> list[list]:
    """A row per split and chain length, then (with more than one split) every localized frame pooled per
    chain length (and compass)."""
    rows = [score_row(" + ".join(map(str, r.split.mapped)), r.line, r.chain_frames,
                      f"{r.mapped_photos} / {len(r.points)}", r.identities, r.score) for r in runs]
    for chain, compass in dict.fromkeys((r.chain_frames, r.compass) for r in runs):
        same = [r for r in runs if (r.chain_frames, r.compass) == (chain, compass)]
        if len(same) > 1:
            pooled = score_track([p for r in same for p in r.points])
            rows.append(score_row("all splits", ", ".join(r.line for r in same), chain,
                                  f"— / {pooled.frames}", None, pooled))
    return rows


def per_photo(run: LineRun) -> str:
    """The localized line photo by photo: status, matches/inliers, error."""
    def one(p: TrackPoint) -> str:
        error = "" if p.error_m is None else f" {p.error_m:.1f} m"
        return f"{Path(run.names.get(p.frame, str(p.frame))).stem} {p.status} {p.matches}/{p.inliers}{error}"
    chained = f", {run.chain_frames} frames chained" if run.chain_frames > 1 else ""
    return (f"Line {run.line}{chained} photo by photo (status, matches/inliers, error): "
            + "; ".join(one(p) for p in run.points) + ".")


def localization_table(key: str, title: str, command: str, runs: Sequence[LineRun], notes: Sequence[str]) -> Table:
    """The split table of one data set, with the protocol, each line photo by photo and kr-locate's warnings."""
    warned = sorted({w for r in runs for w in r.warnings})
    return Table(key, title, command, list(COLUMNS), table_rows(runs),
                 notes=[*notes, PROTOCOL, *(per_photo(r) for r in runs), *(f"Warned: {w}" for w in warned)])


PROTOCOL = ("Per split: `kr-map MAPLINES --georef telemetry -o dict.json` (self-calibration on by default), then "
            "`kr-locate LOCLINE --dictionary dict.json --k 1 --level-from-overlaps --truth truth.csv` with LOCLINE's "
            "lat/lon blanked (height and heading kept; pitch/roll measured GPS-free from its own consecutive photos); "
            "truth = its EXIF GPS (consumer GNSS, a few metres). Lines are split in photo-name order where the "
            "heading turns round (never by the capture clock). Each line is localized photo by photo "
            "(`--chain-frames 1`) and with the matches of its last 3 photos chained into one pose by their "
            "photo-to-photo homographies (`--chain-frames 3`). Errors are over the frames with a position (lock "
            f"or coast), as kr-locate reports them; a wrong lock is a locked frame more than {WRONG_LOCK_M:g} m "
            "off, counted here and never hidden in a mean. `--k 1`: with ~2 sightings per identity, 3 of 5 "
            "neighbours never agree.")


def ground_m_per_px(flight: Flight) -> float:
    """The imported frames' ground resolution at the median logged height (nadir)."""
    return float(np.median([r.alt_m for r in flight.telemetry if r.alt_m is not None])) / flight.camera.fx


def max_width_for(width_px: int, fx_px: float, height_m: float, m_per_px: float = 0.1) -> int:
    """The --max-width (to 10 px) that puts a `width_px`-wide photo of focal `fx_px` at `m_per_px`
    from `height_m` above the ground."""
    return int(round(width_px * height_m / fx_px / m_per_px, -1))


def exif_max_width(images: Path, m_per_px: float = 0.1) -> tuple[int, str]:
    """`max_width_for` a folder of photos, from the EXIF focal length the importer itself uses and the
    median DJI RelativeAltitude; with the sum written out."""
    photos = [read_photo(p) for p in sorted(image_folder(images).iterdir()) if p.suffix.lower() in PHOTO_SUFFIXES]
    camera, how = photo_camera(photos[0])
    height = float(np.median([p.rel_alt_m for p in photos if p.rel_alt_m is not None]))
    width = max_width_for(camera.width, camera.fx, height, m_per_px)
    return width, (f"{how} → fx {camera.fx:.0f} px at {camera.width} px; at {height:.1f} m that is "
                   f"{100 * height / camera.fx:.2f} cm/px, so `--max-width {width}` gives {m_per_px:g} m/px")


def line_summary(lines: Mapping[int, Sequence[int]], names: Mapping[int, str]) -> str:
    """The flight lines as found, first–last photo each."""
    stem = lambda f: Path(names[f]).stem
    return "Flight lines (photo-name order, a new line where the heading turns round): " + "; ".join(
        f"{n}: {stem(fs[0])}" + (f"–{stem(fs[-1])} ({len(fs)} photos)" if len(fs) > 1 else " (1 photo)")
        for n, fs in lines.items()) + "."


@dataclass
class CrossLine:
    """One data set's cross-line localization: its table and the runs behind it (tracks, pictures)."""

    table: Table
    runs: list[LineRun]


def cross_line(name: str, title: str, flight: Flight, work: Path, notes: Sequence[str] = (),
               targets: Sequence[int] | None = None, no_compass: bool = False) -> CrossLine:
    """Every split of an imported photo flight run and scored: `targets` (default: every line of at least
    `MIN_LINE_PHOTOS` photos) each localized from all the other lines (and with `no_compass` once more
    with the logged heading ignored)."""
    lines = flight_photo_lines(flight)
    runs = [run for split in cross_line_splits(lines, targets)
            for run in run_split(flight, lines, split, work, no_compass=no_compass)]
    c = flight.camera
    scale = f"Frames {c.width}×{c.height} px, {ground_m_per_px(flight):.3f} m/px at the median logged height."
    table = localization_table(f"{name.replace('-', '_')}_localization", f"Real flight: {name}, {title}",
                               f"kr-eval real OUT --only {name}", runs,
                               [scale, line_summary(lines, photo_names(flight)), *notes])
    return CrossLine(table, runs)

