"""kr-map: a mapping flight → an identity dictionary (paper, section 3; DESIGN.md §2).

    georeference → detect → project → associate → encode → dictionary

Pass 1 walks the frames once: each is georeferenced (`georeference.py`), its cars detected
(`detection/`), and every box projected to the ground by its four corners. Boxes cut by the
frame border are dropped there: a partial car is seen whole in a neighbouring frame, and its
cut box would neither match the whole one by IoU nor make a fair crop. After the flight the
ground boxes are associated into identities (`association.py`). Pass 2 cuts canonical crops
of up to `views_per_identity` sightings per identity, spread over the flight; the
Omni-Modeler is fitted on them (no labels) and encodes them. The dictionary lists every
detection, with a descriptor on the encoded views: those are what kr-locate's nearest
neighbours search, and they keep a dictionary to a few kB per car.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np

from .camera import Intrinsics, apply_homography
from .association import GroundDetection, GroundIdentity, associate
from .detection.sliced import Detection
from .dictionary import DetectionRecord, Identity, IdentityDictionary
from .encoders import Crop, OmniModeler
from .errors import InputError
from .flight import Flight, TelemetryRow, frame_name
from .georeference import FrameGeoref, Georeferencer, project_box
from .progress import bar as progress_bar
from .threads import per_frame_threads

DetectionSource = Callable[[str, "np.ndarray | None"], list[Detection]]


@dataclass(frozen=True)
class MappingConfig:
    """Every knob of kr-map besides the georeferencer and the detector (which are passed in).

    IoU threshold: two boxes of one car from two frames overlap only as well as the detector
    places them. The built-in detector's boxes match the true ones at a median IoU of 0.79,
    so two sightings of one car often overlap at 0.6-0.7, and at the paper's 0.8 most cars
    split into several identities (benchmark Table 1: precision 0.85, recall 0.89 with
    support filtering). At 0.3 neighbouring parked cars still do not join (they barely
    overlap) and precision and recall are both over 0.95. `min_support` removes the false
    detections, which come once where a parked car is detected in most frames over it.
    Four views per identity keep k-NN voting possible (k = 5 over several identities' views)
    and the dictionary to ~20 kB per car; encoding time grows with the number of views.
    """

    iou_threshold: float = 0.3          # best on the benchmark (Table 1); the paper's best was 0.8, see below
    min_detections: int = 1             # identities seen fewer times are dropped
    min_support: float = 0.4            # ... or seen in a smaller share of the frames that had them in view
    support_margin_px: float = 30.0     # "in view": this far inside the frame (a whole car fits)
    views_per_identity: int = 4         # encoded sightings per identity
    edge_margin_px: float = 2.0         # boxes this close to the frame border are cut cars
    encoder: dict = field(default_factory=dict)  # OmniModeler parameters, e.g. backbone (its defaults otherwise)

    def __post_init__(self) -> None:
        if not 0.0 < self.iou_threshold <= 1.0:
            raise InputError(f"--iou-threshold {self.iou_threshold} must be in (0, 1]")
        if self.min_detections < 1 or self.views_per_identity < 1:
            raise InputError("--min-detections and --views-per-identity must be at least 1")
        if not 0.0 <= self.min_support <= 1.0:
            raise InputError(f"--min-support {self.min_support} must be in [0, 1] (a share of the frames)")


@dataclass
class MappingResult:
    """The dictionary and what went into it, for summaries, plots and evaluation. `seconds`: each
    stage's own time (detection runs beside georeferencing, so they overlap); `wall_s`: the whole
    mapping's, None where its stages ran apart (one flight of a distributed kr-map: their sum then)."""

    dictionary: IdentityDictionary
    georefs: list[FrameGeoref]
    detections: list[GroundDetection]
    identities: list[GroundIdentity]
    seconds: dict[str, float]
    wall_s: float | None = None

    def summary(self) -> dict:
        frames = len(self.georefs)
        registered = sum(g.ok for g in self.georefs)
        n = len(self.identities)
        total = sum(self.seconds.values()) if self.wall_s is None else self.wall_s
        reasons: dict[str, int] = {}
        for g in self.georefs:
            if not g.ok:
                reasons[g.reason] = reasons.get(g.reason, 0) + 1
        return {
            "frames": frames, "registered_frames": registered, "skipped_frames": reasons,
            "detections": len(self.detections), "identities": n,
            "avg_detections": round(sum(len(i.members) for i in self.identities) / n, 2) if n else 0.0,
            "encoded_views": sum(len([d for d in i.detections if d.descriptor is not None])
                                 for i in self.dictionary.identities),
            "seconds": round(total, 2), "fps": round(frames / total, 2) if total else 0.0,
            "stage_seconds": {k: round(v, 2) for k, v in self.seconds.items()},
        }


def _inside(bbox: tuple[float, float, float, float], width: int, height: int, margin: float) -> bool:
    x1, y1, x2, y2 = bbox
    return x1 >= margin and y1 >= margin and x2 <= width - margin and y2 <= height - margin


def spread_views(members: tuple[int, ...], k: int) -> list[int]:
    """Up to k members evenly spaced over the flight (members are in frame order)."""
    if len(members) <= k:
        return list(members)
    return [members[i] for i in np.unique(np.linspace(0, len(members) - 1, k).round().astype(int))]


def ground_detections(flight: Flight, georeferencer: Georeferencer, detections: DetectionSource,
                      config: MappingConfig = MappingConfig(), progress: bool = True,
                      rows: Sequence[TelemetryRow] | None = None
                      ) -> tuple[list[FrameGeoref], list[GroundDetection], dict[str, float]]:
    """Pass 1: every frame georeferenced, its whole cars detected and projected to the ground
    (or only `rows`, a run of the flight's frames: a task of a distributed kr-map). The next frame
    is decoded, and this frame's cars detected, in threads while this frame is georeferenced."""
    seconds = {"georeference": 0.0, "detect": 0.0}
    width, height = flight.camera.width, flight.camera.height
    needs_image = georeferencer.method == "keypoints" or getattr(detections, "needs_image", True)
    rows = flight.telemetry if rows is None else rows
    frames = flight.read_ahead(rows) if needs_image else ((row, None) for row in rows)
    georefs: list[FrameGeoref] = []
    found: list[GroundDetection] = []
    bar = progress_bar(frames, desc="kr-map", unit="frame", total=len(rows), disable=not progress)
    with ThreadPoolExecutor(max_workers=1, thread_name_prefix="kr-detect") as pool:
        for row, image in bar:
            detected = pool.submit(_timed, detections, frame_name(row.frame), image)
            start = time.perf_counter()
            georef = georeferencer(row, image)
            georefs.append(georef)
            seconds["georeference"] += time.perf_counter() - start
            dets, detect_s = detected.result()
            seconds["detect"] += detect_s
            if not georef.ok:
                continue
            for det in dets:
                if _inside(det.bbox, width, height, config.edge_margin_px):
                    found.append(GroundDetection(row.frame, det.bbox, det.score, project_box(georef, det.bbox),
                                                 georef.gsd_m(det.center)))
            bar.set_postfix(registered=sum(g.ok for g in georefs), detections=len(found))
    return georefs, found, seconds


def _timed(detections: DetectionSource, name: str, image: np.ndarray | None) -> tuple[list[Detection], float]:
    start = time.perf_counter()
    dets = list(detections(name, image))
    return dets, time.perf_counter() - start


def sightings_in_view(georefs: Sequence[FrameGeoref], centers_en: np.ndarray, width: int, height: int,
                      margin_px: float) -> np.ndarray:
    """How many georeferenced frames saw each ground point at least `margin_px` inside the frame."""
    counts = np.zeros(len(centers_en), int)
    for g in georefs:
        if g.ok:
            uv = apply_homography(np.linalg.inv(g.image_to_ground), centers_en)
            counts += ((uv[:, 0] >= margin_px) & (uv[:, 0] <= width - margin_px)
                       & (uv[:, 1] >= margin_px) & (uv[:, 1] <= height - margin_px))
    return counts


def supported(identities: Sequence[GroundIdentity], georefs: Sequence[FrameGeoref], camera: Intrinsics,
              config: MappingConfig) -> list[GroundIdentity]:
    """The identities seen often enough: at least `min_detections` times, and in at least
    `min_support` of the frames that had them well in view (a false detection comes once, a
    parked car in most frames over it)."""
    if not identities:
        return []
    centres = np.stack([i.center_en for i in identities])
    in_view = np.maximum(sightings_in_view(georefs, centres, camera.width, camera.height, config.support_margin_px), 1)
    return [i for i, n in zip(identities, in_view) if len(i.members) >= config.min_detections
            and len(i.members) / n >= config.min_support]


def map_flight(flight: Flight, georeferencer: Georeferencer, detections: DetectionSource,
               config: MappingConfig = MappingConfig(), encoder: OmniModeler | None = None,
               progress: bool = True) -> MappingResult:
    """Build the identity dictionary of one mapping flight.

    `detections` is a `ModelDetections` or `FileDetections` (anything called with a frame's
    file name and pixels); `encoder` an already fitted Omni-Modeler (another dictionary's, so
    that two dictionaries can be merged) or None to fit one on this flight's crops.
    """
    began = time.perf_counter()
    with per_frame_threads():   # see threads.py; fitting, below, keeps the process's threads
        georefs, found, seconds = ground_detections(flight, georeferencer, detections, config, progress)
    start = time.perf_counter()
    identities = flight_identities(flight, georefs, found, config)
    seconds["associate"] = time.perf_counter() - start

    encoder = encoder if encoder is not None else OmniModeler(**config.encoder)
    views = encoded_views(identities, config)
    start = time.perf_counter()
    crops = view_crops(flight, found, views, encoder, progress)
    seconds["crop"] = time.perf_counter() - start
    if not hasattr(encoder, "layer_models_"):
        start = time.perf_counter()
        encoder.fit(list(crops.values()))
        seconds["fit"] = time.perf_counter() - start
    start = time.perf_counter()
    vectors = dict(zip(views, encoder.transform([crops[v] for v in views])))
    seconds["encode"] = time.perf_counter() - start

    dictionary = flight_dictionary(flight, georeferencer, detections, config, encoder, found, identities, georefs,
                                   vectors)
    return MappingResult(dictionary, georefs, found, identities, seconds, time.perf_counter() - began)


def flight_identities(flight: Flight, georefs: Sequence[FrameGeoref], found: list[GroundDetection],
                      config: MappingConfig) -> list[GroundIdentity]:
    """Pass 1's ground detections associated into the identities seen often enough."""
    if not found:
        raise InputError(f"{flight.root}: no cars were found in {sum(g.ok for g in georefs)} georeferenced "
                         f"frames (of {len(georefs)}): nothing to map")
    identities = supported(associate(found, config.iou_threshold), georefs, flight.camera, config)
    if not identities:
        raise InputError(f"{flight.root}: no identity of the {len(found)} detections is seen often enough "
                         f"(--min-detections {config.min_detections}, --min-support {config.min_support}): lower them")
    return identities


def encoded_views(identities: Sequence[GroundIdentity], config: MappingConfig) -> list[int]:
    """The detections (indices into pass 1's) that get a descriptor, in detection order."""
    return sorted(v for ident in identities for v in spread_views(ident.members, config.views_per_identity))


def view_crops(flight: Flight, found: list[GroundDetection], views: list[int], encoder: OmniModeler,
               progress: bool) -> dict[int, Crop]:
    """Canonical crops of the chosen views, reading each frame that holds one once."""
    by_frame: dict[int, list[int]] = {}
    for v in views:
        by_frame.setdefault(found[v].frame, []).append(v)
    crops = {}
    for frame, members in progress_bar(by_frame.items(), desc="crops", unit="frame", disable=not progress):
        image = flight.read_frame(frame)
        for v in members:
            crops[v] = encoder.prepare(image, found[v].bbox_xyxy, found[v].gsd_m)
    return crops


def flight_dictionary(flight: Flight, georeferencer: Georeferencer, detections, config: MappingConfig,
                      encoder: OmniModeler, found: list[GroundDetection], identities: list[GroundIdentity],
                      georefs: list[FrameGeoref], vectors: dict[int, np.ndarray]) -> IdentityDictionary:
    """One flight's identities, each detection with its descriptor where it was encoded."""
    frame = georeferencer.frame
    records = []
    for number, ident in enumerate(identities):
        lat, lon = frame.to_latlon(ident.quad_en[:, 0], ident.quad_en[:, 1])
        clat, clon = frame.to_latlon(float(ident.center_en[0]), float(ident.center_en[1]))
        dets = [DetectionRecord(found[m].frame, found[m].bbox_xyxy, found[m].score, vectors.get(m))
                for m in ident.members]
        records.append(Identity(number, (float(clat), float(clon)), np.column_stack([lat, lon]),
                                ident.length_m, ident.width_m, ident.heading_deg, dets))
    ref_map = georeferencer.ref_map
    alts = [row.alt_m for row in flight.telemetry if row.alt_m]
    source = {
        "flight": flight.name, "frames": len(georefs), "registered_frames": sum(g.ok for g in georefs),
        "georef": georeferencer.method,
        "map": None if ref_map is None else {"path": ref_map.path.name if ref_map.path else None,
                                             "crs": ref_map.crs.to_string(),
                                             "anchor": ref_map.anchor.to_json() if ref_map.anchor else None},
        "origin": {"lat": frame.lat0, "lon": frame.lon0},
        "camera": flight.camera.to_json(),
        "altitude_m": float(np.median(alts)) if alts else None,
    }
    association = {"method": "ground-box IoU, strongest pairs first, one frame per identity",
                   "iou_threshold": config.iou_threshold, "min_detections": config.min_detections,
                   "views_per_identity": config.views_per_identity}
    return IdentityDictionary(source=source, detector=detections.describe(), association=association,
                              encoder=encoder.get_state(), identities=records)
