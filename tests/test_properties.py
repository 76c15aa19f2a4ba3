"""Properties of the parsers and the geometry, over inputs hypothesis makes up, and the fuzz
target of the readers (JSON and CSV files, images, SRT logs, detections, dictionaries, world
files, map index headers): whatever bytes or document they get, they return or raise
InputError, never anything else (the CLI turns anything else into exit 1, "failed").

Deterministic (`derandomize`, no example database) and small, so CI runs it in seconds; for a
longer, random hunt: `KEYREGION_FUZZ_EXAMPLES=5000 pytest tests/test_properties.py`.
"""

from __future__ import annotations

import copy
import io
import json
import math
import os
import tempfile
import unicodedata
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from keyregion.camera import Intrinsics, Pose, ground_to_image, image_to_ground
from keyregion.detection.files import read_detections
from keyregion.dictionary import IdentityDictionary, rectangle_latlon, validate
from keyregion.errors import InputError
from keyregion.fileio import parse_json
from keyregion.flight import TELEMETRY_COLUMNS, jpeg_problem, read_image, read_truth
from keyregion.geo import LocalFrame, MercatorAnchor, ReferenceMap, ground_distance_m
from keyregion.importers import read_srt
from keyregion.mapindex import MapIndex
from keyregion.matchers import make_matcher
from keyregion.sim.world import load_world
from keyregion.text import MAX_JSON_DEPTH, loads_json, printable
from tests.test_dictionary import make_dictionary

HUNT = os.environ.get("KEYREGION_FUZZ_EXAMPLES")
FUZZ = settings(derandomize=HUNT is None, database=None, deadline=None, max_examples=int(HUNT or 60),
                suppress_health_check=[HealthCheck.too_slow])

latitudes = st.floats(-80.0, 80.0)
longitudes = st.floats(-179.0, 179.0)
offsets_m = st.floats(-3000.0, 3000.0)
json_values = st.recursive(st.none() | st.booleans() | st.integers(-10**6, 10**6)
                           | st.floats(allow_nan=False, allow_infinity=False) | st.text(max_size=8),
                           lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=6), inner,
                                                                                     max_size=4),
                           max_leaves=20)


# -- text -------------------------------------------------------------------------------------


@FUZZ
@given(st.text())
def test_printable_leaves_no_control_character_and_is_idempotent(text):
    shown = printable(text)
    assert not any(unicodedata.category(c) in ("Cc", "Cf", "Zl", "Zp") for c in shown)
    assert printable(shown) == shown
    if text.isprintable():
        assert shown == text


@FUZZ
@given(json_values)
def test_loads_json_reads_back_what_json_writes(value):
    assert loads_json(json.dumps(value)) == value


@FUZZ
@given(st.integers(MAX_JSON_DEPTH + 1, 50_000), st.sampled_from(["[]", "{}"]))
def test_json_nested_too_deep_is_a_value_error_never_a_recursion_error(depth, brackets):
    opening, closing = brackets
    inner = '{"a":' if opening == "{" else "["
    text = inner * depth + ("1" if opening == "{" else "") + closing * depth
    with pytest.raises(ValueError, match="nested deeper"):
        loads_json(text)


json_tokens = st.text(alphabet=st.sampled_from(list('[]{}":, 0123456789.eE-+nultrefasNaIiy\\\ufeff')), max_size=40)


@FUZZ
@given(json_tokens.map(str.encode) | st.binary(max_size=60))
def test_any_bytes_as_a_json_file_are_a_document_or_input_error_naming_it(data):
    try:
        doc = parse_json(data, "x.json")
    except InputError as exc:
        assert str(exc).startswith("x.json: ") and "\n" not in str(exc)
        return
    assert json.loads(json.dumps(doc, allow_nan=False)) == doc   # what is read is plain, finite JSON


# -- frames -----------------------------------------------------------------------------------

_JPEG = cv2.imencode(".jpg", np.random.default_rng(0).integers(0, 255, (48, 64, 3), dtype=np.uint8))[1].tobytes()


@FUZZ
@given(st.integers(0, len(_JPEG) - 1))
def test_every_cut_of_a_jpeg_is_found_out_before_decoding(cut):
    assert jpeg_problem(io.BytesIO(_JPEG[:cut])) is not None
    assert jpeg_problem(io.BytesIO(_JPEG), (64, 48)) is None


@FUZZ
@given(st.binary(max_size=400), st.booleans())
def test_any_bytes_as_an_image_are_an_image_or_input_error(data, as_jpeg):
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "x.jpg"
        path.write_bytes((_JPEG[:200] + data) if as_jpeg else data)
        try:
            image = read_image(path)
        except InputError:
            return
        assert image.ndim == 3 and image.dtype == np.uint8


# -- tables and documents ---------------------------------------------------------------------

cells = st.text(alphabet=st.sampled_from(list("0123456789.-e,\" x\n")), max_size=12)


@FUZZ
@given(st.lists(st.lists(cells, min_size=1, max_size=8), max_size=6))
def test_any_truth_csv_is_read_or_refused_as_input_error(rows):
    text = ",".join(TELEMETRY_COLUMNS[:6]) + "\n" + "\n".join(",".join(r) for r in rows) + "\n"
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "truth.csv"
        path.write_text(text)
        try:
            truth = read_truth(path)
        except InputError:
            return
    times = [row.time_s for row in truth]
    assert times == sorted(set(times)) and all(-90 <= row.lat <= 90 and row.alt_m > 0 for row in truth)


@FUZZ
@given(st.binary(max_size=300))
def test_any_bytes_as_a_csv_table_are_read_or_refused_as_input_error(data):
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "truth.csv"
        path.write_bytes(",".join(TELEMETRY_COLUMNS[:6]).encode() + b"\n" + data)
        try:
            read_truth(path)
        except InputError:
            pass


@FUZZ
@given(json_values)
def test_any_detections_document_is_read_or_refused_as_input_error(doc):
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "dets.json"
        path.write_text(json.dumps(doc))
        try:
            detections = read_detections(path)
        except InputError:
            return
    assert all(d.bbox[2] > d.bbox[0] and 0 <= d.score <= 1 for dets in detections.values() for d in dets)


@FUZZ
@given(st.lists(st.text(alphabet=st.sampled_from(list("0123456789:,.->[] latitudeongrl_GPS()H\n")), max_size=40),
                max_size=8))
def test_any_srt_text_is_read_or_refused_as_input_error(lines):
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "log.srt"
        path.write_text("\n".join(lines))
        try:
            read_srt(path)
        except InputError:
            pass


def _changed(doc: dict, changes) -> dict:
    """A copy of `doc` with each (path, value) set; a path an earlier change cut off is skipped."""
    doc = copy.deepcopy(doc)
    for path, value in changes:
        target = doc
        try:
            for key in path[:-1]:
                target = target[key]
            target[path[-1]] = value
        except (KeyError, IndexError, TypeError):
            continue
    return doc


_DOC = make_dictionary(n_detections=2).to_json()


def _leaves(value, path=()):
    """Every (path, leaf) of a document: the places a mutation may hit."""
    if isinstance(value, dict):
        for k, v in value.items():
            yield from _leaves(v, (*path, k))
    elif isinstance(value, list) and value:
        for k, v in enumerate(value[:3]):
            yield from _leaves(v, (*path, k))
    else:
        yield path, value


_PLACES = [path for path, _ in _leaves(_DOC)]


@FUZZ
@given(st.lists(st.tuples(st.sampled_from(_PLACES), json_values), min_size=1, max_size=3))
def test_a_dictionary_with_any_values_changed_validates_and_loads_or_is_refused(changes):
    doc = _changed(_DOC, changes)
    try:
        validate(copy.deepcopy(doc))
    except InputError:
        return
    IdentityDictionary.from_json(doc).summary()   # what validate accepts, loading uses


@pytest.fixture(scope="module")
def world_doc(small_world) -> tuple[Path, dict]:
    return small_world, json.loads((small_world / "world.json").read_text())


_WORLD_PLACES = [("config", "size_m"), ("config", "lat"), ("cars", 0, "e"), ("cars", 0, "rgb"), ("cars", 1),
                 ("reference_cars", 0, "kind"), ("light", "tint"), ("light", "sun_elevation_deg"),
                 ("scene", "roads", 0, "points"), ("scene", "lots", 0, "stalls", 0, "e"), ("scene", "trees"),
                 ("scene", "buildings", 0, "hvac"), ("scene", "width_m"), ("version",), ("cars",)]


@FUZZ
@given(st.lists(st.tuples(st.sampled_from(_WORLD_PLACES), json_values), min_size=1, max_size=3))
def test_a_world_file_with_any_values_changed_loads_whole_or_is_refused(world_doc, changes):
    source, doc = world_doc
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        for name in ("ground.tif", "preview.png"):
            (root / name).symlink_to(source / name)
        (root / "world.json").write_text(json.dumps(_changed(doc, changes)))
        try:
            world = load_world(root)
        except InputError:
            return
    assert all(isinstance(c.e, float) and math.isfinite(c.e) and len(c.rgb) == 3 for c in world.cars)
    assert 100.0 <= world.config.size_m <= 2000.0


@pytest.fixture(scope="module")
def index_file(tmp_path_factory) -> tuple[Path, dict, dict]:
    """A small SIFT map index on disk, with its header and arrays."""
    from affine import Affine

    image = cv2.GaussianBlur(np.random.default_rng(0).integers(0, 255, (256, 256, 3), dtype=np.uint8), (5, 5), 1.5)
    ref_map = ReferenceMap.from_array(image, Affine(0.3, 0, 320000, 0, -0.3, 4430000), "EPSG:32617")
    path = MapIndex.build(ref_map, make_matcher("sift")).save(tmp_path_factory.mktemp("index") / "index.npz")
    with np.load(path) as data:
        arrays = {k: data[k] for k in data.files}
    return path, json.loads(str(arrays.pop("meta"))), arrays


_INDEX_PLACES = [("config", "levels"), ("config", "bucket_px"), ("config", "tile_px"), ("map", "width"),
                 ("map", "transform"), ("map", "crs"), ("map", "gsd_m"), ("map", "probe"), ("matcher", "name"),
                 ("matcher", "config"), ("format",), ("map",)]


@FUZZ
@given(st.lists(st.tuples(st.sampled_from(_INDEX_PLACES), json_values), min_size=1, max_size=3))
def test_a_map_index_with_any_header_values_changed_loads_or_is_refused(index_file, changes):
    path, meta, arrays = index_file
    with tempfile.TemporaryDirectory() as tmp:
        changed = Path(tmp) / "index.npz"
        np.savez(changed, **arrays, meta=np.array(json.dumps(_changed(meta, changes))))
        try:
            index = MapIndex.load(changed)
        except InputError:
            return
    index.window((128.0, 128.0), 64.0)   # what loads can be queried


# -- geometry ---------------------------------------------------------------------------------


@FUZZ
@given(latitudes, longitudes, offsets_m, offsets_m)
def test_local_frame_round_trip_is_sub_millimetre(lat0, lon0, e, n):
    frame = LocalFrame(lat0, lon0)
    lat, lon = frame.to_latlon(e, n)
    e2, n2 = frame.to_enu(lat, lon)
    assert math.hypot(e2 - e, n2 - n) < 1e-3


@FUZZ
@given(latitudes, longitudes, st.floats(1.0, 2000.0), st.floats(1.0, 2000.0))
def test_local_frame_distances_are_true_distances(lat0, lon0, e, n):
    frame = LocalFrame(lat0, lon0)
    lat, lon = frame.to_latlon(e, n)
    assert ground_distance_m(lat0, lon0, lat, lon) == pytest.approx(math.hypot(e, n), rel=2e-3)


@FUZZ
@given(latitudes, longitudes, st.integers(10, 20), st.floats(-500.0, 500.0), st.floats(-500.0, 500.0))
def test_mercator_anchor_pixels_and_latlon_round_trip(lat, lon, zoom, u, v):
    anchor = MercatorAnchor(lat, lon, zoom)
    lat2, lon2 = anchor.image_to_latlon(u, v, 1000, 1000)
    u2, v2 = anchor.latlon_to_image(lat2, lon2, 1000, 1000)
    assert abs(u2 - u) < 1e-6 and abs(v2 - v) < 1e-6


@FUZZ
@given(st.floats(10.0, 300.0), st.floats(0.0, 360.0), st.floats(-15.0, 15.0), st.floats(-15.0, 15.0),
       st.floats(0.0, 1280.0), st.floats(0.0, 720.0))
def test_image_to_ground_and_back_lands_on_the_same_pixel(height, heading, roll, pitch, u, v):
    camera = Intrinsics(1280, 720, 900.0, 900.0, 640.0, 360.0)
    pose = Pose(0.0, 0.0, height, heading, roll, pitch)
    en = image_to_ground(camera, pose, (u, v))
    assert np.allclose(ground_to_image(camera, pose, en), (u, v), atol=1e-6)


@FUZZ
@given(latitudes, longitudes, st.floats(2.0, 6.0), st.floats(1.0, 2.0), st.floats(0.0, 180.0))
def test_a_car_rectangle_keeps_its_metric_size(lat, lon, length, width, heading):
    frame = LocalFrame(lat, lon)
    corners = rectangle_latlon(frame, (lat, lon), length, width, heading)
    e, n = frame.to_enu(corners[:, 0], corners[:, 1])
    sides = np.hypot(np.diff(np.append(e, e[0])), np.diff(np.append(n, n[0])))
    assert np.allclose(sorted(sides), sorted([length, length, width, width]), atol=1e-3)
