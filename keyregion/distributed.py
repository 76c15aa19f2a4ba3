"""kr-map over many flights on a Dask cluster (issue #17, item 4).

    per flight:  [self-calibration] → frame chunks: georeference + detect → associate → crops
    all flights: one Omni-Modeler, fitted once on every flight's crops (or given)
    per flight:  crop chunks encoded → the flight's dictionary;  then merged in flight order

The expensive stages run as tasks of `CHUNK_FRAMES` frames each, so two workers speed up even one
long flight. A keypoint chunk starts its tracking cold (a full index search on its first frame),
which costs one cold start per chunk but makes every task depend on its own frames alone. The
chunks are cut from the flight, never from the number of workers, and every task is a pure
function of its inputs: the same flights and seed give the same dictionary on one worker or
twenty. Identities of two flights are comparable only under one encoder, so the Omni-Modeler is
fitted once, on the crops of all flights in flight order (`OmniModeler.fit` samples them with
its seed), or taken from another dictionary. The per-flight dictionaries are then joined by
`dictionary.merge` (mutual nearest ground centres: one car, one identity).

Workers open the flights, map, map index and detections by path, so on a real cluster those
paths must be readable on every worker machine. Each worker runs one task at a time on one core
(`OneThread`): torch, OpenCV, BLAS and ONNX Runtime would each otherwise take every core per worker.
"""

from __future__ import annotations

import contextlib
import functools
import logging
import threading
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .association import GroundDetection
from .calibration import Calibration, CalibrationConfig
from .detection import DetectorSpec, detection_source
from .dictionary import IdentityDictionary, merge
from .encoders import Crop, OmniModeler
from .errors import InputError
from .flight import Flight
from .geo import ReferenceMap
from .georeference import MAPPING_REGISTRAR, FrameGeoref, Georeferencer, flight_georeferencer
from .mapping import (MappingConfig, MappingResult, encoded_views, flight_dictionary, flight_identities,
                      ground_detections, view_crops)
from .progress import bar as progress_bar
from .registration import Registrar, make_registrar

CHUNK_FRAMES = 16      # frames per georeference + detect task: 11 for Flight Path #1 (172 frames), a cold start each
CONNECT_TIMEOUT_S = 3  # an address nobody answers is refused after this long (a LAN scheduler answers in ms)


@dataclass(frozen=True)
class MappingJob:
    """Everything the tasks need, as paths and plain records (each worker opens the files itself)."""

    flights: tuple[Path, ...]
    detections: tuple[Path | None, ...]           # per flight: a detections file, or None to run `detector`
    georef: str = "keypoints"
    map_path: Path | None = None
    index_path: Path | None = None
    detector: DetectorSpec = field(default_factory=DetectorSpec)
    config: MappingConfig = field(default_factory=MappingConfig)
    calibrate: CalibrationConfig | None = None    # --georef telemetry's self-calibration, or None
    backbone_weights: str | None = None
    merge_distance_m: float = 1.5
    chunk_frames: int = CHUNK_FRAMES

    def __post_init__(self) -> None:
        if len(self.detections) != len(self.flights):
            raise InputError(f"{len(self.detections)} detections files for {len(self.flights)} flights: give one "
                             "--detections per flight, in the flights' order, or none")
        if self.georef == "keypoints" and (self.map_path is None or self.index_path is None):
            raise InputError("kr-map over several flights with --georef keypoints needs --map MAP and --index "
                             "MAP_INDEX.npz (the index is built once and read by every worker)")
        if self.chunk_frames < 1:
            raise InputError(f"chunk of {self.chunk_frames} frames: must be at least 1")
        for path in self.flights:   # here, before a cluster starts: a missing flight is one line at once
            Flight.open(path)


@dataclass
class FleetResult:
    """The merged dictionary and each flight's own mapping."""

    dictionary: IdentityDictionary
    flights: list[MappingResult]
    seconds: float                                # wall time, from the first task submitted
    workers: int
    fit_seconds: float = 0.0                      # the one encoder fit (0 for a given encoder)

    def summary(self) -> dict:
        each = [r.summary() for r in self.flights]
        frames = sum(s["frames"] for s in each)
        identities = self.dictionary.identities
        return {
            "flights": len(each), "frames": frames, "registered_frames": sum(s["registered_frames"] for s in each),
            "detections": sum(s["detections"] for s in each), "identities": len(identities),
            "joined": sum(s["identities"] for s in each) - len(identities),
            "avg_detections": round(sum(len(i.detections) for i in identities) / len(identities), 2),
            "seconds": round(self.seconds, 2), "fps": round(frames / self.seconds, 2) if self.seconds else 0.0,
            "workers": self.workers, "fit_seconds": round(self.fit_seconds, 2), "per_flight": each,
        }


# -- the cluster --------------------------------------------------------------------------------


def one_thread() -> None:
    """One core per task: torch, OpenCV, numpy's BLAS and the encoder's ONNX Runtime sessions to a single
    thread (a BLAS of two threads in each of two workers on two cores waits at every product for the
    thread the other worker has parked, keyregion/threads.py)."""
    import cv2
    import torch
    from threadpoolctl import threadpool_limits

    from . import threads

    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    threadpool_limits(limits=1, user_api="blas")   # from now on in this worker process, not only in a `with`
    threads.ENCODER = 1   # read when a session is made: the encoders a worker builds get one thread


def _plugin():
    from distributed import WorkerPlugin

    class OneThread(WorkerPlugin):
        """`one_thread` on every worker, those that join later included."""

        name = "keyregion-one-thread"

        def setup(self, worker) -> None:
            one_thread()

    return OneThread()


@contextlib.contextmanager
def dask_client(scheduler: str | None = None, workers: int | None = None, processes: bool = True) -> Iterator:
    """A `distributed.Client`: of the scheduler at `scheduler`, or of a `LocalCluster` of `workers`
    single-threaded workers (processes, unless `processes` is False: threads of this one)."""
    try:
        from distributed import Client, LocalCluster
    except ImportError:
        raise InputError("kr-map over several flights needs dask.distributed: pip install 'keyregion[dask]'") from None
    if scheduler is not None:
        try:
            client = Client(scheduler, timeout=CONNECT_TIMEOUT_S)
        except (OSError, TimeoutError, ValueError) as exc:
            raise InputError(f"--scheduler {scheduler}: no Dask scheduler answers there ({type(exc).__name__}); "
                             "start one with `dask scheduler` (and `dask worker ADDRESS` on each machine) or "
                             "leave --scheduler out for a local cluster") from None
        with client:
            client.register_plugin(_plugin())
            yield client
        return
    if workers is not None and workers < 1:
        raise InputError(f"--workers {workers}: must be at least 1")
    with LocalCluster(n_workers=workers or 1, threads_per_worker=1, processes=processes, dashboard_address=None,
                      silence_logs=logging.ERROR) as cluster, Client(cluster) as client:
        client.register_plugin(_plugin())
        yield client


# -- the tasks (each runs on a worker; what they open is cached per worker process) --------------


@functools.lru_cache(maxsize=8)
def _flight(path: Path) -> Flight:
    return Flight.open(path)


@functools.lru_cache(maxsize=2)
def _ref_map(path: Path | None) -> ReferenceMap | None:
    return ReferenceMap.open(path) if path is not None else None


@functools.lru_cache(maxsize=2)
def _registrar(map_path: Path, index_path: Path) -> Registrar:
    return make_registrar("sift", _ref_map(map_path), index=index_path, config=MAPPING_REGISTRAR)


@functools.lru_cache(maxsize=4)
def _detections(flight: Path, path: Path | None, spec: DetectorSpec):
    return detection_source(_flight(flight).frame_names, spec, path)


_encoders: dict[str, OmniModeler] = {}
_encoders_lock = threading.Lock()   # an in-process cluster's workers are threads of one process


Fitted = tuple[dict, float]   # an Omni-Modeler's state, and the seconds its fit took


def _encoder(token: str | None, fitted: Fitted | None, config: MappingConfig, weights: str | None) -> OmniModeler:
    """The encoder of `fitted` (built once per worker, keyed by its future's `token`), or an
    unfitted one of `config` (for crops, which need only its crop parameters)."""
    if fitted is None:
        return OmniModeler(**config.encoder)
    with _encoders_lock:
        if token not in _encoders:
            _encoders.clear()   # one job's encoder at a time
            _encoders[token] = OmniModeler.from_state(fitted[0], weights)
        return _encoders[token]


def _georeferencer(job: MappingJob, k: int, calibration: Calibration | None) -> Georeferencer:
    """A fresh georeferencer of flight `k` (a keypoint one tracks from a cold start)."""
    flight, ref_map = _flight(job.flights[k]), _ref_map(job.map_path)
    if job.georef == "keypoints":
        return Georeferencer.keypoints(flight.camera, ref_map, _registrar(job.map_path, job.index_path))
    logged = flight_georeferencer("telemetry", flight, ref_map)
    return Georeferencer("telemetry", flight.camera, logged.frame, ref_map, calibration=calibration)


def _calibrate(job: MappingJob, k: int) -> Calibration | None:
    """Flight `k`'s self-calibration (one task: it fits the whole flight's overlaps together)."""
    return flight_georeferencer("telemetry", _flight(job.flights[k]), calibrate=job.calibrate).calibration


def _pass1(job: MappingJob, k: int, start: int, stop: int, calibration: Calibration | None
           ) -> tuple[list[FrameGeoref], list[GroundDetection], dict[str, float]]:
    """Frames [start, stop) of flight `k` georeferenced, detected and projected."""
    flight = _flight(job.flights[k])
    return ground_detections(flight, _georeferencer(job, k, calibration),
                             _detections(job.flights[k], job.detections[k], job.detector), job.config,
                             progress=False, rows=flight.telemetry[start:stop])


@dataclass
class _Selection:
    """A flight's pass 1 joined, and the identities and views kept."""

    georefs: list[FrameGeoref]
    found: list[GroundDetection]
    identities: list
    views: list[int]
    seconds: dict[str, float]


def _select(job: MappingJob, k: int, chunks: Sequence[tuple]) -> _Selection:
    georefs, found, seconds = [], [], {"georeference": 0.0, "detect": 0.0}
    for part_georefs, part_found, part_seconds in chunks:
        georefs += part_georefs
        found += part_found
        for stage, s in part_seconds.items():
            seconds[stage] += s
    start = time.perf_counter()
    identities = flight_identities(_flight(job.flights[k]), georefs, found, job.config)
    seconds["associate"] = time.perf_counter() - start
    return _Selection(georefs, found, identities, encoded_views(identities, job.config), seconds)


def _crops(job: MappingJob, k: int, selection: _Selection, start: int, stop: int, token: str | None,
           fitted: Fitted | None) -> tuple[dict[int, Crop], float]:
    """The crops of flight `k`'s views that lie in frames [start, stop), and the seconds they took."""
    began = time.perf_counter()
    flight = _flight(job.flights[k])
    frames = {row.frame for row in flight.telemetry[start:stop]}
    views = [v for v in selection.views if selection.found[v].frame in frames]
    encoder = _encoder(token, fitted, job.config, job.backbone_weights)
    return view_crops(flight, selection.found, views, encoder, progress=False), time.perf_counter() - began


def _fit(config: MappingConfig, crop_chunks: Sequence[tuple[dict[int, Crop], float]]) -> Fitted:
    """The one Omni-Modeler of the job, fitted on every flight's crops in flight and view order."""
    began = time.perf_counter()
    crops = [crop for chunk, _ in crop_chunks for _, crop in sorted(chunk.items())]
    return OmniModeler(**config.encoder).fit(crops).get_state(), time.perf_counter() - began


def _encode(job: MappingJob, token: str, fitted: Fitted, crops: tuple[dict[int, Crop], float]
            ) -> tuple[dict[int, np.ndarray], float]:
    """Descriptors of one chunk's crops, and the seconds they took."""
    began, (chunk, _) = time.perf_counter(), crops
    if not chunk:
        return {}, 0.0
    views = sorted(chunk)
    vectors = _encoder(token, fitted, job.config, job.backbone_weights).transform([chunk[v] for v in views])
    return dict(zip(views, vectors)), time.perf_counter() - began


def _assemble(job: MappingJob, k: int, selection: _Selection, token: str, fitted: Fitted,
              crops: Sequence[tuple[dict, float]], encoded: Sequence[tuple[dict[int, np.ndarray], float]],
              calibration: Calibration | None) -> MappingResult:
    """Flight `k`'s dictionary under the job's encoder."""
    flight = _flight(job.flights[k])
    vectors = {v: x for part, _ in encoded for v, x in part.items()}
    dictionary = flight_dictionary(flight, _georeferencer(job, k, calibration),
                                   _detections(job.flights[k], job.detections[k], job.detector), job.config,
                                   _encoder(token, fitted, job.config, job.backbone_weights), selection.found,
                                   selection.identities, selection.georefs, vectors)
    seconds = {**selection.seconds, "crop": sum(s for _, s in crops), "encode": sum(s for _, s in encoded)}
    return MappingResult(dictionary, selection.georefs, selection.found, selection.identities, seconds)


# -- the client ---------------------------------------------------------------------------------


def map_flights(job: MappingJob, client, encoder_state: dict | None = None, progress: bool = True) -> FleetResult:
    """Map every flight of `job` on `client`'s cluster and merge them into one dictionary.

    `encoder_state`: a fitted Omni-Modeler's (`--encoder-from`), else one is fitted on all the
    flights' crops. Bad input raised in a task (an `InputError`) is raised here as it is.
    """
    from distributed import as_completed

    if job.georef == "keypoints" and not job.index_path.is_file():
        make_registrar("sift", ReferenceMap.open(job.map_path), index=job.index_path, progress=progress)  # saved
    start = time.perf_counter()
    submit = functools.partial(client.submit, pure=False)
    given = client.scatter([(encoder_state, 0.0)], broadcast=True)[0] if encoder_state is not None else None
    token = None if given is None else str(given.key)
    calibrations, passes, selections, crops = [], [], [], []
    for k, path in enumerate(job.flights):
        calibration = submit(_calibrate, job, k) if job.georef == "telemetry" and job.calibrate else None
        n = len(_flight(path).telemetry)
        spans = [(a, min(a + job.chunk_frames, n)) for a in range(0, n, job.chunk_frames)]
        passes.append([submit(_pass1, job, k, a, b, calibration) for a, b in spans])
        selection = submit(_select, job, k, passes[-1])
        calibrations.append(calibration)
        selections.append(selection)
        crops.append([submit(_crops, job, k, selection, a, b, token, given) for a, b in spans])
    fit = None if given is not None else submit(_fit, job.config, [c for part in crops for c in part])
    encoder = given if given is not None else fit
    token = str(encoder.key)
    encoded = [[submit(_encode, job, token, encoder, c) for c in part] for part in crops]
    results = [submit(_assemble, job, k, selections[k], token, encoder, crops[k], encoded[k], calibrations[k])
               for k in range(len(job.flights))]
    tasks = [f for f in (*calibrations, *selections, fit, *results) if f is not None]
    tasks += [f for part in (*passes, *crops, *encoded) for f in part]
    for done in progress_bar(as_completed(tasks), total=len(tasks), desc="kr-map", unit="task",
                             disable=not progress):
        if done.status == "error":
            done.result()   # raises the task's own exception (an InputError stays one)
    flights = client.gather(results)
    dictionary = functools.reduce(lambda a, b: merge(a, b, job.merge_distance_m), [r.dictionary for r in flights])
    return FleetResult(dictionary, flights, time.perf_counter() - start, len(client.scheduler_info()["workers"]),
                       encoder.result()[1])
