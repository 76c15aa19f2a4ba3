"""Re-identification benchmark: top-1 accuracy of car encoders, real tracks and simulator.

- `uas-columbus` (real, evaluation only): per sequence, the gallery is every tracked car in
  the first frame with an image, the queries the same track ids in the last frame — as
  they are, turned 180°, and turned by a seeded random angle (the frame is turned about
  the box, so a query shows the same car at another heading with its real surroundings).
  The Omni-Modeler is fitted on that sequence's own boxes, unannotated.
- simulator (`kr-sim paper`): the gallery is the mapping flight `fp1_300ft`, `per_car`
  views of each fully visible car; the queries are the cars also seen in `fp2_200ft` and
  `fp2_300ft` (another path, heading and height), each in its most central view. The
  Omni-Modeler is fitted on the mapping flight's crops, unannotated.
- cross-line (`ilkeston`, `brighton-beach`, real photo surveys): the truth comes from the
  self-calibrated telemetry georeference, never from appearance. The built-in detector's whole
  cars are projected to the ground; per flight line, detections of different photos within
  `CROSS_LINE_M` of a car's running centre are that car. For each line, the gallery is every car
  of the other lines, and the queries are the line's sightings whose ground position lies within
  `CROSS_LINE_M` of exactly one gallery car (and no other within `CROSS_LINE_MARGIN_M`): the same
  car photographed from another flight line (another heading, often the other way round, another
  part of the frame). The Omni-Modeler is fitted on all the flight's crops, unannotated.

`backbone_table` runs the three per backbone (`--backbones vgg11,xfeat,aliked,disk`):

    python -m keyregion.bench.reid --columbus DIR --paper DIR [--crossline DATA ...] [--backbones ...]
"""

from __future__ import annotations

import argparse
import json
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np
import torch

from ..encoders.backbones import BACKBONES
from ..encoders.colour import hsv_histogram
from ..encoders.omni import OmniModeler
from ..encoders.vgg import random_vgg11

COLUMBUS_HFOV_DEG = 70.0  # not stated by the data set; 70° puts its ~80 px boxes at ~5 m cars
CROSS_LINE_M = 1.5         # one car's ground position from two photos (self-calibrated: ~0.4 m median)
CROSS_LINE_MARGIN_M = 2.0  # ... and no other car this close, or the pair is ambiguous (cars park ~2.5 m apart)


@dataclass(frozen=True)
class View:
    """One sighting of a car: its frame, its box there, the frame's ground resolution, who it is."""

    frame: np.ndarray
    bbox: tuple[float, float, float, float]
    gsd_m: float
    identity: int


def _read_rgb(path: str) -> np.ndarray:
    return cv2.cvtColor(cv2.imread(path, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)


def rotate_view(view: View, angle_deg: float) -> View:
    """The same car turned by `angle_deg` about its box centre, with the ground around it."""
    x1, y1, x2, y2 = view.bbox
    cx, cy = (x1 + x2) / 2, (y1 + y2) / 2
    r = math.ceil(2 * math.hypot(x2 - x1, y2 - y1)) + 32
    m = cv2.getRotationMatrix2D((cx, cy), angle_deg, 1.0)
    m[:, 2] += (r - cx, r - cy)
    patch = cv2.warpAffine(view.frame, m, (2 * r, 2 * r), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT_101)
    corners = np.array([[x1, y1, 1], [x2, y1, 1], [x2, y2, 1], [x1, y2, 1]]) @ m.T
    (a, b), (c, d) = corners.min(axis=0), corners.max(axis=0)
    return replace(view, frame=patch, bbox=(float(a), float(b), float(c), float(d)))


def _box_pixels(view: View, square: bool = False) -> np.ndarray:
    x1, y1, x2, y2 = view.bbox
    if square:
        cx, cy, h = (x1 + x2) / 2, (y1 + y2) / 2, max(x2 - x1, y2 - y1) / 2
        x1, y1, x2, y2 = cx - h, cy - h, cx + h, cy + h
    H, W = view.frame.shape[:2]
    return view.frame[max(int(y1), 0):min(int(math.ceil(y2)), H), max(int(x1), 0):min(int(math.ceil(x2)), W)]


# -- encoders: fit(views) then encode(views) -> N×D, L2-normalised ----------------------------

class ColourEncoder:
    """Baseline: HSV histogram of the box as it is."""

    name = "HSV colour histogram"

    def fit(self, views: Sequence[View]) -> "ColourEncoder":
        return self

    def encode(self, views: Sequence[View]) -> np.ndarray:
        return np.stack([hsv_histogram(_box_pixels(v)) for v in views])


class PooledVGGEncoder:
    """Baseline: seeded random VGG-11, the square around the box at 96 px, each tap average-pooled."""

    name = "random VGG-11 pooled"

    def __init__(self, seed: int = 0, layers: tuple[str, ...] = ("conv3", "conv4", "conv5")) -> None:
        self.vgg, self.layers = random_vgg11(seed), layers

    def fit(self, views: Sequence[View]) -> "PooledVGGEncoder":
        return self

    def encode(self, views: Sequence[View]) -> np.ndarray:
        images = np.stack([cv2.resize(_box_pixels(v, square=True), (96, 96), interpolation=cv2.INTER_AREA)
                           for v in views])
        out = []
        for start in range(0, len(images), 64):
            taps = self.vgg.tap(images[start:start + 64], self.layers)
            pooled = [torch.nn.functional.normalize(taps[n].mean(dim=(2, 3)), dim=1) for n in self.layers]
            out.append(torch.cat(pooled, dim=1).numpy())
        x = np.concatenate(out)
        return x / np.linalg.norm(x, axis=1, keepdims=True)


class OmniEncoder:
    """The Omni-Modeler, fitted on the given views' crops (their identities are not used)."""

    def __init__(self, name: str = "Omni-Modeler (default)", **params) -> None:
        self.name, self.model = name, OmniModeler(**params)

    def _crops(self, views: Sequence[View]) -> list:
        return [self.model.prepare(v.frame, v.bbox, v.gsd_m) for v in views]

    def fit(self, views: Sequence[View]) -> "OmniEncoder":
        self.model.fit(self._crops(views))
        return self

    def encode(self, views: Sequence[View]) -> np.ndarray:
        return self.model.transform(self._crops(views))


# -- scoring ----------------------------------------------------------------------------------

def reid_top1(gallery: tuple[np.ndarray, Sequence[int]], queries: tuple[np.ndarray, Sequence[int]],
              per_identity: bool = False) -> float:
    """Share of queries whose most similar gallery descriptor (cosine) has the query's identity.

    `gallery` and `queries` are (N×D L2-normalised descriptors, N identities). With
    `per_identity`, each gallery identity is the normalised mean of its descriptors;
    otherwise it is 1-nearest-neighbour over every gallery descriptor.
    """
    g, gid = np.asarray(gallery[0], np.float64), np.asarray(gallery[1])
    q, qid = np.asarray(queries[0], np.float64), np.asarray(queries[1])
    if per_identity:
        ids = np.unique(gid)
        g = np.stack([g[gid == i].mean(axis=0) for i in ids])
        g /= np.maximum(np.linalg.norm(g, axis=1, keepdims=True), 1e-12)
        gid = ids
    if len(q) == 0:
        return float("nan")
    return float(np.mean(gid[np.argmax(q @ g.T, axis=1)] == qid))


def reid_hits(gallery: tuple[np.ndarray, Sequence[int]], queries: tuple[np.ndarray, Sequence[int]]) -> np.ndarray:
    """Per query, whether its most similar gallery descriptor (1-NN, cosine) has its identity."""
    g, gid = np.asarray(gallery[0], np.float64), np.asarray(gallery[1])
    q, qid = np.asarray(queries[0], np.float64), np.asarray(queries[1])
    if len(q) == 0:
        return np.zeros(0, bool)
    return gid[np.argmax(q @ g.T, axis=1)] == qid


# -- data -------------------------------------------------------------------------------------

def columbus_sequences(root: str | Path, hfov_deg: float = COLUMBUS_HFOV_DEG) -> dict[str, dict[str, list[View]]]:
    """Sequence → {"fit": every box of every frame with an image, "gallery": first, "queries": last}."""
    root = Path(root)
    frames: dict[str, list[str]] = {}
    for path in sorted((root / "tracks").glob("*.json")):
        if (root / "images" / f"{path.stem}.jpg").is_file():
            frames.setdefault(path.stem[:3], []).append(path.stem)
    out = {}
    for seq, names in frames.items():
        views = {}
        for name in names:
            image = _read_rgb(str(root / "images" / f"{name}.jpg"))
            params = {k.strip(): v.strip() for k, v in (line.split("=", 1) for line in
                      (root / "params" / f"{name}.txt").read_text().splitlines() if "=" in line)}
            gsd = 2 * float(params["height"]) * math.tan(math.radians(hfov_deg) / 2) / image.shape[1]
            views[name] = [View(image, tuple(t["bbox_xyxy"]), gsd, int(t["track_id"]))
                           for t in json.loads((root / "tracks" / f"{name}.json").read_text())]
        last = {v.identity for v in views[names[-1]]}
        gallery = views[names[0]]
        shared = last & {v.identity for v in gallery}
        out[seq] = {"fit": [v for n in names for v in views[n]], "gallery": gallery,
                    "queries": [v for v in views[names[-1]] if v.identity in shared]}
    return out


def _flight_views(flight: Path, min_visible: float = 0.9,
                  border_px: float = 4.0) -> dict[int, list[tuple[float, View]]]:
    """Car id → [(distance from the frame centre, view)] of its fully visible, uncut boxes."""
    meta = json.loads((flight / "flight.json").read_text())
    w, h, gsd = meta["camera"]["width"], meta["camera"]["height"], float(meta["frame_gsd_m"])
    labels = json.loads((flight / "labels.json").read_text())
    views: dict[int, list[tuple[float, View]]] = {}
    for name in sorted(labels):
        keep = [label for label in labels[name] if label.get("visible", 1.0) >= min_visible
                and min(label["bbox_xyxy"][:2]) >= border_px and label["bbox_xyxy"][2] <= w - border_px
                and label["bbox_xyxy"][3] <= h - border_px]
        frame = _read_rgb(str(flight / "frames" / name)) if keep else None
        for label in keep:
            x1, y1, x2, y2 = label["bbox_xyxy"]
            off_centre = math.hypot((x1 + x2 - w) / 2, (y1 + y2 - h) / 2)
            car = int(label["car_id"])
            views.setdefault(car, []).append((off_centre, View(frame, (x1, y1, x2, y2), gsd, car)))
    return views


def paper_sets(root: str | Path, per_car: int = 2, query_flights: Sequence[str] = ("fp2_200ft", "fp2_300ft"),
               max_cars: int | None = None) -> dict[str, list[View]]:
    """{"gallery": fp1 views, "fit": the same, flight: its queries}; `per_car` views spread over each car's track.

    `max_cars` keeps a seeded random subset of the mapped cars, for quick runs.
    """
    root = Path(root)
    mapping = _flight_views(root / "fp1_300ft")
    ids = sorted(mapping)
    if max_cars and max_cars < len(ids):  # a seeded random subset keeps the share of cars seen again
        ids = sorted(np.random.default_rng(0).choice(ids, max_cars, replace=False).tolist())
    gallery = []
    for i in ids:
        track = [v for _, v in mapping[i]]
        picks = np.unique(np.linspace(0, len(track) - 1, min(per_car, len(track))).round().astype(int))
        gallery += [track[k] for k in picks]
    sets = {"gallery": gallery, "fit": gallery}
    for name in query_flights:
        seen = _flight_views(root / name)
        sets[name] = [min(seen[i], key=lambda dv: dv[0])[1] for i in ids if i in seen]
    return sets


@dataclass(frozen=True)
class Sighting:
    """A whole car detected in one photo, with the flight line and its ground position."""

    view: View
    frame: int
    line: int
    center_en: np.ndarray


class NoGroundTruth(RuntimeError):
    """A flight whose telemetry georeference cannot give cross-line truth (self-calibration not used)."""


def flight_sightings(flight_dir: str | Path, cache: str | Path | None = None) -> list[Sighting]:
    """Every whole car the built-in detector finds in an imported photo flight, on the ground by the
    self-calibrated telemetry georeference (what `kr-map --georef telemetry` does before associating).
    Raises `NoGroundTruth` where self-calibration is not used: nadir poses from the log put one car metres
    apart in two lines. With `cache`, a JSON file of the result (no pixels) is kept there and read back."""
    from ..flight import Flight
    from .flights import flight_photo_lines

    flight = Flight.open(flight_dir)
    if cache is not None and Path(cache).is_file():
        kept = json.loads(Path(cache).read_text())
    else:
        from ..calibration import CalibrationConfig
        from ..detection import detection_source
        from ..georeference import flight_georeferencer
        from ..mapping import MappingConfig, ground_detections

        georef = flight_georeferencer("telemetry", flight, calibrate=CalibrationConfig())
        calibration = georef.calibration
        if calibration is None or not calibration.used:
            kept = {"refused": "self-calibration not used: " + (calibration.reason if calibration else
                                                                 "no overlapping photos matched")}
        else:
            source = detection_source(flight.frame_names)
            _, found, _ = ground_detections(flight, georef, source, MappingConfig(), progress=False)
            line_of = {f: line for line, frames in flight_photo_lines(flight).items() for f in frames}
            kept = {"sightings": [{"frame": d.frame, "line": line_of[d.frame], "bbox": [float(v) for v in d.bbox_xyxy],
                                   "gsd_m": float(d.gsd_m), "center_en": [float(v) for v in d.center_en]}
                                  for d in found]}
        if cache is not None:
            Path(cache).write_text(json.dumps(kept))
    if "refused" in kept:
        raise NoGroundTruth(kept["refused"])
    rows = kept["sightings"]
    frames = {f: flight.read_frame(f) for f in sorted({r["frame"] for r in rows})}
    return [Sighting(View(frames[r["frame"]], tuple(r["bbox"]), r["gsd_m"], -1), r["frame"], r["line"],
                     np.asarray(r["center_en"], float)) for r in rows]


def ground_cars(sightings: Sequence[Sighting], radius_m: float = CROSS_LINE_M) -> list[int]:
    """A car id per sighting: in photo order, each joins the nearest car whose running centre is within
    `radius_m` and that has no sighting of its photo yet (the truth of the cross-line protocol, from the
    georeference alone)."""
    centres: list[np.ndarray] = []
    counts: list[int] = []
    photos: list[set[int]] = []
    out = [-1] * len(sightings)
    for i, s in enumerate(sightings):
        best, best_d = -1, radius_m
        for car, c in enumerate(centres):
            d = float(np.linalg.norm(c - s.center_en))
            if d <= best_d and s.frame not in photos[car]:
                best, best_d = car, d
        if best < 0:
            centres.append(np.asarray(s.center_en, float))
            counts.append(0)
            photos.append(set())
            best = len(centres) - 1
        counts[best] += 1
        centres[best] = centres[best] + (s.center_en - centres[best]) / counts[best]
        photos[best].add(s.frame)
        out[i] = best
    return out


@dataclass(frozen=True)
class CrossLineSplit:
    """One line's queries against the other lines' cars: indices into the sightings, and ids."""

    line: int
    gallery: list[int]
    gallery_ids: list[int]
    queries: list[int]
    query_ids: list[int]


def crossline_splits(sightings: Sequence[Sighting], radius_m: float = CROSS_LINE_M,
                     margin_m: float = CROSS_LINE_MARGIN_M) -> list[CrossLineSplit]:
    """Per line: the gallery (every sighting of the other lines, by ground car) and the line's sightings
    within `radius_m` of exactly one gallery car's centre and farther than `margin_m` from any other."""
    splits = []
    for line in sorted({s.line for s in sightings}):
        others = [i for i, s in enumerate(sightings) if s.line != line]
        cars = ground_cars([sightings[i] for i in others], radius_m)
        ids = sorted(set(cars))
        if not ids:
            continue
        centres = np.stack([np.mean([sightings[i].center_en for i, c in zip(others, cars) if c == car], axis=0)
                            for car in ids])
        queries, query_ids = [], []
        for i, s in enumerate(sightings):
            if s.line != line:
                continue
            d = np.linalg.norm(centres - s.center_en, axis=1)
            order = np.argsort(d)
            if d[order[0]] <= radius_m and (len(d) == 1 or d[order[1]] > margin_m):
                queries.append(i)
                query_ids.append(ids[order[0]])
        if queries:
            splits.append(CrossLineSplit(line, others, cars, queries, query_ids))
    return splits


def crossline_hits(descriptors: np.ndarray, splits: Sequence[CrossLineSplit]) -> np.ndarray:
    """Per query of every split, in order: whether 1-NN over the gallery's sightings is its car."""
    return np.concatenate([reid_hits((descriptors[s.gallery], s.gallery_ids), (descriptors[s.queries], s.query_ids))
                           for s in splits]) if splits else np.zeros(0, bool)


# -- tables -----------------------------------------------------------------------------------

def default_encoders() -> list[Callable[[], object]]:
    """The baselines, the Omni-Modeler as shipped, and the variants its defaults were chosen against."""
    return [ColourEncoder, PooledVGGEncoder,
            lambda: OmniEncoder("Omni-Modeler, words only", colour_weight=0.0),
            lambda: OmniEncoder("Omni-Modeler, both half-turns", half_turn="both"),
            lambda: OmniEncoder("Omni-Modeler (default)")]


def _ids(views: Sequence[View]) -> list[int]:
    return [v.identity for v in views]


def columbus_table(root: str | Path, encoders=None, seed: int = 0) -> list[dict]:
    rows = []
    for seq, sets in columbus_sequences(root).items():
        rng = np.random.default_rng(seed)
        turned = {"as is": sets["queries"], "180°": [rotate_view(v, 180.0) for v in sets["queries"]],
                  "random angle": [rotate_view(v, float(rng.uniform(0, 360))) for v in sets["queries"]]}
        for make in encoders or default_encoders():
            start = time.perf_counter()
            encoder = make().fit(sets["fit"])
            gallery = (encoder.encode(sets["gallery"]), _ids(sets["gallery"]))
            row = {"data": f"uas-columbus {seq}", "encoder": encoder.name, "gallery": len(sets["gallery"]),
                   "queries": len(sets["queries"])}
            for label, queries in turned.items():
                row[label] = reid_top1(gallery, (encoder.encode(queries), _ids(queries)))
            row["seconds"] = f"{time.perf_counter() - start:.0f} s"
            rows.append(row)
    return rows


def paper_table(root: str | Path, encoders=None, per_car: int = 2, max_cars: int | None = None) -> list[dict]:
    sets = paper_sets(root, per_car=per_car, max_cars=max_cars)
    flights = [k for k in sets if k not in ("gallery", "fit")]
    rows = []
    for make in encoders or default_encoders():
        start = time.perf_counter()
        encoder = make().fit(sets["fit"])
        gallery = (encoder.encode(sets["gallery"]), _ids(sets["gallery"]))
        row = {"data": "simulator", "encoder": encoder.name,
               "gallery": f"{len(set(gallery[1]))} cars / {len(gallery[1])} views"}
        for name in flights:
            queries = (encoder.encode(sets[name]), _ids(sets[name]))
            row[f"{name} 1-NN"] = reid_top1(gallery, queries)
            row[f"{name} mean/id"] = reid_top1(gallery, queries, per_identity=True)
            row[f"{name} queries"] = len(sets[name])
        row["seconds"] = f"{time.perf_counter() - start:.0f} s"
        rows.append(row)
    return rows


def backbone_params(name: str) -> dict:
    """`vgg11`, or `vgg11@128x64`: a backbone at a crop size (width x height px, over the same ground) not its own."""
    backbone, _, size = name.partition("@")
    if not size:
        return {"backbone": backbone}
    width, _, height = size.partition("x")
    if not (width.isdigit() and height.isdigit()):
        raise ValueError(f"{name!r}: write a crop size as BACKBONE@WIDTHxHEIGHT, e.g. vgg11@128x64")
    return {"backbone": backbone, "crop_size": (int(width), int(height))}


def backbone_rows(names: Sequence[str]) -> list[tuple[str, Callable[[], object]]]:
    """(label, encoder factory) per backbone (the Omni-Modeler with its defaults otherwise), then the colour baseline."""
    return [*((n, lambda n=n: OmniEncoder(f"Omni-Modeler, {n}", **backbone_params(n))) for n in names),
            ("none (HSV colour histogram)", ColourEncoder)]


def _ms_per_crop(encoder, views: Sequence[View]) -> str:
    """Descriptor time per crop, canonical crops given (the crop cutting, the same for all, not counted)."""
    if isinstance(encoder, OmniEncoder):
        crops = encoder._crops(views)
        start = time.perf_counter()
        encoder.model.transform(crops)
    else:
        start = time.perf_counter()
        encoder.encode(views)
    return f"{1000 * (time.perf_counter() - start) / len(views):.1f}"


@dataclass
class BackboneTable:
    """Per protocol column and backbone, whether each query came out right (`rows` summarises them)."""

    hits: dict[str, dict[str, np.ndarray]]
    extra: dict[str, dict[str, str]]

    def add(self, column: str, label: str, hits: np.ndarray) -> None:
        before = self.hits.setdefault(column, {}).get(label, np.zeros(0, bool))
        self.hits[column][label] = np.concatenate([before, hits])

    @property
    def rows(self) -> list[dict]:
        labels = list(dict.fromkeys(label for by in self.hits.values() for label in by))
        labels += [label for label in self.extra if label not in labels]
        out = []
        for label in labels:
            row: dict = {"backbone": label}
            for column, by in self.hits.items():
                n = len(next(iter(by.values())))
                row[f"{column} ({n} q)"] = float(by[label].mean()) if label in by and n else ""
            out.append({**row, **self.extra.get(label, {})})
        return out

    def paired(self, reference: str) -> list[str]:
        """Per column: the queries only each backbone gets right / only `reference` gets right (a difference
        of a few such queries is noise)."""
        lines = []
        for column, by in self.hits.items():
            if reference not in by or "words only" in column:
                continue
            ref = by[reference]
            pairs = [f"{label} {int((h & ~ref).sum())} / {int((ref & ~h).sum())}" for label, h in by.items()
                     if label != reference]
            lines.append(f"{column}: right only with the backbone / only with {reference}: " + ", ".join(pairs) + ".")
        return lines


def _words_only(encoder, descriptors: np.ndarray) -> np.ndarray | None:
    """The Omni-Modeler's sentences without their colour block (the layers' word histograms alone)."""
    if not isinstance(encoder, OmniEncoder) or encoder.model.colour_weight <= 0:
        return None
    words = descriptors[:, : len(encoder.model.tapped) * encoder.model.n_words].astype(np.float64)
    return words / np.maximum(np.linalg.norm(words, axis=1, keepdims=True), 1e-12)


def backbone_table(names: Sequence[str], columbus: str | Path | None = None, paper: str | Path | None = None,
                   crosslines: dict[str, list[Sighting]] | None = None, per_car: int = 2,
                   max_cars: int | None = None, seed: int = 0, timing_crops: int = 128) -> BackboneTable:
    """Top-1 re-identification per backbone on each protocol (the module's docstring), one row each.

    uas-columbus pools its two sequences; the simulator gives 1-NN over the gallery views; cross-line
    pools every line's queries. The simulator and cross-line also score the word histograms alone
    ("words only": the colour block, the same for every backbone, left out). `ms/crop`: the
    Omni-Modeler's transform of `timing_crops` canonical crops (simulator gallery, else uas-columbus),
    backbone + letters + words + colour.
    """
    makers = backbone_rows(names)
    table = BackboneTable({}, {})
    timing: list[View] = []
    fitted: dict[str, object] = {}  # per label, the encoder the timing runs on

    def score(column: str, label: str, encoder, gallery: tuple[np.ndarray, list[int]], queries: list[View],
              words: bool = False) -> None:
        x = encoder.encode(queries)
        table.add(column, label, reid_hits(gallery, (x, _ids(queries))))
        if words and (w := _words_only(encoder, x)) is not None:
            table.add(f"{column} words only", label, reid_hits((_words_only(encoder, gallery[0]), gallery[1]),
                                                               (w, _ids(queries))))

    if columbus:
        for seq, sets in columbus_sequences(columbus).items():
            rng = np.random.default_rng(seed)
            turned = {"as is": sets["queries"], "180°": [rotate_view(v, 180.0) for v in sets["queries"]],
                      "random angle": [rotate_view(v, float(rng.uniform(0, 360))) for v in sets["queries"]]}
            timing = sets["fit"][:timing_crops]
            for label, make in makers:
                encoder = fitted[label] = make().fit(sets["fit"])
                gallery = (encoder.encode(sets["gallery"]), _ids(sets["gallery"]))
                for how, queries in turned.items():
                    score(f"uas-columbus {how}", label, encoder, gallery, queries)
    if paper:
        sets = paper_sets(paper, per_car=per_car, max_cars=max_cars)
        flights = [k for k in sets if k not in ("gallery", "fit")]
        timing = sets["gallery"][:timing_crops]
        for label, make in makers:
            encoder = fitted[label] = make().fit(sets["fit"])
            gallery = (encoder.encode(sets["gallery"]), _ids(sets["gallery"]))
            for name in flights:
                score(f"sim {name}", label, encoder, gallery, sets[name], words=True)
    for data, sightings in (crosslines or {}).items():
        splits = crossline_splits(sightings)
        views = [s.view for s in sightings]
        for label, make in makers:
            encoder = make().fit(views)
            x = encoder.encode(views)
            table.add(f"{data} cross-line", label, crossline_hits(x, splits))
            if (w := _words_only(encoder, x)) is not None:
                table.add(f"{data} cross-line words only", label, crossline_hits(w, splits))
    for label, encoder in fitted.items():
        encoder.encode(timing[:4])  # warm up
        table.extra.setdefault(label, {})["ms/crop"] = _ms_per_crop(encoder, timing)
    return table


def crossline_summary(name: str, sightings: Sequence[Sighting]) -> str:
    """The cross-line truth of one flight, in a sentence."""
    splits = crossline_splits(sightings)
    per_line = ", ".join(f"line {s.line}: {len(s.queries)} queries of {len(set(s.query_ids))} cars against "
                         f"{len(set(s.gallery_ids))} cars" for s in splits)
    return f"`{name}`: {len(sightings)} whole-car detections in {len({s.frame for s in sightings})} photos; {per_line}."


def _cell(value) -> str:
    return f"{100 * value:.1f} %" if isinstance(value, float) else str(value)  # floats are accuracies


def format_table(rows: list[dict]) -> str:
    """A Markdown table, one row per (data, encoder)."""
    if not rows:
        return ""
    keys = list(dict.fromkeys(k for r in rows for k in r))
    lines = ["| " + " | ".join(keys) + " |", "|" + "---|" * len(keys)]
    lines += ["| " + " | ".join(_cell(r.get(k, "")) for k in keys) + " |" for r in rows]
    return "\n".join(lines)


CROSSLINE_WIDTHS = {"ilkeston": 1600}  # px: ilkeston's benchmark import (keyregion/bench/ilkeston.py); others from the EXIF


def crossline_flight(data: str | Path, work: str | Path) -> list[Sighting]:
    """`kr-import photos DATA` at ~0.1 m/px into `work`, then `flight_sightings` (cached there)."""
    from .flights import exif_max_width, import_flight

    data, work = Path(data), Path(work)
    width = CROSSLINE_WIDTHS.get(data.name) or exif_max_width(data)[0]
    folder = work / f"{data.name}_{width}px"
    if not (folder / "telemetry.csv").is_file():
        import_flight(data, folder, width)
    return flight_sightings(folder, work / f"{data.name}_{width}px_sightings.json")


def main(argv: Sequence[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--columbus", type=Path, help="the uas-columbus folder (tracks/, images/, params/)")
    p.add_argument("--paper", type=Path, help="a `kr-sim paper` output folder")
    p.add_argument("--crossline", type=Path, action="append", default=[],
                   help="a photo survey with EXIF/XMP telemetry (ilkeston, brighton-beach); repeatable")
    p.add_argument("--backbones", default=None,
                   help=f"comma-separated: one table of top-1 per backbone ({', '.join(BACKBONES)}; "
                        "vgg11@128x64 for another crop size) instead of the encoder variants")
    p.add_argument("--work", type=Path, default=None, help="where imported flights and detections are kept")
    p.add_argument("--per-car", type=int, default=2, help="gallery views per car from the mapping flight")
    p.add_argument("--max-cars", type=int, default=None, help="a seeded random subset of N mapped cars (quick runs)")
    p.add_argument("--threads", type=int, default=2)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    if args.backbones:
        import tempfile
        with tempfile.TemporaryDirectory(prefix="kr-reid-") as tmp:
            work = args.work or Path(tmp)
            work.mkdir(parents=True, exist_ok=True)
            crosslines = {}
            for data in args.crossline:
                try:
                    crosslines[data.name] = crossline_flight(data, work)
                    print(crossline_summary(data.name, crosslines[data.name]), flush=True)
                except NoGroundTruth as e:
                    print(f"`{data.name}`: no cross-line truth ({e})", flush=True)
            names = args.backbones.split(",")
            table = backbone_table(names, args.columbus, args.paper, crosslines, per_car=args.per_car,
                                   max_cars=args.max_cars)
        print(format_table(table.rows), flush=True)
        print("\n".join(table.paired(names[0])), flush=True)
        return
    if args.columbus:
        print(format_table(columbus_table(args.columbus)), flush=True)
    if args.paper:
        print(format_table(paper_table(args.paper, per_car=args.per_car, max_cars=args.max_cars)), flush=True)


if __name__ == "__main__":
    main()
