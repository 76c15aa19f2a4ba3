"""The identity dictionary: JSON round trip (format versions 1, 2 and 3), validation, loading bad files,
atomic saves, merging."""

from __future__ import annotations

import base64
import copy
import hashlib
import json
import math
import pickle
import zlib

import numpy as np
import pytest
from jsonschema import Draft202012Validator

from dataclasses import replace

from keyregion.dictionary import (
    DetectionRecord,
    DictionaryError,
    Identity,
    IdentityDictionary,
    encoder_block,
    merge,
    rectangle_latlon,
    schema,
    validate,
)
from keyregion.encoders import OmniModeler
from keyregion.errors import InputError
from keyregion.geo import LocalFrame, ground_distance_m

ORIGIN = (40.0471, -83.1287)
FRAME = LocalFrame(*ORIGIN)
DIM = 16


def source(flight: str = "mapping-1") -> dict:
    return {"flight": flight, "frames": 50, "registered_frames": 48, "georef": "keypoints",
            "map": {"path": "maps/site.tif", "crs": "EPSG:3857", "anchor": None},
            "origin": {"lat": ORIGIN[0], "lon": ORIGIN[1]},
            "camera": {"width": 1920, "height": 1080, "fx": 1400.0, "fy": 1400.0, "cx": 960.0, "cy": 540.0},
            "altitude_m": 91.44}


def fake_encoder(tag: int = 0, sha: str = "ab" * 32, version: int = 1) -> dict:
    """Shaped like OmniModeler.get_state() (version 2: its matrices as float32 blocks, as written today; 1: as
    lists, as written before); the numbers are not a fitted encoder's."""
    layer = {"mean": [0.0, 1.0], "unmixing": [[1.0, 0.0]], "words": [[float(tag)]]}
    if version == 2:
        layer = {k: encoder_block(np.asarray(v, np.float32)) for k, v in layer.items()}
    return {"format": "keyregion-omni-modeler", "version": version, "params": {"n_words": 8, "layers": ["conv3"]},
            "backbone": {"name": "vgg11", "id": "vgg11-random:seed0", "weights_sha256": sha},
            "layers": {"conv3": {**layer, "bandwidth": 0.5}}}


def unit(rng: np.random.Generator, dim: int = DIM) -> np.ndarray:
    x = rng.random(dim).astype(np.float32)
    return x / np.linalg.norm(x)


def car(identity_id: int, east_m: float, north_m: float, n_detections: int = 3, heading: float = 30.0,
        seed: int = 0, dim: int = DIM, first_frame: int = 0) -> Identity:
    rng = np.random.default_rng(seed * 1000 + identity_id)
    centre = FRAME.to_latlon(east_m, north_m)
    detections = [DetectionRecord(first_frame + f, (100.0 + f, 50.0, 160.5 + f, 75.25), 0.9 - 0.01 * f, unit(rng, dim))
                  for f in range(n_detections)]
    return Identity(identity_id, centre, rectangle_latlon(FRAME, centre, 4.5, 1.8, heading), 4.5, 1.8, heading,
                    detections)


def make_dictionary(positions=((0, 0), (6, 0), (12, 0), (18, 0), (24, 0)), n_detections: int = 3, seed: int = 0,
                    encoder: dict | None = None, flight: str = "mapping-1") -> IdentityDictionary:
    identities = [car(k, e, n, n_detections, seed=seed) for k, (e, n) in enumerate(positions)]
    return IdentityDictionary(source(flight), {"name": "builtin", "slice_size": 512},
                              {"method": "ground-iou", "iou_threshold": 0.8}, encoder or fake_encoder(), identities)


# -- round trip ---------------------------------------------------------------------------------


def half_ulp(x: np.ndarray, version: int) -> np.ndarray:
    """How far a stored descriptor number may be from the original: half the last decimal kept (version 1),
    or half a float16 step (version 2, 11 significant bits; subnormal below 2^-14), plus float32's rounding."""
    if version == 1:
        return np.full(x.shape, 5e-7 + 1e-7)
    return np.maximum(np.abs(x), 2.0 ** -14) * 2.0 ** -11 + 1e-9


def decode_block(block: dict) -> np.ndarray:
    """Version 2's descriptors as the format describes them, read here without keyregion's reader."""
    raw = zlib.decompress(base64.b64decode(block["data"]))
    assert hashlib.sha256(raw).hexdigest() == block["sha256"] and block["dtype"] == "<f2"
    return np.frombuffer(raw, "<f2").reshape(block["shape"])


def encode_block(rows: np.ndarray) -> dict:
    """`decode_block` the other way: a block with its shape and hash right, whatever the rows hold."""
    raw = np.asarray(rows, "<f2").tobytes()
    return {"dtype": "<f2", "shape": list(np.shape(rows)), "compression": "zlib",
            "sha256": hashlib.sha256(raw).hexdigest(), "data": base64.b64encode(zlib.compress(raw)).decode()}


@pytest.mark.parametrize("version", [3, 2, 1])
def test_save_then_load_round_trips_exactly(version, tmp_path):
    d = make_dictionary()
    d.save(tmp_path / "d.json", version=version)
    loaded = IdentityDictionary.load(tmp_path / "d.json")
    assert loaded.file_version == version and d.file_version is None
    assert loaded.to_json(version) == d.to_json(version)
    loaded.save(tmp_path / "again.json", version=version)
    assert (tmp_path / "again.json").read_bytes() == (tmp_path / "d.json").read_bytes()
    original, _ = d.descriptors()
    restored, _ = loaded.descriptors()
    if version == 3:   # fewer views than centroids: each slice is its own centroid, float16, renormalised
        assert restored.dtype == np.float32 and (np.einsum("nd,nd->n", restored, original) > 1 - 1e-6).all()
    else:
        assert restored.dtype == np.float32 and (np.abs(restored - original) <= half_ulp(original, version)).all()
    assert loaded.identities[2].corners_latlon.shape == (4, 2) and loaded.descriptor_dim == DIM


def test_saved_file_is_plain_json_one_line_per_identity_and_descriptors_last(tmp_path):
    d = make_dictionary()
    d.save(tmp_path / "d.json")
    text = (tmp_path / "d.json").read_text()
    doc = json.loads(text)
    assert doc["format"] == "keyregion-identity-dictionary" and doc["version"] == 2
    lines = text.splitlines()
    assert sum(line.startswith('{"id":') for line in lines) == len(d.identities)
    assert lines[-1].startswith('"descriptors":{') and len(lines) == 1 + 8 + 1 + len(d.identities) + 2
    first = doc["identities"][0]["detections"][0]
    assert "flight" not in first and first["descriptor"] == 0   # flight 0 is the default
    assert doc["created"].endswith("Z")


def test_version_2_keeps_the_descriptors_as_one_float16_array_in_file_order(tmp_path):
    d = make_dictionary(n_detections=2)
    d.identities[1] = replace(d.identities[1], detections=[replace(d.identities[1].detections[0], descriptor=None),
                                                           d.identities[1].detections[1]])
    doc = d.to_json(2)
    rows = [det["descriptor"] for i in doc["identities"] for det in i["detections"] if "descriptor" in det]
    assert rows == list(range(9)) and "descriptor" not in doc["identities"][1]["detections"][0]
    stored = decode_block(doc["descriptors"])
    assert stored.shape == (9, DIM) and doc["descriptors"]["compression"] == "zlib"
    assert np.array_equal(stored, d.descriptors()[0].astype(np.float16))


def test_a_version_1_file_loads_and_saves_as_version_2_with_the_same_identities(tmp_path):
    d = make_dictionary()
    d.save(tmp_path / "v1.json", version=1)
    old = IdentityDictionary.load(tmp_path / "v1.json")
    old.save(tmp_path / "v2.json", version=2)
    new = IdentityDictionary.load(tmp_path / "v2.json")
    assert (old.file_version, new.file_version) == (1, 2)
    assert old.summary()["version"] == 1 and new.summary()["version"] == 2

    def without_descriptors(doc):
        return [{**i, "detections": [{k: v for k, v in det.items() if k != "descriptor"} for det in i["detections"]]}
                for i in doc["identities"]]

    assert without_descriptors(new.to_json()) == without_descriptors(d.to_json())
    before, _ = old.descriptors()
    assert np.array_equal(new.descriptors()[0], before.astype(np.float16).astype(np.float32))


def test_version_2_is_under_40_percent_of_version_1_for_realistic_descriptors(tmp_path):
    """960 numbers, about half of them 0 (soft word histograms), 4 encoded views per car."""
    rng = np.random.default_rng(0)

    def sparse_unit() -> np.ndarray:
        x = rng.gamma(0.3, size=960).astype(np.float32) * (rng.random(960) < 0.5)
        return x / np.linalg.norm(x)

    identities = [car(k, 6 * k, 0, n_detections=4) for k in range(20)]
    identities = [replace(i, detections=[replace(det, descriptor=sparse_unit()) for det in i.detections])
                  for i in identities]
    d = IdentityDictionary(source(), {"name": "builtin"}, {"method": "ground-iou", "iou_threshold": 0.8},
                           fake_encoder(), identities)
    sizes = {v: d.save(tmp_path / f"v{v}.json", version=v).stat().st_size for v in (1, 2)}
    assert sizes[2] < 0.4 * sizes[1]


def test_save_refuses_a_format_version_it_does_not_write(tmp_path):
    with pytest.raises(DictionaryError, match="format version 4: this keyregion writes 1, 2 or 3"):
        make_dictionary().save(tmp_path / "d.json", version=4)
    assert not (tmp_path / "d.json").exists()


def test_descriptors_are_one_row_per_detection_with_their_identity_index():
    d = make_dictionary(n_detections=2)
    matrix, owners = d.descriptors()
    assert matrix.shape == (10, DIM) and matrix.dtype == np.float32
    assert owners.tolist() == [0, 0, 1, 1, 2, 2, 3, 3, 4, 4]
    assert np.array_equal(matrix[3], d.identities[1].detections[1].descriptor)


def test_local_frame_is_the_source_origin():
    assert make_dictionary().local_frame() == FRAME


def test_summary_reports_counts_area_and_bytes_per_identity_once_loaded(tmp_path):
    d = make_dictionary()
    s = d.summary()
    assert (s["identities"], s["detections"], s["avg_detections"], s["descriptor_dim"]) == (5, 15, 3.0, DIM)
    assert s["encoder"] == "vgg11-random:seed0" and s["encoder_layers"] == ["conv3"] and "bytes" not in s
    assert 24.0 < s["extent_m"][0] < 29.0 and s["area_m2"] > 24 * 1.8
    d.save(tmp_path / "d.json")
    s = IdentityDictionary.load(tmp_path / "d.json").summary()
    assert s["bytes"] == (tmp_path / "d.json").stat().st_size
    assert s["bytes_per_identity"] == round(s["bytes"] / 5) and s["bytes_per_detection"] == round(s["bytes"] / 15)


def test_a_real_fitted_omni_modeler_state_encodes_the_same_after_the_file(tmp_path):
    rng = np.random.default_rng(0)
    crops = [rng.integers(0, 256, (64, 128, 3), dtype=np.uint8) for _ in range(6)]
    model = OmniModeler(n_letters=4, n_words=8, layers=("conv3",), max_samples=500).fit(crops)
    sentences = model.transform(crops)
    centre = FRAME.to_latlon(3.0, 4.0)
    identity = Identity(0, centre, rectangle_latlon(FRAME, centre, 4.4, 1.9, 100.0), 4.4, 1.9, 100.0,
                        [DetectionRecord(f, (0.0, 0.0, 128.0, 64.0), 0.8, sentences[f]) for f in range(6)])
    d = IdentityDictionary(source(), {"name": "builtin"}, {"method": "ground-iou", "iou_threshold": 0.8},
                           model.get_state(), [identity])
    d.save(tmp_path / "d.json")
    loaded = IdentityDictionary.load(tmp_path / "d.json")
    restored = OmniModeler.from_state(loaded.encoder)
    again = restored.transform(crops)
    assert np.allclose(again, sentences, atol=1e-5)
    stored, _ = loaded.descriptors()
    assert stored.shape == (6, sentences.shape[1]) and (np.abs(stored - again) <= half_ulp(again, 2) + 1e-5).all()


def test_rectangle_has_the_metric_size_and_its_long_axis_at_the_heading():
    centre = FRAME.to_latlon(10.0, -5.0)
    quad = rectangle_latlon(FRAME, centre, 4.5, 1.8, 0.0)
    sides = [ground_distance_m(*quad[k], *quad[(k + 1) % 4]) for k in range(4)]
    assert np.allclose(sorted(sides), [1.8, 1.8, 4.5, 4.5], atol=1e-3)
    e, n = FRAME.to_enu(quad[:, 0], quad[:, 1])
    assert np.ptp(n) == pytest.approx(4.5, abs=1e-3) and np.ptp(e) == pytest.approx(1.8, abs=1e-3)


# -- validation -----------------------------------------------------------------------------------


def set_at(path: str, value):
    """A mutation: doc[...path...] = value, the path written as in the messages."""
    def mutate(doc):
        keys = [int(k) if k.isdigit() else k for k in path.replace("[", ".").replace("]", "").split(".")]
        target = doc
        for k in keys[:-1]:
            target = target[k]
        target[keys[-1]] = value
    return mutate


def swap_corners(doc):
    corners = doc["identities"][1]["corners"]
    corners[1], corners[2] = corners[2], corners[1]


def collinear_corners(doc):
    ident = doc["identities"][0]
    lat, lon = ident["center"]["lat"], ident["center"]["lon"]
    ident["corners"] = [[lat - 2e-5, lon], [lat - 1e-5, lon], [lat + 1e-5, lon], [lat + 2e-5, lon]]


def repeat_corner(doc):
    corners = doc["identities"][0]["corners"]
    corners[1] = list(corners[0])


def far_centre(doc):
    lat, lon = FRAME.to_latlon(100.0, 100.0)
    doc["identities"][2]["center"] = {"lat": lat, "lon": lon}


def same_frame_twice(doc):
    dets = doc["identities"][1]["detections"]
    dets[1]["frame"] = dets[0]["frame"]


def half_norm(doc):
    d = doc["identities"][0]["detections"][2]
    d["descriptor"] = [v / 2 for v in d["descriptor"]]


PROBLEMS = [   # of both versions
    (set_at("format", "keyregion-detections"), "not a keyregion identity dictionary"),
    (set_at("version", 4), "version: 4 is newer than this keyregion reads (3)"),
    (set_at("version", 0), "version: the number 0, expected 1, 2 or 3"),
    (set_at("version", True), "version: a boolean, expected 1, 2 or 3"),
    (lambda doc: doc.pop("version"), "missing key 'version'"),
    (lambda doc: doc.pop("identities"), "missing key 'identities'"),
    (set_at("created", "yesterday"), "created: the string 'yesterday' is not in the expected form"),
    (set_at("source.georef", "gps"), "source.georef: the string 'gps', expected one of keypoints, telemetry"),
    (set_at("source.map", 3), "source.map: the number 3, expected null or an object"),
    (set_at("source.map.crs", 3), "source.map.crs: the number 3, expected a string"),
    (set_at("source.camera.fx", 0), "source.camera.fx: 0 is out of range (must be > 0)"),
    (set_at("source.registered_frames", 51), "source.registered_frames: 51 is more than frames 50"),
    (set_at("association.iou_threshold", 1.5), "association.iou_threshold: 1.5 is out of range (must be ≤ 1)"),
    (set_at("encoder.format", "pickle"), "encoder.format: 'pickle', expected 'keyregion-omni-modeler'"),
    (set_at("encoder.version", 7), "encoder.version: 7, this keyregion reads 1"),
    (set_at("encoder.backbone.weights_sha256", "xyz"), "encoder.backbone.weights_sha256: the string 'xyz' is not"),
    (set_at("identities[4].id", 1), "identities[4].id: 1 is also identities[1].id"),
    (set_at("identities[2].center.lat", 91.0), "identities[2].center.lat: 91.0 is out of range (must be ≤ 90)"),
    (set_at("identities[0].corners[1][1]", -181.0), "identities[0].corners[1][1]: -181.0 is out of range"),
    (set_at("identities[3].corners", [[40.0, -83.0]] * 3), "identities[3].corners: 3 items, expected 4"),
    (swap_corners, "identities[1].corners: the quad crosses itself"),
    (collinear_corners, "identities[0].corners: degenerate quad"),
    (repeat_corner, "identities[0].corners: two corners coincide"),
    (far_centre, "identities[2].center: "),
    (set_at("identities[2].length_m", float("nan")), "identities[2].length_m: nan is not a finite number"),
    (set_at("identities[1].width_m", 5.0), "identities[1].width_m: 5.0 is more than length_m 4.5"),
    (set_at("identities[0].heading_deg", 180), "identities[0].heading_deg: 180 is out of range (must be < 180)"),
    (set_at("identities[2].detections", []), "identities[2].detections: 0 items, expected at least 1"),
    (set_at("identities[0].detections[0].bbox_xyxy", [50, 10, 40, 20]),
     "identities[0].detections[0].bbox_xyxy: [50, 10, 40, 20] needs x2 > x1 and y2 > y1"),
    (set_at("identities[0].detections[1].score", 1.2), "identities[0].detections[1].score: 1.2 is out of range"),
    (set_at("identities[4].detections[0].flight", 1),
     "identities[4].detections[0].flight: 1, but the dictionary has 1 flight(s)"),
    (same_frame_twice, "identities[1].detections[1].frame: frame 0 is also detections[0]'s"),
    (set_at("descriptor_dim", 0), "descriptor_dim: 0 is out of range (must be ≥ 1)"),
]

VERSION_1_PROBLEMS = [
    (set_at("identities[3].detections[0].descriptor", [0.25] * 16 + [0.0]),
     f"identities[3].detections[0].descriptor: 17 numbers, expected {DIM}"),
    (set_at("identities[1].detections[2].descriptor[5]", "x"),
     "identities[1].detections[2].descriptor[5]: the string 'x', expected a number"),
    (set_at("identities[0].detections[1].descriptor[3]", float("inf")),
     "identities[0].detections[1].descriptor[3]: inf is not a finite number"),
    (half_norm, "identities[0].detections[2].descriptor: norm 0.5, expected 1"),
    (set_at("identities[0].detections[0].descriptor", 0), "identities[0].detections[0].descriptor: the number 0, "
                                                          "expected a list"),
]


def rows_changed(change):
    """A mutation of version 2's descriptors that keeps the block well formed (shape and hash right)."""
    def mutate(doc):
        rows = decode_block(doc["descriptors"]).copy()
        change(rows)
        doc["descriptors"] = encode_block(rows)
    return mutate


def packed(make_bytes):
    """A mutation of the block's data: `make_bytes(raw array bytes)` → what goes into base64; hash kept right."""
    def mutate(doc):
        raw = decode_block(doc["descriptors"]).tobytes()
        doc["descriptors"]["data"] = base64.b64encode(make_bytes(raw)).decode()
    return mutate


def halve(rows):
    rows[2] /= 2   # identities[0].detections[2]: rows follow the encoded detections in file order


def infinite(rows):
    rows[4, 3] = np.inf


VERSION_2_PROBLEMS = [
    (rows_changed(halve), "identities[0].detections[2].descriptor: norm 0.5, expected 1"),
    (rows_changed(infinite), "identities[1].detections[1].descriptor[3]: inf is not a finite number"),
    (lambda doc: doc.pop("descriptors"), "missing key 'descriptors'"),
    (set_at("descriptors.dtype", "<f4"), "descriptors.dtype: the string '<f4', expected '<f2'"),
    (set_at("descriptors.compression", "none"), "descriptors.compression: the string 'none', expected 'zlib'"),
    (set_at("descriptors.shape", [14, DIM]), f"descriptors.shape: [14, {DIM}], expected [15, {DIM}]"),
    (set_at("descriptors.shape", [15, DIM + 1]), f"descriptors.shape: [15, {DIM + 1}], expected [15, {DIM}]"),
    (set_at("descriptors.sha256", "0" * 64), "descriptors.sha256: not the hash of the descriptors' bytes"),
    (set_at("identities[1].detections[0].descriptor", 7),
     "identities[1].detections[0].descriptor: row 7, expected 3 (the encoded detections take the rows"),
    (set_at("identities[0].detections[0].descriptor", [0.25] * DIM),
     f"identities[0].detections[0].descriptor: a list of {DIM}, expected an integer"),
    (set_at("descriptors.data", "not*base64"), "descriptors.data: not base64"),
    (set_at("descriptors.data", "é"), "descriptors.data: not base64"),
    (packed(lambda raw: raw), "descriptors.data: not a zlib stream"),
    (packed(lambda raw: zlib.compress(raw)[:-8]), "descriptors.data: the zlib stream ends early (truncated)"),
    (packed(lambda raw: zlib.compress(raw + bytes(32))), f"descriptors.data: holds more than 15 × {DIM} float16 need"),
    (packed(lambda raw: zlib.compress(raw) + b"junk"), "descriptors.data: holds more than"),
    (packed(lambda raw: zlib.compress(raw[:-32])), f"descriptors.data: holds 448 bytes, but 15 × {DIM} float16 need "
                                                   "480 bytes"),
    (packed(lambda raw: zlib.compress(raw[:-1] + b"\x01")), "descriptors.sha256: not the hash"),
]

def repacked(key: str, change):
    """A mutation of version 3's `descriptors.<key>` array: `change(array)` in place, hash kept right."""
    def mutate(doc):
        block = doc["descriptors"][key]
        raw = zlib.decompress(base64.b64decode(block["data"]))
        array = np.frombuffer(raw, block["dtype"]).reshape(block["shape"]).copy()
        change(array)
        raw = array.tobytes()
        block.update(sha256=hashlib.sha256(raw).hexdigest(), data=base64.b64encode(zlib.compress(raw)).decode())
    return mutate


def _set(index, value):
    def change(array):
        array[index] = value
    return change


VERSION_3_PROBLEMS = [
    (set_at("descriptors.quantizer", "scalar"), "descriptors.quantizer: the string 'scalar', expected 'product'"),
    (set_at("descriptors.codes.dtype", "<f2"), "descriptors.codes.dtype: the string '<f2', expected '|u1'"),
    (set_at("descriptors.codebook.shape", [4, 15, 5]), "descriptors.codebook.shape: [4, 15, 5], expected [slices, "
                                                       f"centroids (1 to 256), numbers a slice] with slices × numbers "
                                                       f"= {DIM}"),
    (set_at("descriptors.codes.shape", [14, 4]), "descriptors.codes.shape: [14, 4], expected [15, 4]"),
    (set_at("descriptors.codes.sha256", "0" * 64), "descriptors.codes.sha256: not the hash of the codes' bytes"),
    (set_at("descriptors.codebook.sha256", "0" * 64),
     "descriptors.codebook.sha256: not the hash of the codebook's bytes"),
    (repacked("codes", _set((2, 1), 200)), "descriptors.codes: a code of 200, but the codebook has 15 centroids"),
    (repacked("codebook", _set((0, 0, 0), np.inf)), "descriptors.codebook: holds a number that is not finite"),
    (repacked("codebook", lambda a: a.fill(0)), "identities[0].detections[0].descriptor: norm 0, expected 1"),
    (set_at("identities[1].detections[0].descriptor", 7),
     "identities[1].detections[0].descriptor: row 7, expected 3 (the encoded detections take the rows"),
]

CASES = ([(v, *p) for v in (3, 2, 1) for p in PROBLEMS] + [(1, *p) for p in VERSION_1_PROBLEMS]
         + [(2, *p) for p in VERSION_2_PROBLEMS] + [(3, *p) for p in VERSION_3_PROBLEMS])


@pytest.mark.parametrize("version, mutate, message", CASES, ids=[f"v{v}: {m}" for v, _, m in CASES])
def test_validate_names_the_first_problem_and_where_it_is(version, mutate, message):
    doc = make_dictionary().to_json(version)
    validate(copy.deepcopy(doc))  # the untouched document is valid
    mutate(doc)
    with pytest.raises(DictionaryError) as info:
        validate(doc)
    text = str(info.value)
    assert message in text and "\n" not in text, text
    assert isinstance(info.value, InputError)


def test_validate_refuses_what_is_not_a_json_object():
    with pytest.raises(DictionaryError, match="the JSON is a list of 2, expected an object"):
        validate([1, 2])


def test_from_json_refuses_an_invalid_document():
    doc = make_dictionary().to_json()
    doc["identities"][0]["id"] = "zero"
    with pytest.raises(DictionaryError, match=r"identities\[0\]\.id: the string 'zero', expected an integer"):
        IdentityDictionary.from_json(doc)


def test_published_schema_is_draft_2020_12_and_types_descriptors_by_version():
    Draft202012Validator.check_schema(schema())
    full = Draft202012Validator(schema())
    old, new = make_dictionary().to_json(1), make_dictionary().to_json(2)
    assert not list(full.iter_errors(old)) and not list(full.iter_errors(new))
    old["identities"][0]["detections"][0]["descriptor"][0] = True
    assert list(full.iter_errors(old))
    with pytest.raises(DictionaryError, match=r"descriptor\[0\]: a boolean, expected a number"):
        validate(old)
    new["identities"][0]["detections"][0]["descriptor"] = 0.5
    assert list(full.iter_errors(new))
    without_block = make_dictionary().to_json(2)
    del without_block["descriptors"]
    assert list(full.iter_errors(without_block))


# -- loading files ----------------------------------------------------------------------------------


def _write(path, content):
    path.write_bytes(content if isinstance(content, bytes) else content.encode())
    return path


@pytest.mark.parametrize("content, message", [
    ("half", "ends early at line"),
    ("pickle", "is a Python pickle, not JSON"),
    ("", "is empty"),
    (b"\xff\xfe\x00binary", "not a UTF-8 JSON text file"),
    ('{"format": "keyregion-identity-dictionary", "version": NaN}', "NaN is not a JSON number"),
    ("{'single': 'quotes'}", "is not valid JSON (line 1 column 2"),
    ('{"frame_000001.jpg": []}', "not a keyregion identity dictionary (format None"),
])
def test_load_refuses_bad_files_in_one_line_naming_the_file(content, message, tmp_path):
    good = tmp_path / "good.json"
    make_dictionary().save(good)
    if content == "half":
        content = good.read_bytes()[: good.stat().st_size // 2]
    elif content == "pickle":
        content = pickle.dumps(json.loads(good.read_text()))
    bad = _write(tmp_path / "bad.json", content)
    with pytest.raises(DictionaryError) as info:
        IdentityDictionary.load(bad)
    assert str(info.value).startswith(f"{bad}: ") and message in str(info.value) and "\n" not in str(info.value)


def test_load_says_when_the_file_is_missing(tmp_path):
    with pytest.raises(DictionaryError, match="nope.json: no such file"):
        IdentityDictionary.load(tmp_path / "nope.json")


# -- saving -----------------------------------------------------------------------------------------


def test_save_refuses_an_existing_file_unless_overwrite(tmp_path):
    path = tmp_path / "d.json"
    make_dictionary(seed=0).save(path)
    before = path.read_bytes()
    with pytest.raises(InputError, match="already exists"):
        make_dictionary(seed=1).save(path)
    assert path.read_bytes() == before
    make_dictionary(seed=1).save(path, overwrite=True)
    assert path.read_bytes() != before
    assert IdentityDictionary.load(path).to_json()["identities"] == make_dictionary(seed=1).to_json()["identities"]


def test_a_failed_write_leaves_the_old_file_intact(tmp_path, monkeypatch):
    path = tmp_path / "d.json"
    make_dictionary(seed=0).save(path)
    before = path.read_bytes()

    def disk_full(*_):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr("keyregion.fileio.os.replace", disk_full)
    with pytest.raises(OSError, match="No space left"):
        make_dictionary(seed=1).save(path, overwrite=True)
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["d.json"]  # no temporary file left behind


def test_an_invalid_dictionary_is_never_written(tmp_path):
    path = tmp_path / "d.json"
    make_dictionary().save(path)
    before = path.read_bytes()
    bad = make_dictionary(seed=3)
    bad.identities[1] = car(0, 6, 0)  # a second id 0
    with pytest.raises(DictionaryError, match=r"not saving .*identities\[1\]\.id: 0 is also identities\[0\]\.id"):
        bad.save(path, overwrite=True)
    assert path.read_bytes() == before


# -- merging ----------------------------------------------------------------------------------------


def second_flight(positions, n_detections: int = 1, encoder=None) -> IdentityDictionary:
    identities = [car(k, e, n, n_detections, seed=7, first_frame=100) for k, (e, n) in enumerate(positions)]
    return IdentityDictionary(source("mapping-2"), {"name": "builtin", "slice_size": 512},
                              {"method": "ground-iou", "iou_threshold": 0.8}, encoder or fake_encoder(), identities)


def test_merge_joins_coinciding_identities_and_keeps_the_others(tmp_path):
    a = make_dictionary()                                             # cars at x = 0, 6, 12, 18, 24 m, 3 detections
    b = second_flight([(40, 0), (12.8, 0.4), (18.2, 0), (50, 3)])     # two seen again, two new
    merged = merge(a, b)
    assert [i.id for i in merged.identities] == [0, 1, 2, 3, 4, 5, 6]
    counts = [len(i.detections) for i in merged.identities]
    assert counts == [3, 3, 4, 4, 3, 1, 1]
    joined = merged.identities[2]
    assert [d.flight for d in joined.detections] == [0, 0, 0, 1]
    e, n = FRAME.to_enu(*joined.center_latlon)
    assert e == pytest.approx(12 + 0.8 / 4, abs=1e-6) and n == pytest.approx(0.4 / 4, abs=1e-6)
    assert FRAME.to_enu(*merged.identities[5].center_latlon)[0] == pytest.approx(40.0, abs=1e-6)
    assert [d.flight for d in merged.identities[6].detections] == [1]
    assert merged.source["flight"] == "mapping-1" and merged.source["merged_from"] == [b.source]
    assert merged.association["merge_distance_m"] == 1.5
    merged.save(tmp_path / "m.json")
    loaded = IdentityDictionary.load(tmp_path / "m.json")
    assert loaded.summary()["flights"] == 2 and loaded.summary()["detections"] == 15 + 4
    assert a.to_json()["identities"] == make_dictionary().to_json()["identities"]  # inputs untouched


def test_merge_is_deterministic():
    a, b = make_dictionary(), second_flight([(40, 0), (12.8, 0.4), (6.1, 0)])
    first, second = merge(a, b).to_json(), merge(a, b).to_json()
    first.pop("created"), second.pop("created")
    assert first == second


def test_merge_joins_only_mutual_nearest_neighbours_within_the_distance():
    a = make_dictionary(positions=((0, 0), (10, 0)))
    b = second_flight([(0.5, 0), (1.0, 0), (11.6, 0)])   # two near car 0: only the nearer joins; 11.6 is too far
    merged = merge(a, b)
    assert [len(i.detections) for i in merged.identities] == [4, 3, 1, 1]
    assert FRAME.to_enu(*merged.identities[2].center_latlon)[0] == pytest.approx(1.0, abs=1e-6)
    assert len(merge(a, b, distance_m=2.0).identities) == 3


def test_merge_averages_headings_as_axes():
    a = make_dictionary(positions=((0, 0),))
    a.identities[0] = car(0, 0, 0, heading=179.0)
    b = second_flight([(0.2, 0)], n_detections=3)
    b.identities[0] = car(0, 0.2, 0, 3, heading=1.0, seed=7, first_frame=100)
    joined = merge(a, b).identities[0]
    assert min(joined.heading_deg, 180 - joined.heading_deg) == pytest.approx(0.0, abs=1e-6)
    validate(merge(a, b).to_json())


def test_merging_a_merged_dictionary_numbers_every_flight():
    a, b = make_dictionary(), second_flight([(40, 0)])
    c = IdentityDictionary(source("mapping-3"), a.detector, a.association, a.encoder,
                           [car(0, 40.3, 0, 1, seed=9, first_frame=200), car(1, 70, 0, 1, seed=9)])
    merged = merge(merge(a, b), c)
    assert [s["flight"] for s in merged.sources] == ["mapping-1", "mapping-2", "mapping-3"]
    assert [d.flight for d in merged.identities[5].detections] == [1, 2]
    assert [d.flight for d in merged.identities[6].detections] == [2]
    validate(merged.to_json())


def test_merge_refuses_dictionaries_encoded_differently():
    a = make_dictionary()
    with pytest.raises(DictionaryError, match="fitted on different crops, so their descriptors are not comparable"):
        merge(a, second_flight([(0, 0)], encoder=fake_encoder(tag=1)))
    with pytest.raises(DictionaryError, match=r"different backbones.*--encoder-from"):
        merge(a, second_flight([(0, 0)], encoder=fake_encoder(sha="cd" * 32)))


def test_merge_takes_one_fit_stored_as_encoder_version_1_and_as_version_2():
    """kr-map --encoder-from an older dictionary writes its encoder as version 2: the two still merge."""
    merged = merge(make_dictionary(), second_flight([(0, 0)], encoder=fake_encoder(version=2)))
    assert merged.encoder["version"] == 1 and len(merged.sources) == 2
    with pytest.raises(DictionaryError, match="fitted on different crops"):
        merge(make_dictionary(), second_flight([(0, 0)], encoder=fake_encoder(tag=1, version=2)))


def test_merge_refuses_a_distance_that_is_not_positive():
    with pytest.raises(DictionaryError, match="must be > 0"):
        merge(make_dictionary(), second_flight([(0, 0)]), distance_m=0)


def test_dictionary_needs_descriptor_dim_when_it_has_no_detections():
    with pytest.raises(DictionaryError, match="descriptor_dim is needed"):
        IdentityDictionary(source(), {"name": "builtin"}, {"method": "ground-iou", "iou_threshold": 0.8},
                           fake_encoder(), [])
    empty = IdentityDictionary(source(), {"name": "builtin"}, {"method": "ground-iou", "iou_threshold": 0.8},
                               fake_encoder(), [], descriptor_dim=8)
    validate(empty.to_json())
    assert empty.descriptors()[0].shape == (0, 8) and empty.summary()["area_m2"] is None
    assert not math.isnan(empty.summary()["avg_detections"])


def test_sightings_without_a_descriptor_round_trip_and_stay_out_of_the_index():
    encoded = DetectionRecord(3, (0.0, 0.0, 1.0, 1.0), 0.5, np.eye(8, dtype=np.float32)[0])
    plain = DetectionRecord(4, (0.0, 0.0, 1.0, 1.0), 0.5)
    assert "descriptor" not in plain.to_json()
    assert DetectionRecord.from_json(plain.to_json()).descriptor is None
    with pytest.raises(ValueError, match="frame 3: a descriptor must be 1-D"):
        DetectionRecord(3, (0.0, 0.0, 1.0, 1.0), 0.5, np.zeros((2, 4), np.float32))
    ident = Identity(0, (40.0, -83.0), rectangle_latlon(LocalFrame(40.0, -83.0), (40.0, -83.0), 4.5, 1.8, 30.0),
                     4.5, 1.8, 30.0, [encoded, plain])
    d = IdentityDictionary(source(), {"name": "builtin"}, {"method": "ground-iou", "iou_threshold": 0.8},
                           fake_encoder(), [ident])
    validate(d.to_json())
    vectors, owners = d.descriptors()
    assert vectors.shape == (1, 8) and owners.tolist() == [0]
