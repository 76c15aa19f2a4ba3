"""uas-columbus (real nadir frames, evaluation only): localization of frames from a dictionary of other frames.

    kr-eval real OUT --only uas-columbus

1. `kr-import params` turns the 19 frames into one flight folder (frames numbered in file-name
   order, so sequence 001 and 002 follow each other; flight.json keeps each frame's file).
2. The data set's own DeepSORT boxes (`tracks/<frame>.json`) become a detections file keyed by
   the flight's frame names, so the figure measures re-identification + pose, not our detector.
3. Per sequence, a dictionary is mapped from the even frames (`kr-map --georef telemetry`) and
   the odd frames are localized GPS-denied (lat/lon blanked, height and heading kept), scored
   against their params GPS.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from ..calibration import GPS_NOISE_M, MAX_SCALE_CHANGE, CalibrationConfig
from ..fileio import write_json
from ..flight import Flight, frame_name
from .flights import sub_flight, write_truth
from .runner import kr
from .tables import Column, Table

KS = (1, 2)  # a car is seen in ≤ 5 mapped frames: more neighbours than that never agree


@dataclass(frozen=True)
class Split:
    """One sequence's frames: those mapped into the dictionary and those localized from it."""

    sequence: str
    mapped: list[int]
    localized: list[int]


def frame_files(flight: Flight) -> dict[int, str]:
    """Frame number → the source file's stem, from what `kr-import params` wrote in flight.json."""
    return {int(f["frame"]): Path(f["file"]).stem for f in flight.meta.get("frames", [])}


def tracks_detections(flight: Flight, tracks: Path) -> dict[str, list[dict]]:
    """The data set's track boxes keyed by the flight's frame names (a frame with no tracks file gets none),
    in the `--detections` form; the track ids are dropped, as kr-map must find identities itself."""
    out: dict[str, list[dict]] = {}
    for frame, stem in frame_files(flight).items():
        path = tracks / f"{stem}.json"
        boxes = json.loads(path.read_text()) if path.is_file() else []
        out[frame_name(frame)] = [{"bbox_xyxy": b["bbox_xyxy"], "score": b.get("score", 1.0),
                                   "class": b.get("class", "car")} for b in boxes]
    return out


def splits(flight: Flight) -> list[Split]:
    """Per sequence (the first three characters of the file stem), even frames mapped and odd ones localized
    (counted within the sequence, so each localized frame lies between two mapped ones)."""
    by_seq: dict[str, list[int]] = {}
    for frame, stem in sorted(frame_files(flight).items()):
        by_seq.setdefault(stem[:3], []).append(frame)
    return [Split(seq, frames[0::2], frames[1::2]) for seq, frames in by_seq.items()]


def _track_ids(tracks: Path, stems: list[str]) -> int:
    """Distinct tracker ids over these frames: how many cars the dictionary could hold at best."""
    return len({t["track_id"] for s in stems if (tracks / f"{s}.json").is_file()
                for t in json.loads((tracks / f"{s}.json").read_text())})


def columbus_localization(data: Path, work: Path) -> list:
    """The localization table: per sequence, self-calibration on/off and k, lock rate and error vs params GPS."""
    work.mkdir(parents=True, exist_ok=True)
    flight_dir = work / "flight"
    kr("kr-import", "params", str(data), str(flight_dir), "--overwrite")
    flight = Flight.open(flight_dir)
    dets = write_json(work / "tracks_detections.json", tracks_detections(flight, data / "tracks"))
    stems = frame_files(flight)
    rows, calib_notes, warnings = [], [], set()
    for split in splits(flight):
        tag = f"seq{split.sequence}"
        map_dir = sub_flight(flight, split.mapped, work / f"{tag}_map")
        loc_dir = sub_flight(flight, split.localized, work / f"{tag}_loc", gps=False)
        truth = write_truth(flight, split.localized, work / f"{tag}_truth.csv")
        cars = _track_ids(data / "tracks", [stems[f] for f in split.mapped])
        for calibrate in (True, False):
            name = "self-calibrated" if calibrate else "as logged"
            variant = f"{tag}_{'cal' if calibrate else 'raw'}"
            dictionary = work / f"{variant}.json"
            m = kr("kr-map", str(map_dir), "--georef", "telemetry", "--detections", str(dets),
                   "--self-calibrate" if calibrate else "--no-self-calibrate", "-o", str(dictionary), "--overwrite")
            if calibrate:
                c = m.get("self_calibration", {})
                used = "used" if c.get("used") else f"not used ({c.get('reason') or 'no pair matched'})"
                calib_notes.append(f"seq {split.sequence}: {c.get('pairs', 0)} pairs, {c.get('matches', 0)} matches, "
                                   f"model `{c.get('model', 'none')}`, ground {c.get('ground_offset_m', 0.0):+.1f} m, "
                                   f"focal scale {c.get('focal_scale', 1.0):.3f}, {used}")
            for k in KS:
                t = kr("kr-locate", str(loc_dir), "--dictionary", str(dictionary), "--detections", str(dets),
                       "--k", str(k), "--truth", str(truth), "-o", str(work / f"{variant}_k{k}.csv"),
                       "--overwrite")
                warnings.update(t.get("warnings", []))
                rows.append([split.sequence, name, k, f"{len(split.mapped)} / {t['frames']}", cars, m["identities"],
                             t["lock_rate"], t.get("median_error_m"), t.get("mean_error_m")])
    notes = [("Boxes: the data set's DeepSORT detections (`tracks/`, ids dropped), so the figure measures "
             "re-identification + pose, not our detector. Per sequence the even frames are mapped "
             "(`kr-map SUB --georef telemetry --detections DETS [--no-self-calibrate]`) and the odd ones localized "
             "(`kr-locate SUB --dictionary dict.json --detections DETS --k K --truth truth.csv`) with lat/lon blanked, "
             "height and heading kept; truth = their params GPS."),
             "Self-calibration (on by default): " + "; ".join(calib_notes) + ". A self-calibrated dictionary's "
             "ground scale follows the fitted ground height and focal length, while kr-locate checks each fit's "
             "height against the logged one (±25 %): so the fit's ground has a prior toward the logged height "
             f"({CalibrationConfig().ground_sigma:.0%} of it, 1 sigma), and a fit whose ground is over "
             f"{MAX_SCALE_CHANGE:.0%} off the log, whose held-out figure is no better than the log's, or for logged "
             f"poses that already agree to under {GPS_NOISE_M:g} m (the GPS's own noise) is not used: the "
             "`self-calibrated` rows are then the logged poses.",
             ("Limits: the params GPS looks interpolated (near-constant steps, whole-number height and rotation), so "
             "it is a weak truth; the intrinsics are guessed (`kr-import params` default field of view); height "
             "units are not stated (taken as metres above ground); pitch/roll are unknown (assumed nadir); the "
             "rotation's sign convention is not verified. Consecutive frames overlap almost fully, so the mapped and "
             "localized frames see the same cars a few pixels apart.")]
    notes += [f"kr-locate warned: {w}" for w in sorted(warnings)]
    return [Table("uas_columbus_localization", "Real imagery: localization on uas-columbus",
                  "kr-eval real OUT --only uas-columbus",
                  [Column("sequence"), Column("dictionary"), Column("k"), Column("frames mapped / localized"),
                   Column("tracker ids in mapped frames"), Column("identities"), Column("lock rate", ".0%"),
                   Column("median error m", ".1f"), Column("mean error m", ".1f")], rows, notes=notes)]
