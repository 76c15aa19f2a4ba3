"""The paper's Tables 1–3 (../shared/DESIGN.md §5) regenerated on the synthetic setup.

- Table 1: association IoU threshold → identities and detections per identity (the paper's
  columns) and identity precision/recall against the simulator's cars (ours);
- Table 2: the k-NN probability threshold × {300, 200} ft → lock rate and mean error;
- Table 3: key-region vs keypoints (SIFT at two reference sizes, XFeat) under Gaussian blur
  → reference size, mean error, frames/s.

The paper's own figures stand in columns beside ours. The paper gives one headline figure
per method and altitude, not one per threshold or blur, so those columns repeat it.
`Plan.quick` runs the same protocol on half the frames, with fewer points per sweep.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from ..sim.paper import make_paper_setup, paper_flights
from .runner import Steps, kr
from .tables import Column, Plot, Table

# DESIGN §5, "paper figures to beat"
PAPER_KEYREGION_M = {300: 2.23, 200: 3.36}
PAPER_KEYREGION_FPS = 1.17
PAPER_SIFT = {"dense": (6115, "1.83", 1.85), "thinned": (1224, "2.23–2.31", 3.0)}  # keypoints, mean error m, FPS
THIN_NMS_PX = 25  # thins the SIFT index about tenfold: the paper's second, smaller reference


@dataclass(frozen=True)
class Plan:
    """What a run covers: the paper's full sweeps, or the quick ones on half the frames."""

    quick: bool = False
    seed: int = 0
    iou_thresholds: tuple[float, ...] = (0.3, 0.4, 0.5, 0.6, 0.7, 0.8)
    prob_thresholds: tuple[float, ...] = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9)
    blurs: tuple[int, ...] = (0, 3, 5, 7)

    @classmethod
    def make(cls, quick: bool = False, seed: int = 0) -> Plan:
        plan = cls(quick=quick, seed=seed)
        # with k = 5, P 0.1 / 0.6 (the default) / 0.8 need 1 / 3 / 4 agreeing neighbours: the sweep's regimes
        return replace(plan, prob_thresholds=(0.1, 0.6, 0.8), blurs=(0, 7)) if quick else plan

    @property
    def setup_command(self) -> str:
        return f"kr-eval paper OUT{' --quick' if self.quick else ''} --seed {self.seed}"


@dataclass(frozen=True)
class Setup:
    """The simulated data set and what is built from it once for every table."""

    plan: Plan
    root: Path  # a `kr-sim paper` folder
    work: Path

    @property
    def map(self) -> Path:
        return self.root / "world" / "map.tif"

    @property
    def dictionary(self) -> Path:
        return self.work / "fp1.json"

    @property
    def index(self) -> Path:
        return self.work / "map_index.npz"


def prepare(work: Path, plan: Plan, steps: Steps) -> Setup:
    """Simulate the setup and map Flight Path #1 (key-region dictionary + SIFT map index), unless done."""
    setup = Setup(plan, work / "paper0", work)
    if not setup.root.exists():
        with steps.step(f"simulate the {'quick' if plan.quick else 'full'} paper setup (seed {plan.seed})"):
            make_paper_setup(setup.root, seed=plan.seed, quick=plan.quick, progress=False)
    if not setup.dictionary.exists():
        with steps.step("kr-map Flight Path #1 → dictionary and SIFT map index"):
            kr("kr-map", str(setup.root / "fp1_300ft"), "--map", str(setup.map), "--index", str(setup.index),
               "-o", str(setup.dictionary))
    return setup


def locate(flight: Path, setup: Setup, *options: str, index: Path | None = None) -> dict:
    """kr-locate against the Flight Path #1 dictionary, scored against the flight's truth: the
    paper's key-region mode unless `options` name another (the map is given for plots and
    keypoint modes, which would make `fused` the default).

    A run with the same flight and options is not repeated (Table 3's key-region row at blur 0
    is Table 2's row at the default threshold): its summary is kept beside its track.
    """
    tag = "_".join([o.strip("-") for o in options] + ([index.stem] if index else [])) or "default"
    out = setup.work / "tracks" / f"{flight.name}_{tag}.csv"
    done = out.with_suffix(".summary.json")
    if done.exists():
        return json.loads(done.read_text())
    out.parent.mkdir(exist_ok=True)
    summary = kr("kr-locate", str(flight), "--dictionary", str(setup.dictionary), "--map", str(setup.map),
                 "--index", str(index or setup.index), "-o", str(out), "--truth", str(flight / "truth.csv"),
                 "--overwrite", *(() if "--mode" in options else ("--mode", "key-region")), *options)
    done.write_text(json.dumps(summary))
    return summary


def _error(t: dict, key: str) -> float:
    return t.get(key, math.nan)


def table1(setup: Setup, steps: Steps) -> Table:
    """Association IoU sweep from one georeference + detection pass over Flight Path #1."""
    from ..association import associate
    from ..detection import ModelDetections, SliceConfig, make_detection_model
    from ..dictionary import IdentityDictionary
    from ..evaluation import flight_cars, identity_scores
    from ..flight import Flight
    from ..geo import ReferenceMap
    from ..georeference import flight_georeferencer
    from ..mapping import MappingConfig, ground_detections, supported

    fp1 = setup.root / "fp1_300ft"
    frame = IdentityDictionary.load(setup.dictionary).local_frame()
    cars, seen = flight_cars(fp1)
    cars_en = np.column_stack(frame.to_enu(np.array([c["lat"] for c in cars]), np.array([c["lon"] for c in cars])))
    with steps.step("Table 1: georeference and detect Flight Path #1"):
        flight = Flight.open(fp1)
        georef = flight_georeferencer("keypoints", flight, ReferenceMap.open(setup.map), setup.index)
        source = ModelDetections(make_detection_model("builtin"), SliceConfig())
        georefs, found, _ = ground_detections(flight, georef, source, progress=False)
    table = Table("table1", "Table 1: association IoU threshold → identities (the paper's Table 1)",
                  f"{setup.plan.setup_command} --only table1",
                  [Column("IoU"), Column("raw identities"), Column("raw det./identity", ".2f"),
                   Column("kept identities"), Column("kept det./identity", ".2f"), Column("precision", ".3f"),
                   Column("recall", ".3f")],
                  notes=["'raw' is the association alone, 'kept' after the support filter (what kr-map writes). "
                         "Precision and recall (ours: one identity per car, 1.5 m) are against the simulator's "
                         f"cars; {int(seen.sum())} cars are seen whole in the mapping flight. The paper's Table 1 "
                         "values are not in DESIGN §5, so no paper column."],
                  plot=Plot("IoU", ("precision", "recall"), ylabel="identity precision / recall"))
    for thr in setup.plan.iou_thresholds:
        raw = associate(found, thr)
        kept = supported(raw, georefs, flight.camera, MappingConfig(iou_threshold=thr))
        s = identity_scores(np.array([i.center_en for i in kept]), cars_en, seen)
        table.rows.append([thr, len(raw), len(found) / len(raw), len(kept),
                           float(np.mean([len(i.members) for i in kept])), s.precision, s.recall])
    return table


def table2(setup: Setup, steps: Steps) -> Table:
    """kr-locate --prob-threshold P on Flight Path #2 at 300 and 200 ft."""
    table = Table("table2", "Table 2: probability threshold × altitude (the paper's Table 2)",
                  f"{setup.plan.setup_command} --only table2",
                  [Column("altitude ft"), Column("P"), Column("votes needed of k = 5"), Column("lock rate", ".3f"),
                   Column("mean error m", ".2f"), Column("median m", ".2f"), Column("frames/s", ".2f"),
                   Column("paper mean error m", ".2f"), Column("paper FPS", ".2f")],
                  notes=["Each row: `kr-locate fp2_<H>ft --dictionary fp1.json --prob-threshold P`. "
                         "The paper's column is its headline figure per altitude (DESIGN §5 gives no per-threshold "
                         "figures). Error: ground distance from the filtered track to the true camera position."],
                  plot=Plot("P", ("mean error m",), series="altitude ft"))
    for feet in (300, 200):
        for p in setup.plan.prob_thresholds:
            with steps.step(f"Table 2: {feet} ft, P = {p}"):
                t = locate(setup.root / f"fp2_{feet}ft", setup, "--prob-threshold", str(p))
            table.rows.append([feet, p, math.ceil(p * 5 - 1e-9), t["lock_rate"], _error(t, "mean_error_m"),
                               _error(t, "median_error_m"), t["fps"], PAPER_KEYREGION_M[feet], PAPER_KEYREGION_FPS])
    return table


def _blurred(setup: Setup, blur: int) -> Path:
    """Flight Path #2 at 300 ft re-flown with a Gaussian blur kernel (the setup's own flight at 0)."""
    from ..sim.fly import simulate_flight
    from ..sim.world import load_world

    if blur == 0:
        return setup.root / "fp2_300ft"
    folder = setup.work / f"table3_blur{blur}"
    if not folder.exists():
        config = paper_flights(quick=setup.plan.quick, seed=setup.plan.seed)["fp2_300ft"]
        simulate_flight(load_world(setup.root / "world"), replace(config, blur=blur), folder, progress=False)
    return folder


def table3(setup: Setup, steps: Steps) -> Table:
    """Key-region vs SIFT (dense and thinned map index) vs XFeat under blur, at 300 ft."""
    from ..dictionary import IdentityDictionary
    from ..localization import LocateConfig
    from ..mapindex import MapIndex

    default_p = ("--prob-threshold", str(LocateConfig().prob_threshold))  # as Table 2 names its default row
    thin, xfeat = setup.work / "map_index_thin.npz", setup.work / "map_index_xfeat.npz"
    with steps.step(f"Table 3: thinned SIFT index (NMS {THIN_NMS_PX} px)"):
        if not thin.exists():
            kr("kr-index", str(setup.map), "-o", str(thin), "--nms-radius-px", str(THIN_NMS_PX))
    methods: dict[str, tuple[Callable[[], int], tuple, Path | None, tuple]] = {
        "key-region": (lambda: len(IdentityDictionary.load(setup.dictionary).identities), default_p, None,
                       (None, f"{PAPER_KEYREGION_M[300]:.2f}", PAPER_KEYREGION_FPS)),
        "SIFT, dense index": (lambda: len(MapIndex.load(setup.index)), ("--mode", "sift"), setup.index,
                              PAPER_SIFT["dense"]),
        f"SIFT, thinned index (NMS {THIN_NMS_PX} px)": (lambda: len(MapIndex.load(thin)), ("--mode", "sift"), thin,
                                                         PAPER_SIFT["thinned"]),
        "XFeat (learned)": (lambda: len(MapIndex.load(xfeat)), ("--mode", "xfeat"), xfeat, (None, None, None)),
    }
    table = Table("table3", "Table 3: Gaussian blur, key-region vs keypoints (the paper's Table 3)",
                  f"{setup.plan.setup_command} --only table3",
                  [Column("method"), Column("blur"), Column("reference size"), Column("lock rate", ".3f"),
                   Column("mean error m", ".2f"), Column("median m", ".2f"), Column("frames/s", ".2f"),
                   Column("paper reference size"), Column("paper mean error m"), Column("paper FPS", ".2f")],
                  notes=["Each row: `kr-locate fp2_300ft_blurK --mode M --index INDEX` (Flight Path #2 at 300 ft "
                         "re-flown with blur kernel K). Reference size: identities in the dictionary (key-region) or keypoints in the map index. "
                         "The paper's columns are its headline figures per method (no per-blur figures in DESIGN "
                         "§5); it did not run XFeat. The XFeat index is built on its first row (not timed)."],
                  plot=Plot("blur", ("mean error m",), series="method"))
    for blur in setup.plan.blurs:
        with steps.step(f"Table 3: fly Flight Path #2 at 300 ft with blur {blur}"):
            flight = _blurred(setup, blur)
        for name, (size, options, index, paper) in methods.items():
            with steps.step(f"Table 3: blur {blur}, {name}"):
                t = locate(flight, setup, *options, index=index)
            table.rows.append([name, blur, size(), t["lock_rate"], _error(t, "mean_error_m"),
                               _error(t, "median_error_m"), t["fps"], *paper])
    return table


TABLES: dict[str, Callable[[Setup, Steps], Table]] = {"table1": table1, "table2": table2, "table3": table3}
