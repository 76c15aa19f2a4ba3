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

    python -m keyregion.bench.reid --columbus DIR --paper DIR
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

from ..encoders.colour import hsv_histogram
from ..encoders.omni import OmniModeler
from ..encoders.vgg import random_vgg11

COLUMBUS_HFOV_DEG = 70.0  # not stated by the data set; 70° puts its ~80 px boxes at ~5 m cars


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


def main(argv: Sequence[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--columbus", type=Path, help="the uas-columbus folder (tracks/, images/, params/)")
    p.add_argument("--paper", type=Path, help="a `kr-sim paper` output folder")
    p.add_argument("--per-car", type=int, default=2, help="gallery views per car from the mapping flight")
    p.add_argument("--max-cars", type=int, default=None, help="a seeded random subset of N mapped cars (quick runs)")
    p.add_argument("--threads", type=int, default=2)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    if args.columbus:
        print(format_table(columbus_table(args.columbus)), flush=True)
    if args.paper:
        print(format_table(paper_table(args.paper, per_car=args.per_car, max_cars=args.max_cars)), flush=True)


if __name__ == "__main__":
    main()
