"""kr-map over several flights on Dask (keyregion/distributed.py): the session's mapping and
localization flights overlap over one parking lot, so their merged dictionary must hold each car
once, whatever the number of workers.

The library tests run on an in-process LocalCluster (threads: no spawn cost); one command-line
test starts two real worker processes. Frames are georeferenced by keypoints against the world's
map, as the paper does: the telemetry's 1-3 m GPS drift differs between two flights and would
split a car between them (merge joins centres within 1.5 m).
"""

from __future__ import annotations

import json
import socket
import time

import cv2
import numpy as np
import pytest
import torch
from threadpoolctl import threadpool_info, threadpool_limits

from keyregion import threads
from keyregion.cli.map import main as kr_map
from keyregion.detection.sources import FileDetections
from keyregion.dictionary import IdentityDictionary
from keyregion.distributed import MappingJob, dask_client, map_flights, one_thread
from keyregion.encoders import OmniModeler
from keyregion.errors import InputError
from keyregion.flight import Flight, frame_name
from keyregion.geo import LocalFrame
from keyregion.georeference import flight_georeferencer
from keyregion.mapping import MappingConfig, map_flight
from keyregion.tiles import TiledDictionary
from tests.conftest import DETECTIONS, TINY_ENCODER
from tests.test_cli_map_locate import one_line, run, summary_of


@pytest.fixture(autouse=True)
def own_threads():
    """An in-process cluster's workers set this process to one thread (as they should a worker's): put it back."""
    before = torch.get_num_threads(), cv2.getNumThreads(), threads.ENCODER, blas_threads()
    yield
    torch.set_num_threads(before[0])
    cv2.setNumThreads(before[1])
    threads.ENCODER = before[2]
    threadpool_limits(limits=before[3], user_api="blas")


def blas_threads() -> int:
    return max((i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"), default=1)


def test_a_worker_runs_torch_opencv_blas_and_the_encoder_on_one_thread():
    threadpool_limits(limits=2, user_api="blas")
    one_thread()
    assert (torch.get_num_threads(), cv2.getNumThreads(), threads.ENCODER, blas_threads()) == (1, 1, 1, 1)


@pytest.fixture(scope="module")
def job(mapping_flight, locate_flight_folder, pipeline_world, tmp_path_factory) -> MappingJob:
    flights = (mapping_flight, locate_flight_folder)
    return MappingJob(flights, tuple(f / DETECTIONS for f in flights), "keypoints", pipeline_world / "map.tif",
                      tmp_path_factory.mktemp("dask") / "map_index.npz", config=MappingConfig(encoder=TINY_ENCODER))


def mapped_on(job: MappingJob, workers: int):
    with dask_client(workers=workers, processes=False) as client:
        return map_flights(job, client, progress=False)


@pytest.fixture(scope="module")
def two_workers(job):
    return mapped_on(job, 2)


def content(dictionary: IdentityDictionary) -> dict:
    doc = json.loads(dictionary.to_text())
    doc.pop("created")
    return doc


def test_overlapping_flights_merge_into_one_identity_per_car(two_workers, pipeline_world):
    cars = json.loads((pipeline_world / "world.json").read_text())["cars"]
    truth = np.array([[c["lat"], c["lon"]] for c in cars])
    centres = two_workers.dictionary.centers_latlon()
    frame = LocalFrame(float(truth[0, 0]), float(truth[0, 1]))
    found = np.column_stack(frame.to_enu(centres[:, 0], centres[:, 1]))
    true = np.column_stack(frame.to_enu(truth[:, 0], truth[:, 1]))
    distance = np.linalg.norm(found[:, None] - true[None], axis=2)
    nearest = distance.argmin(axis=1)
    summary = two_workers.summary()
    assert summary["flights"] == 2 and summary["joined"] > 5, summary   # the flights share cars ...
    assert distance.min(axis=1).max() < 1.0                             # ... every identity is a car ...
    assert len(set(nearest.tolist())) == len(nearest)                    # ... and no car is two identities
    flights = {d.flight for i in two_workers.dictionary.identities for d in i.detections}
    assert flights == {0, 1} and len(two_workers.dictionary.sources) == 2


def test_one_worker_gives_the_same_dictionary_as_two(job, two_workers):
    one = mapped_on(job, 1)
    assert one.workers == 1 and two_workers.workers == 2
    assert content(one.dictionary) == content(two_workers.dictionary)


def test_kr_map_of_two_flights_on_two_worker_processes_writes_one_tiled_dictionary(
        job, mapped, tmp_path):
    _, encoder_from = mapped
    out = tmp_path / "city"
    argv = [*job.flights, "--map", job.map_path, "--index", job.index_path, "-o", out, "--tile-m", 40,
            "--workers", 2, "--encoder-from", encoder_from, "-q", "--json"]
    for flight in job.flights:
        argv += ["--detections", flight / DETECTIONS]
    code, stdout, stderr = run(kr_map, argv)
    assert code == 0, stderr
    summary = summary_of(stdout)
    assert summary["workers"] == 2 and summary["flights"] == 2 and summary["joined"] > 5
    tiled = TiledDictionary.load(out)
    assert len(tiled.tiles) > 1 and len(tiled.whole().identities) == summary["identities"]
    assert tiled.encoder == IdentityDictionary.load(encoder_from).encoder   # the given encoder, not a new fit
    assert (tmp_path / "city_identities.png").is_file()


def test_kr_map_of_one_flight_without_dask_options_is_map_flight(mapping_flight, mapped, tmp_path):
    _, encoder_from = mapped
    out = tmp_path / "one.json"
    code, stdout, stderr = run(kr_map, [mapping_flight, "--georef", "telemetry", "--no-self-calibrate", "-o", out,
                                        "--detections", mapping_flight / DETECTIONS, "--encoder-from", encoder_from,
                                        "-q", "--json"])
    assert code == 0, stderr
    assert "workers" not in summary_of(stdout)
    flight = Flight.open(mapping_flight)
    encoder = OmniModeler.from_state(IdentityDictionary.load(encoder_from).encoder)
    direct = map_flight(flight, flight_georeferencer("telemetry", flight),
                        FileDetections(mapping_flight / DETECTIONS, [frame_name(r.frame) for r in flight.telemetry]),
                        MappingConfig(), encoder, progress=False)
    assert content(IdentityDictionary.load(out)) == content(direct.dictionary)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.parametrize("problem, expected", [
    ("scheduler", "no Dask scheduler answers"),
    ("missing", "not a flight folder"),
    ("detections", "1 detections files for 2 flights"),
])
def test_kr_map_bad_dask_input_is_one_line_and_exit_2_at_once(mapping_flight, locate_flight_folder, tmp_path,
                                                              problem, expected):
    second = tmp_path / "nowhere" if problem == "missing" else locate_flight_folder
    argv = [mapping_flight, second, "--georef", "telemetry", "-o", tmp_path / "d.json", "-q",
            "--detections", mapping_flight / DETECTIONS]
    argv += ["--scheduler", f"tcp://127.0.0.1:{free_port()}"] if problem == "scheduler" else []
    argv += ["--detections", second / DETECTIONS] if problem != "detections" else []
    start = time.monotonic()
    code, _, stderr = run(kr_map, argv)
    assert code == 2 and expected in one_line(stderr)
    assert time.monotonic() - start < 15
    assert not (tmp_path / "d.json").exists()


def test_a_keypoint_job_without_an_index_is_refused(job):
    with pytest.raises(InputError, match="--index"):
        MappingJob(job.flights, job.detections, "keypoints", job.map_path, None)


def test_bad_input_found_by_a_worker_is_raised_as_the_same_input_error(job, tmp_path):
    wrong = tmp_path / "dets.json"
    wrong.write_text(json.dumps({"elsewhere.jpg": []}))
    bad = MappingJob(job.flights, (job.detections[0], wrong), job.georef, job.map_path, job.index_path,
                     config=job.config)
    with pytest.raises(InputError, match="lists none of this flight's frames"):
        mapped_on(bad, 1)
