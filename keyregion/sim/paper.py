"""The key-region paper's experimental setup as one synthetic data set.

One world; Flight Path #1 (lawnmower mapping flight at 300 ft); Flight Path #2 (a different,
meandering path) at 200 ft and 300 ft later the same afternoon, with a few cars moved, gone
or new; the reference map from another day. Optionally Flight Path #2 at 300 ft with the
Gaussian blur kernels of the paper's Table 3. `quick` is the same world and paths flown at
half the frame rate (half the frames, every car still seen about five times while mapping), for
a benchmark run of minutes, not an hour; a smaller world would fly over streets without
parking and measure that instead of the method.
"""

from __future__ import annotations

import time
from dataclasses import replace
from pathlib import Path

from ..fileio import atomic_folder
from .fly import FEET, FlightConfig, simulate_flight
from .world import WorldConfig, load_world, make_world, write_world

AREA_M = 300.0  # the mapped block; both paths stay over it
MAPPING = FlightConfig(path="lawnmower", altitude_m=300 * FEET, speed_mps=10.0, fps=1.0, area_m=AREA_M,
                       line_overlap=0.35, seed=1)
LOCALIZATION = FlightConfig(path="meander", speed_mps=8.0, fps=1.0, area_m=AREA_M * 0.8, moved_fraction=0.05,
                            removed_fraction=0.03, added_fraction=0.03, seed=2)
BLURS = (3, 5, 7)
QUICK_FPS_SCALE = 0.5  # at 10 m/s and 0.5 frames/s a 300 ft frame still overlaps the next by 70 %


def paper_flights(with_blur: bool = False, quick: bool = False, seed: int = 0) -> dict[str, FlightConfig]:
    """Folder name → flight config, in the order they are flown (seeded as `make_paper_setup` flies them)."""
    scale = QUICK_FPS_SCALE if quick else 1.0
    mapping, later = (replace(c, fps=c.fps * scale) for c in (MAPPING, LOCALIZATION))
    flights = {
        "fp1_300ft": mapping,
        "fp2_200ft": replace(later, altitude_m=200 * FEET),
        "fp2_300ft": replace(later, altitude_m=300 * FEET),
    }
    if with_blur:
        flights |= {f"fp2_300ft_blur{k}": replace(later, altitude_m=300 * FEET, blur=k) for k in BLURS}
    return {name: replace(config, seed=config.seed + 1000 * seed) for name, config in flights.items()}


def make_paper_setup(out: str | Path, seed: int = 0, with_blur: bool = False, overwrite: bool = False,
                     progress: bool = True, quick: bool = False) -> dict:
    """Write OUT/world and one flight folder per flight; the whole folder appears atomically."""
    start = time.perf_counter()
    summary: dict = {"setup": str(out), "flights": {}}
    with atomic_folder(out, overwrite) as tmp:
        summary["world"] = write_world(make_world(WorldConfig(seed=seed)), tmp / "world", progress=progress)
        summary["world"]["world"] = str(Path(out) / "world")
        world = load_world(tmp / "world")
        for name, config in paper_flights(with_blur, quick, seed).items():
            result = simulate_flight(world, config, tmp / name, progress=progress)
            summary["flights"][name] = {k: result[k] for k in ("frames", "path", "altitude_m", "length_m", "seconds")}
    summary["seconds"] = round(time.perf_counter() - start, 2)
    return summary
