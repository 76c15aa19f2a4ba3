"""Real UAV-to-satellite registration: which engine registers each UAV image to its satellite crop.

    kr-eval real OUT --only uav-satellite-pairs

Data: `shared/data/real/uav-satellite-pairs` (evaluation only; read in place, never copied).
Each UAV image is registered as a frame by the production `Registrar` at a cold start with
unknown scale (the satellite image is the map), and the provided correspondences are
reprojected through the homography it returns. They are themselves noisy (a homography fitted
to them leaves a median of ~4 px), so that floor is printed beside the engines.

The UAV images are not camera frames: they were rotated and resampled before publication, and
the correspondences' own homographies have local affine parts x1.4 and x1.5 anisotropic, which
the quality gate (built for frames off a near-nadir camera, x1.1) refuses. Each engine is
therefore run twice: with kr-locate's gate, and with its footprint limits opened to what such a
re-warped image may show (`PREWARPED`).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from affine import Affine

SCALES = (1.41, 1.0, 0.71, 0.5)  # satellite px per UAV px, unknown: swept in sqrt(2) steps
ENGINES = {"SIFT, CLAHE": ("sift", {"clahe": True}), "SIFT, raw": ("sift", {"clahe": False}),
           "XFeat, raw": ("xfeat", {"clahe": False}), "XFeat, CLAHE": ("xfeat", {"clahe": True}),
           "LightGlue ALIKED-rot, raw, half size": ("lightglue", {}),
           "LightGlue ALIKED-rot, raw, full size": ("lightglue", {"resize": 1.0}),
           "LighterGlue XFeat, raw": ("lightglue", {"features": "xfeat", "resize": 1.0})}
PREWARPED = {"max_anisotropy": 1.6, "max_aspect_change": 1.5, "max_corner_deviation_deg": 40.0}
"""Footprint limits for a published, already re-warped UAV image (kr-locate's: x1.1, x1.3, 25 deg)."""


@dataclass(frozen=True)
class Pair:
    name: str
    uav: Path
    satellite: Path
    query: Path | None  # correspondences in the UAV image
    reference: Path | None  # the same points in the satellite image
    gsd_m: float | None  # satellite metres per pixel, where known


def example_gsd_m(meta: Path, width: int, height: int) -> float:
    """Mean metres per pixel of exampleOfData/satellite.png from its corner lat/lons (metaData)."""
    from ..geo import ground_distance_m

    (lat0, lon0), (lat1, lon1) = (tuple(map(float, line.split())) for line in meta.read_text().splitlines()[:2])
    return (ground_distance_m(lat0, lon0, lat1, lon0) / height + ground_distance_m(lat0, lon0, lat0, lon1) / width) / 2


def pairs(data: Path) -> list[Pair]:
    ex = data / "exampleOfData"
    sat = cv2.imread(str(ex / "satellite.png"))
    return [Pair("aer_1 → sat_1", data / "aer_1.png", data / "sat_1.png", data / "matched_kpts_query",
                 data / "matched_kpts_reference", None),
            Pair("exampleOfData uav → satellite", ex / "uav.png", ex / "satellite.png", ex / "matched_kpts_query",
                 ex / "matched_kpts_reference", example_gsd_m(ex / "metaData", sat.shape[1], sat.shape[0])),
            Pair("aer_2 → sat_2", data / "aer_2.png", data / "sat_2.png", None, None, None)]


def rgb(path: Path) -> np.ndarray:
    return cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB)


def errors_px(hom: np.ndarray, query: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """Distances (satellite px) between the reference points and the query points mapped by `hom`
    (integer pixel indices, so +0.5 puts them at keyregion's pixel centres)."""
    mapped = cv2.perspectiveTransform((query + 0.5)[None].astype(np.float64), hom)[0]
    return np.linalg.norm(mapped - (reference + 0.5), axis=1)


def stats(err: np.ndarray, gsd_m: float | None) -> str:
    cells = [f"{np.median(err):.1f} / {err.mean():.1f} / {np.percentile(err, 90):.1f}"]
    scale = gsd_m or math.nan
    cells.append("–" if gsd_m is None else f"{np.median(err) * scale:.1f} / {err.mean() * scale:.1f} / "
                                            f"{np.percentile(err, 90) * scale:.1f}")
    return " | ".join(cells)


def anisotropy(hom: np.ndarray, pair: Pair) -> float:
    """Ratio of the singular values of `hom`'s local affine part at the UAV image's centre (the gate's check)."""
    from ..fitting import jacobian_at

    h, w = cv2.imread(str(pair.uav)).shape[:2]
    sv = np.linalg.svd(jacobian_at(hom, w / 2.0, h / 2.0), compute_uv=False)
    return float(sv[0] / sv[1])


def register(engine: str, options: dict, pair: Pair, scale: float | None = None, gate: dict | None = None):
    """The production cold start: index the satellite image, register the UAV image at unknown
    scale, or at `scale` (satellite px per UAV px) where it is given; `gate` overrides the
    registrar's footprint limits (`PREWARPED`)."""
    from ..geo import ReferenceMap
    from ..matchers import make_matcher
    from ..mapindex import IndexConfig, MapIndex
    from ..registration import IndexRegistrar, RegistrarConfig

    sat = rgb(pair.satellite)
    ref_map = ReferenceMap.from_array(sat, Affine(pair.gsd_m or 0.5, 0, 0.0, 0, -(pair.gsd_m or 0.5), 0.0),
                                      "EPSG:32637")
    matcher = make_matcher(engine, **options)
    start = time.perf_counter()
    index = MapIndex.build(ref_map, matcher, IndexConfig(tile_px=512))
    gsd = None if scale is None else scale * ref_map.gsd_m
    registrar = IndexRegistrar(index, matcher, RegistrarConfig(scale_pyramid=SCALES, **(gate or {})))
    reg = registrar.register(rgb(pair.uav), frame_gsd_m=gsd)
    return reg, time.perf_counter() - start


def overlay(path: Path, pair: Pair, hom: np.ndarray) -> None:
    """A PNG of the satellite image with the registered UAV image laid over it in a checkerboard:
    roads that run on across the squares' edges show the registration is right."""
    from ..plots import save_png

    sat, uav = rgb(pair.satellite), rgb(pair.uav)
    warped = cv2.warpPerspective(uav, hom, (sat.shape[1], sat.shape[0]))
    rows, cols = np.indices(sat.shape[:2])
    squares = ((rows // 64 + cols // 64) % 2 == 0) & (warped.max(axis=2) > 0)
    sat[squares] = warped[squares]
    save_png(path, sat)


def loftr_note() -> str:
    from ..errors import InputError
    from ..matchers import make_matcher

    try:
        make_matcher("loftr")
    except InputError as exc:
        return f"LoFTR: not run ({exc})."
    return "LoFTR: weights found but the pair evaluation has no prior to render a window from; not run."


def satellite_pairs_section(data: Path, work: Path) -> list[str]:
    """Markdown lines: per pair and engine, registered or not, inliers, error of the given correspondences."""
    import torch

    torch.set_num_threads(1)
    lines = ["## Real UAV → satellite pairs (`uav-satellite-pairs`)", "",
             "Command: `kr-eval real OUT --only uav-satellite-pairs`. Each UAV image is a frame registered by "
             f"`Registrar` at a cold start (no position, heading or scale: scales {', '.join(map(str, SCALES))} "
             "satellite px per UAV px tried) against its satellite image as the map; errors are those of the "
             "provided correspondences through the returned homography: median / mean / p90, in satellite px "
             "and (exampleOfData only, ~0.54 m/px from metaData) metres. Pair 2 has no correspondences: only "
             "whether a homography passed the footprint checks. Rows marked *oracle* are told the scale of the "
             "correspondences' own homography, to tell a failed scale search from failed matching. Rows marked "
             "*re-warped gate* open the footprint limits to what a published, already rotated and resampled image "
             f"may show (anisotropy x{PREWARPED['max_anisotropy']:g}, aspect x{PREWARPED['max_aspect_change']:g}, "
             f"corners {PREWARPED['max_corner_deviation_deg']:g}°; kr-locate's gate: x1.1, x1.3, 25°): the "
             "correspondences' own homographies (the floor rows) are more anisotropic than kr-locate's gate "
             "allows. One torch thread; seconds include indexing the satellite image.", "",
             "| pair | engine | registered | inliers / matches | error px | error m | scale | rotation | s |",
             "|---|---|---|---|---|---|---|---|---|"]
    registered: dict[str, tuple[Pair, str, np.ndarray]] = {}
    for pair in pairs(data):
        query = reference = None
        runs = [(label, engine, options, None, None) for label, (engine, options) in ENGINES.items()]
        runs += [(f"{label}, re-warped gate", engine, options, None, PREWARPED)
                 for label, (engine, options) in ENGINES.items()]
        if pair.query is not None:
            query, reference = np.loadtxt(pair.query), np.loadtxt(pair.reference)
            floor, mask = cv2.findHomography(query + 0.5, reference + 0.5, cv2.RANSAC, 5.0)
            oracle = math.sqrt(abs(np.linalg.det(floor[:2, :2])))
            lines.append(f"| {pair.name} | homography fitted to the correspondences (floor; anisotropy "
                         f"x{anisotropy(floor, pair):.2f}) | – | "
                         f"{int(mask.sum())} / {len(query)} | {stats(errors_px(floor, query, reference), pair.gsd_m)} "
                         f"| {oracle:.2f} | – | – |")
            runs += [(f"{label}, scale given ({oracle:.2f}, oracle)", engine, options, oracle, None)
                     for label, (engine, options) in ENGINES.items()]
        for label, engine, options, scale, gate in runs:
            reg, seconds = register(engine, options, pair, scale, gate)
            verdict = "yes" if reg.ok else f"no: {reg.reason}"
            if reg.ok and query is not None:
                err = stats(errors_px(reg.homography, query, reference), pair.gsd_m)
            else:
                err = "– | –"
            geometry = f"{reg.scale:.2f} | {reg.rotation_deg:.1f}°" if reg.ok else "– | –"
            lines.append(f"| {pair.name} | {label} | {verdict} | {reg.inliers} / {reg.matches} | {err} | {geometry} "
                         f"| {seconds:.1f} |")
            if reg.ok:
                registered.setdefault(pair.name, (pair, label, reg.homography))
    lines += ["", loftr_note(), ""]
    if registered:
        lines.append("Each pair's first registration laid over its satellite image (a checkerboard of 64 px squares: "
                     "roads run on across the squares' edges where it is right), written under OUT and not reproduced "
                     "here, since the satellite images are Google / Esri tiles for evaluation only:")
        lines.append("")
        for k, (pair, label, hom) in enumerate(registered.values()):
            png = work / f"satellite_pair{k}_overlay.png"
            overlay(png, pair, hom)
            lines.append(f"- {pair.name}, {label}: `{png.name}`")
        lines.append("")
    return lines

