"""kr-locate's keypoint engines on the paper setup: map of the same day vs another day, CLAHE
on vs off, cold start from no prior at all, and the cost of fine tracking on a 4x larger map.

    make benchmark ... --only keypoints     (python benchmarks/run.py docs/BENCHMARKS.md --only keypoints)

`setup` reuses a `kr-sim paper` folder (else one is made in the work folder); indexes are
cached in the work folder, so a second run only localizes (building them takes ~3 min of a
first quick run on 2 cores).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

ENGINES = ("sift", "xfeat", "lightglue")
LOCK_M = 10.0  # a cold-start fix within this of the truth is a lock; a farther one is a wrong lock
FLIGHT = "fp2_300ft"  # Flight Path #2 at 300 ft, 1280x720


@dataclass(frozen=True)
class Run:
    """One localized (part of a) flight: kr-locate's summary figures."""

    frames: int
    lock_rate: float
    mean_error_m: float
    register_s: float  # median seconds per frame of registration
    fps: float


def paper_setup(work: Path, setup: Path | None) -> Path:
    """The `kr-sim paper` folder to measure on: the one given, or one made in `work`."""
    from ..sim.paper import make_paper_setup

    if setup is not None:
        return setup
    setup = work / "paper0"
    if not setup.exists():
        make_paper_setup(setup, progress=False)
    return setup


def larger_map(src: Path, out: Path) -> Path:
    """A map of 4x the area: `src` and three mirrored copies east, south and south-east of it, so
    the original stays where it was (same origin and resolution) and the flight still over it."""
    import rasterio

    from ..geo import write_geotiff

    if out.exists():
        return out
    with rasterio.open(src) as f:
        image, transform, crs = np.moveaxis(f.read([1, 2, 3]), 0, -1), f.transform, f.crs
    top = np.hstack([image, image[:, ::-1]])
    write_geotiff(out, np.ascontiguousarray(np.vstack([top, top[::-1]])), transform, crs, jpeg_quality=88)
    return out


def index_for(ref_map, engine: str, path: Path, **options):
    from ..matchers import make_matcher
    from ..mapindex import MapIndex

    return MapIndex.open_or_build(ref_map, path, make_matcher(engine, **options))


def track(flight, ref_map, index) -> Run:
    """kr-locate --mode ENGINE over `flight`: the filter and tracker as the command runs them."""
    from ..localization import KeypointLocalizer, locate_flight, stage_seconds
    from ..registration import IndexRegistrar
    from ..tracks import track_summary, with_errors

    start = time.perf_counter()
    results = list(locate_flight(flight, KeypointLocalizer(ref_map, IndexRegistrar(index), flight.camera),
                                 progress=False))
    seconds = time.perf_counter() - start
    summary = track_summary(with_errors([r.point for r in results], flight.truth()))
    return Run(len(results), summary["lock_rate"], summary.get("mean_error_m", math.nan),
               stage_seconds(results)["register"], len(results) / seconds)


def cold_starts(flight, ref_map, index, frames: list[int]) -> tuple[int, int, float]:
    """(true locks, wrong locks, median seconds) of frames registered with no prior at all: no
    position, heading or scale (the barometer is not read; the registrar's scale pyramid runs)."""
    from ..geo import ground_distance_m
    from ..registration import IndexRegistrar, camera_position

    truth = {row.frame: row for row in flight.truth()}
    registrar, good, wrong, times = IndexRegistrar(index), 0, 0, []
    for frame in frames:
        reg = registrar.register(flight.read_frame(frame))
        times.append(reg.seconds)
        if reg.ok:
            fix = camera_position(reg, flight.camera, ref_map)
            lat, lon = ref_map.pixel_to_latlon(fix.u, fix.v)
            near = ground_distance_m(lat, lon, truth[frame].lat, truth[frame].lon) <= LOCK_M
            good, wrong = good + near, wrong + (not near)
    return good, wrong, float(np.median(times))


def _row(name: str, run: Run) -> str:
    return (f"| {name} | {run.frames} | {run.lock_rate:.3f} | {run.mean_error_m:.2f} m | {run.register_s:.3f} s "
            f"| {run.fps:.2f} |")


def keypoint_section(work: Path, quick: bool, setup: Path | None = None) -> list[str]:
    """Markdown lines for the keypoint modes (see the module docstring)."""
    import torch

    from ..flight import Flight
    from ..geo import ReferenceMap
    from ..matchers import MATCHERS

    torch.set_num_threads(1)  # on shared cores one thread was steadier and faster than two
    work.mkdir(parents=True, exist_ok=True)
    setup = paper_setup(work, setup)
    flight = Flight.open(setup / FLIGHT)
    n = 8 if quick else len(flight.telemetry)
    part = replace(flight, telemetry=flight.telemetry[:n])
    maps = {"other-day": ReferenceMap.open(setup / "world" / "map.tif"),
            "same-day": ReferenceMap.open(setup / "world" / "map_same_day.tif")}
    rows = flight.telemetry
    cold_frames = [rows[i].frame for i in np.linspace(0, len(rows) - 1, 2 if quick else 4).round().astype(int)]
    big = ReferenceMap.open(larger_map(setup / "world" / "map.tif", work / "map_4x.tif"))
    lines = [f"## Keypoint modes: same-day vs other-day map, CLAHE, cold start, map size ({'quick' if quick else 'full'})",
             "", f"`make benchmark` (`--only keypoints`): `kr-locate {FLIGHT} --mode "
             f"ENGINE --map MAP` (the first {n} frames, {flight.camera.width}×{flight.camera.height}) with the "
             "filter and tracker as the command runs them; one torch thread. Same-day map: "
             "`world/map_same_day.tif` (the flight-day scene with its cars at the map's 0.15 m/px); other-day: "
             "`world/map.tif`. Registration time is the per-frame median.", "",
             "| engine, map | frames | lock rate | mean error | register | frames/s |", "|---|---|---|---|---|---|"]
    cold_rows, size_rows = [], []
    for engine in ENGINES:
        indexes = {name: index_for(ref_map, engine, work / f"{engine}_{name}.npz") for name, ref_map in maps.items()}
        runs = {name: track(part, maps[name], index) for name, index in indexes.items()}
        lines += [_row(f"{engine}, {name}", run) for name, run in runs.items()]
        other, index = maps["other-day"], indexes["other-day"]
        if quick and engine != "sift":
            continue  # a learned engine's cold start alone takes minutes a frame: measured without --quick
        if not quick:
            clahe = not MATCHERS[engine].default_preprocess.clahe
            flipped = index_for(other, engine, work / f"{engine}_other-day_clahe_{'on' if clahe else 'off'}.npz",
                                clahe=clahe)
            lines.append(_row(f"{engine}, other-day, CLAHE {'on' if clahe else 'off'} (not the default)",
                              track(part, other, flipped)))
        good, wrong, seconds = cold_starts(flight, other, index, cold_frames)
        cold_rows.append(f"| {engine} | {len(cold_frames)} | {good / len(cold_frames):.2f} | {wrong} | {seconds:.1f} s |")
        large = track(part, big, index_for(big, engine, work / f"{engine}_4x.npz"))
        size_rows.append(f"| {engine} | {other.width}×{other.height} | {large.frames} | "
                         f"{runs['other-day'].register_s:.3f} s | {big.width}×{big.height} | {large.register_s:.3f} s | "
                         f"{large.lock_rate:.3f} |")
    lines += ["", f"Cold start: frames spread over the flight, each registered alone by `Registrar.register(frame)` "
              "with no position, heading or scale (every sector of the other-day map, scales 1, 0.5, 0.25; XFeat and "
              f"LightGlue also at 4 quarter turns). A lock is a camera fix within {LOCK_M:.0f} m of the truth.", "",
              "| engine | frames | lock rate | wrong locks | s per frame |", "|---|---|---|---|---|", *cold_rows,
              "", "Fine tracking cost against map area: the same frames tracked on the other-day map and on a map of "
              "4× its area (it and three mirrored copies: the flown area unchanged).", "",
              "| engine | map px | frames | register | 4× map px | register | lock rate on 4× |",
              "|---|---|---|---|---|---|---|", *size_rows, ""]
    return lines

