"""A city to map flight by flight: a grid of districts, each a world of its own with its own
mapping flights, generated, rendered and written one district at a time.

A district is an ordinary `kr-sim world` (its own seed, lots, cars and other-day map) whose
centre lies `district_m` from its neighbours' in the city's local frame, so that together they
tile a `rows x cols` grid without overlap. Only one district's rasters are ever in memory, so the
city's size is bounded by disk, not memory: 4 x 4 districts of 500 m are 4 km^2, about 12 000
parked cars. Each district's flights are the paper's mapping flight (lawnmower at 300 ft over
its central 300 m), flown `flights_per_district` times with other sensor noise, as a fleet that
maps the same ground twice would: kr-map merges them into one identity a car.

The flights log GPS (1.5 m drift), so `kr-map --georef telemetry` maps them all at once with no
reference map (its self-calibration takes out the compass's bias); keypoint georeferencing works
district by district, against each `map.tif`.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import cv2
import numpy as np

from ..errors import InputError
from ..fileio import atomic_folder
from ..geo import LocalFrame
from .fly import FlightConfig, simulate_flight
from .paper import MAPPING
from .world import PAPER_SITE, WorldConfig, load_world, make_world, write_world

FORMAT = "keyregion-city"
VERSION = 1
MAX_SIDE = 20            # districts a side
PREVIEW_PX = 2000        # side of the whole city's preview


@dataclass(frozen=True)
class CityConfig:
    """Everything that decides a city; the same config gives the same bytes, district by district."""

    rows: int = 2
    cols: int = 2
    district_m: float = 500.0
    flights_per_district: int = 1
    fps: float = MAPPING.fps
    seed: int = 0
    gsd_m: float = 0.05
    map_gsd_m: float = 0.15
    lat: float = PAPER_SITE[0]
    lon: float = PAPER_SITE[1]

    def __post_init__(self) -> None:
        if not (1 <= self.rows <= MAX_SIDE and 1 <= self.cols <= MAX_SIDE):
            raise InputError(f"a city is 1 to {MAX_SIDE} districts a side, got {self.rows}x{self.cols}")
        if not 0 <= self.flights_per_district <= 10:
            raise InputError(f"flights per district must be 0 to 10, got {self.flights_per_district}")
        if self.district_m < MAPPING.area_m + 100.0:
            raise InputError(f"a district must be at least {MAPPING.area_m + 100.0:.0f} m (the mapping flight covers "
                             f"{MAPPING.area_m:.0f} m), got {self.district_m}")
        self.district(0, 0)   # the world's own checks (resolutions, lat/lon)

    def district(self, row: int, col: int) -> WorldConfig:
        """District (row, col)'s world: row 0 is the north edge, col 0 the west; its seed is
        `seed * 1000 + row * cols + col`, so no two districts of one city share a layout."""
        e = (col - (self.cols - 1) / 2) * self.district_m
        n = ((self.rows - 1) / 2 - row) * self.district_m
        lat, lon = LocalFrame(self.lat, self.lon).to_latlon(e, n)
        return WorldConfig(seed=self.seed * 1000 + row * self.cols + col, size_m=self.district_m, gsd_m=self.gsd_m,
                           map_gsd_m=self.map_gsd_m, lat=round(float(lat), 9), lon=round(float(lon), 9))

    def flight(self, row: int, col: int, k: int) -> FlightConfig:
        """The k-th mapping flight over district (row, col)."""
        return replace(MAPPING, fps=self.fps, seed=MAPPING.seed + 1000 * self.district(row, col).seed + 7 * k)


def district_name(row: int, col: int) -> str:
    return f"r{row}c{col}"


def write_city(config: CityConfig, out: str | Path, overwrite: bool = False, progress: bool = True) -> dict:
    """Write OUT/city.json, OUT/preview.png and, per district, OUT/rRcC/world and its flights
    OUT/rRcC/mapK; the whole folder appears atomically. Returns a summary for the CLI."""
    from ..progress import bar as progress_bar

    start = time.perf_counter()
    tile = max(1, PREVIEW_PX // max(config.rows, config.cols))
    preview = np.zeros((tile * config.rows, tile * config.cols, 3), np.uint8)
    districts = []
    cells = [(r, c) for r in range(config.rows) for c in range(config.cols)]
    with atomic_folder(out, overwrite) as tmp, \
            progress_bar(cells, desc="city", unit="district", disable=not progress) as bar:
        for row, col in bar:
            name, world_config = district_name(row, col), config.district(row, col)
            written = write_world(make_world(world_config), tmp / name / "world", progress=False)
            world = load_world(tmp / name / "world")
            flights = []
            for k in range(config.flights_per_district):
                simulate_flight(world, config.flight(row, col, k), tmp / name / f"map{k}", progress=False)
                flights.append(f"{name}/map{k}")
            picture = cv2.imread(str(tmp / name / "world" / "preview.png"))
            preview[row * tile:(row + 1) * tile, col * tile:(col + 1) * tile] = \
                cv2.resize(picture, (tile, tile), interpolation=cv2.INTER_AREA)
            districts.append({"name": name, "row": row, "col": col, "world": f"{name}/world", "flights": flights,
                              "centre": {"lat": world_config.lat, "lon": world_config.lon},
                              "cars": written["cars"], "lots": written["lots"]})
        if not cv2.imwrite(str(tmp / "preview.png"), preview):
            raise OSError(f"could not write {tmp / 'preview.png'}")
        doc = {"format": FORMAT, "version": VERSION, "config": asdict(config), "districts": districts}
        (tmp / "city.json").write_text(json.dumps(doc, indent=1) + "\n")
    return {"city": str(out), "districts": len(districts), "cars": sum(d["cars"] for d in districts),
            "flights": [str(Path(out) / f) for d in districts for f in d["flights"]],
            "area_km2": round(len(districts) * (config.district_m / 1000) ** 2, 3),
            "seconds": round(time.perf_counter() - start, 2)}
