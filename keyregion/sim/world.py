"""A synthetic world on disk: the flight-day scene and a reference map from another day.

```
WORLD/world.json          scene layout, lights, flight-day `cars` and map-day `reference_cars`
WORLD/ground.tif          flight-day orthophoto without cars (cars are drawn per flight, so a
                          flight can move some of them), at the world's fine resolution
WORLD/map.tif             the reference map: another day's cars and light, satellite-like resolution
WORLD/map_same_day.tif    the flight-day scene at map resolution (a same-day map, for comparisons)
WORLD/preview.png         the flight-day scene with its cars, downsampled, for people to look at
```
All rasters are north-up GeoTIFFs in the world's local transverse Mercator frame, so grid
north is true north and metres are metres.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np
import rasterio
from affine import Affine
from rasterio.errors import RasterioIOError

from ..errors import InputError
from ..fileio import atomic_folder, read_json
from ..geo import LocalFrame, write_geotiff
from ..text import typed
from .render import Light, draw_cars, render_day, render_ground
from .scene import Car, Scene, generate_scene, park_cars, scene_from_json, scene_to_json

FORMAT = "keyregion-world"
VERSION = 1
PAPER_SITE = (40.0471, -83.1287)  # the key-region paper's test area (Columbus, Ohio)


@dataclass(frozen=True)
class WorldConfig:
    """Everything that decides a world; the same config and seed give the same bytes."""

    seed: int = 0
    size_m: float = 500.0
    gsd_m: float = 0.05
    map_gsd_m: float = 0.15
    lat: float = PAPER_SITE[0]
    lon: float = PAPER_SITE[1]
    occupancy: float = 0.62
    reference_occupancy: float = 0.55
    reference_kept: float = 0.1  # long-stay cars still in the same stall on the map day

    def __post_init__(self) -> None:
        if not 100.0 <= self.size_m <= 2000.0:
            raise InputError(f"world size {self.size_m} m is out of range; use 100 to 2000 m")
        if not 0.01 <= self.gsd_m <= self.map_gsd_m <= 2.0:
            raise InputError("resolutions must satisfy 0.01 <= gsd <= map gsd <= 2.0 m per pixel")
        if not (-85.0 <= self.lat <= 85.0 and -180.0 <= self.lon <= 180.0):
            raise InputError(f"world centre lat {self.lat}, lon {self.lon} is off the map; use |lat| <= 85, "
                             "|lon| <= 180")
        if not all(0.0 <= v <= 1.0 for v in (self.occupancy, self.reference_occupancy, self.reference_kept)):
            raise InputError("occupancy, reference_occupancy and reference_kept are shares in [0, 1]")


@dataclass(frozen=True)
class World:
    config: WorldConfig
    scene: Scene
    cars: tuple[Car, ...]
    reference_cars: tuple[Car, ...]
    light: Light
    reference_light: Light
    root: Path | None = None

    @property
    def frame(self) -> LocalFrame:
        return LocalFrame(self.config.lat, self.config.lon)

    def transform(self, gsd_m: float) -> Affine:
        """Pixel (corner convention) → local metres for a raster of the whole world."""
        return Affine(gsd_m, 0.0, -self.scene.width_m / 2, 0.0, -gsd_m, self.scene.height_m / 2)

    def ground_image(self) -> np.ndarray:
        """The flight-day orthophoto without cars (RGB uint8)."""
        if self.root is None:
            raise ValueError("world has not been written yet")
        path = self.root / "ground.tif"
        try:
            with rasterio.open(path) as src:
                return np.ascontiguousarray(np.moveaxis(src.read([1, 2, 3]), 0, -1))
        except (RasterioIOError, IndexError) as exc:
            raise InputError(f"{path}: cannot read the world's orthophoto ({str(exc).splitlines()[0]}); "
                             "regenerate the world with kr-sim world") from None

    def cars_to_json(self, cars: tuple[Car, ...] | list[Car]) -> list[dict]:
        lat, lon = self.frame.to_latlon(np.array([c.e for c in cars]), np.array([c.n for c in cars]))
        return [{**c.to_json(), "lat": round(float(a), 8), "lon": round(float(o), 8)}
                for c, a, o in zip(cars, lat, lon)]


def make_world(config: WorldConfig) -> World:
    """Lay out the scene, park the flight-day cars, and park another day's cars for the map."""
    rng = np.random.default_rng(config.seed)
    scene = generate_scene(rng, config.size_m, config.size_m)
    cars = park_cars(np.random.default_rng([config.seed, 1]), scene.lots, config.occupancy)
    ref_rng = np.random.default_rng([config.seed, 2])
    kept = [c for c in cars if ref_rng.random() < config.reference_kept]
    others = [c for c in park_cars(ref_rng, scene.lots, config.reference_occupancy)
              if all(math.hypot(c.e - k.e, c.n - k.n) > 3.0 for k in kept)]
    first = max((c.id for c in cars), default=0) + 1
    reference = kept + [replace(c, id=first + i) for i, c in enumerate(others)]
    light = Light(235.0 + rng.uniform(-15, 15), 42.0 + rng.uniform(-5, 5), 1.0, (1.04, 1.0, 0.94), 0.55, 0.0)
    ref_light = Light(135.0 + rng.uniform(-15, 15), 58.0 + rng.uniform(-5, 5), 0.95, (0.96, 1.0, 1.05), 0.45, 0.18)
    return World(config, scene, tuple(cars), tuple(reference), light, ref_light)


def write_world(world: World, out: str | Path, overwrite: bool = False, progress: bool = True) -> dict:
    """Render and write the world folder atomically; returns a summary for the CLI."""
    from ..progress import bar as progress_bar

    cfg, scene = world.config, world.scene
    start = time.perf_counter()
    crs = world.frame.crs
    with atomic_folder(out, overwrite) as tmp, \
            progress_bar(total=4, desc="world", unit="step", disable=not progress) as bar:
        ground = render_ground(scene, world.light, cfg.gsd_m, cfg.seed)
        write_geotiff(tmp / "ground.tif", ground, world.transform(cfg.gsd_m), crs, jpeg_quality=92)
        bar.update()
        draw_cars(ground, world.cars, world.light, cfg.gsd_m, scene.width_m, scene.height_m)
        map_size = (round(scene.width_m / cfg.map_gsd_m), round(scene.height_m / cfg.map_gsd_m))
        same_day = cv2.resize(ground, map_size, interpolation=cv2.INTER_AREA)
        write_geotiff(tmp / "map_same_day.tif", same_day, world.transform(cfg.map_gsd_m), crs, jpeg_quality=90)
        preview = cv2.resize(ground, (2000, round(2000 * scene.height_m / scene.width_m)), interpolation=cv2.INTER_AREA)
        cv2.imwrite(str(tmp / "preview.png"), cv2.cvtColor(preview, cv2.COLOR_RGB2BGR))
        del ground
        bar.update()
        # the map day is rendered finer than it is stored, as an aerial survey is resampled
        fine = min(cfg.gsd_m * 2, cfg.map_gsd_m)
        reference = render_day(scene, world.reference_cars, world.reference_light, fine, cfg.seed + 7919)
        reference = cv2.resize(reference, map_size, interpolation=cv2.INTER_AREA)
        write_geotiff(tmp / "map.tif", reference, world.transform(cfg.map_gsd_m), crs, jpeg_quality=88)
        bar.update()
        doc = world_to_json(world)
        (tmp / "world.json").write_text(json.dumps(doc, indent=1) + "\n")
        bar.update()
    return {"world": str(out), "cars": len(world.cars), "reference_cars": len(world.reference_cars),
            "lots": len(scene.lots), "size_m": cfg.size_m, "gsd_m": cfg.gsd_m, "map_gsd_m": cfg.map_gsd_m,
            "seconds": round(time.perf_counter() - start, 2)}


def world_to_json(world: World) -> dict:
    cfg = world.config
    return {
        "format": FORMAT, "version": VERSION,
        "config": cfg.__dict__,
        "origin": {"lat": cfg.lat, "lon": cfg.lon},
        "crs": world.frame.crs.to_wkt(),
        "size_m": [world.scene.width_m, world.scene.height_m],
        "gsd_m": cfg.gsd_m,
        "ground": "ground.tif",
        "map": {"path": "map.tif", "gsd_m": cfg.map_gsd_m, "same_day": "map_same_day.tif"},
        "light": world.light.to_json(),
        "reference_light": world.reference_light.to_json(),
        "cars": world.cars_to_json(world.cars),
        "reference_cars": world.cars_to_json(world.reference_cars),
        "scene": scene_to_json(world.scene),
    }


def load_world(root: str | Path) -> World:
    """Open a world folder written by `write_world`, with a clear error for anything else
    (world.json is parsed as untrusted data and checked field by field)."""
    root = Path(root)
    path = root / "world.json"
    if not path.is_file():
        raise InputError(f"{root}: not a world folder (no world.json); create one with `kr-sim world {root}`")
    doc = read_json(path)
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise InputError(f"{path}: not a keyregion world file (format "
                         f"{doc.get('format') if isinstance(doc, dict) else None!r})")
    if doc.get("version") != VERSION:
        raise InputError(f"{path}: world version {doc.get('version')} is not supported (expected {VERSION})")
    try:
        world = World(
            typed(WorldConfig, doc["config"], "config"), scene_from_json(doc["scene"]),
            _cars(doc, "cars"), _cars(doc, "reference_cars"),
            Light.from_json(doc["light"]), Light.from_json(doc["reference_light"], "reference_light"), root,
        )
    except KeyError as exc:
        raise InputError(f"{path}: damaged world file (no {exc}); regenerate it with kr-sim world") from None
    except ValueError as exc:  # InputError from WorldConfig's ranges too
        raise InputError(f"{path}: damaged world file ({exc}); regenerate it with kr-sim world") from None
    for name in ("ground.tif", "preview.png"):
        if not (root / name).is_file():
            raise InputError(f"{root / name}: missing from the world folder; regenerate it with kr-sim world")
    return world


def _cars(doc: dict, key: str) -> tuple[Car, ...]:
    """The cars under `key`, each checked, with the lat/lon the file gives readers (kr-eval scores
    identities by them) finite and on the globe, though the simulator itself flies by e/n."""
    cars = typed(tuple[Car, ...], doc[key], key)
    for i, car in enumerate(doc[key]):
        lat, lon = typed(float, car.get("lat"), f"{key}[{i}].lat"), typed(float, car.get("lon"), f"{key}[{i}].lon")
        if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0):
            raise ValueError(f"{key}[{i}]: lat {lat}, lon {lon} is off the globe")
    return cars
