"""Bad input is refused at the boundary, once, in one line with exit 2: flights (flight.json,
telemetry, frames), dictionaries (encoder parameters included: `kr-dict validate` and kr-locate
agree), detections files, maps and options; strings from the input never reach the terminal raw;
a dictionary keeps no path of the mapping machine. Each case goes through the command line."""

from __future__ import annotations

import contextlib
import csv
import json
import pickle
import shutil
from pathlib import Path

import numpy as np
import pytest
from affine import Affine

from keyregion.cli.detect import main as kr_detect
from keyregion.cli.dict import main as kr_dict
from keyregion.cli.import_ import main as kr_import
from keyregion.cli.index import main as kr_index
from keyregion.cli.locate import main as kr_locate
from keyregion.cli.map import main as kr_map
from keyregion.cli.sim import main as kr_sim
from keyregion.detection.sources import FileDetections
from keyregion.dictionary import DictionaryError, IdentityDictionary, encoder_block
from keyregion.errors import InputError
from keyregion.flight import Flight
from keyregion.geo import write_geotiff
from tests.conftest import DETECTIONS, labels_as_detections
from tests.test_dictionary import fake_encoder, make_dictionary


def run(main, argv, capfd) -> tuple[int, str, str]:
    """(exit code, stdout, stderr) of a command, stderr read at the file descriptor (libjpeg writes there)."""
    capfd.readouterr()
    with pytest.raises(SystemExit) as exit_info:
        main([str(a) for a in argv])
    out, err = capfd.readouterr()
    return exit_info.value.code, out, err


def refusal(main, argv, capfd) -> str:
    """The one line of a bad-input refusal (exit 2, nothing on stdout, no traceback)."""
    code, out, err = run(main, argv, capfd)
    lines = [line for line in err.splitlines() if line.strip()]
    assert code == 2 and len(lines) == 1 and out == "", err
    return lines[0]


@pytest.fixture
def flight(small_flight, tmp_path) -> Path:
    copy = tmp_path / "flight"
    shutil.copytree(small_flight, copy)
    return copy


def map_args(flight: Path, tmp_path: Path, *extra) -> list:
    return [flight, "-o", tmp_path / "d.json", "--georef", "telemetry", "--no-self-calibrate", "-q", *extra]


def locate_args(flight: Path, tmp_path: Path, dictionary: Path | None = None) -> list:
    return [flight, "--dictionary", dictionary or tmp_path / "d.json", "-o", tmp_path / "t.csv", "-q"]


COMMANDS = {"kr-map": (kr_map, map_args), "kr-locate": (kr_locate, locate_args)}


def rewrite_telemetry(flight: Path, change) -> None:
    """`change(rows)` edits the rows (dicts of text) of telemetry.csv in place."""
    path = flight / "telemetry.csv"
    with path.open(newline="") as fh:
        reader = csv.DictReader(fh)
        columns, rows = reader.fieldnames, list(reader)
    change(rows)
    with path.open("w", newline="") as fh:
        writer = csv.DictWriter(fh, columns)
        writer.writeheader()
        writer.writerows(rows)


def every_row(column: str, value: str):
    def change(rows):
        for row in rows:
            row[column] = value
    return change


def on_row(k: int, **values: str):
    def change(rows):
        rows[k].update(values)
    return change


def time_back(rows):
    rows[3]["time_s"] = str(float(rows[1]["time_s"]) - 0.01)


def frame_twice(rows):
    rows[3]["frame"] = rows[2]["frame"]


def no_rows(rows):
    rows.clear()


TELEMETRY = [  # (change, line, message)
    (every_row("alt_m", "-25.0"), 2, "alt_m -25.0 is not a height above ground (> 0)"),
    (on_row(1, alt_m="1e12"), 3, "alt_m 1000000000000.0 is higher than any aircraft flies"),
    (every_row("heading_deg", "1e300"), 2, "heading_deg 1e+300 is out of range [-720, 720] degrees"),
    (on_row(3, roll_deg="5000"), 5, "roll_deg 5000.0 is out of range [-180, 180] degrees"),
    (time_back, 5, "does not increase (the row before has"),
    (frame_twice, 5, "is listed twice"),
    (on_row(2, lat="91.5"), 4, "lat 91.5 is out of range [-90, 90]"),
    (on_row(2, lon="-180.5"), 4, "lon -180.5 is out of range [-180, 180]"),
    (on_row(1, lon=""), 3, "lat and lon: give both or neither"),
    (on_row(0, frame="-1"), 2, "frame -1 is negative"),
]


@pytest.mark.parametrize("command", COMMANDS)
@pytest.mark.parametrize("change, line, message", TELEMETRY, ids=[m for _, _, m in TELEMETRY])
def test_impossible_telemetry_is_refused_by_kr_map_and_kr_locate_alike_naming_file_and_line(
        command, change, line, message, flight, tmp_path, capfd):
    rewrite_telemetry(flight, change)
    main, args = COMMANDS[command]
    text = refusal(main, args(flight, tmp_path), capfd)
    assert text.startswith(f"{command}: error: {flight / 'telemetry.csv'}:{line}: ") and message in text, text


@pytest.mark.parametrize("command", COMMANDS)
def test_a_flight_without_frames_is_refused(command, flight, tmp_path, capfd):
    rewrite_telemetry(flight, no_rows)
    main, args = COMMANDS[command]
    assert "telemetry.csv: no rows, so the flight has no frames" in refusal(main, args(flight, tmp_path), capfd)


def edit_lines(path: Path, change) -> None:
    lines = path.read_text().splitlines()
    path.write_text("\n".join(change(lines)) + "\n")


@pytest.mark.parametrize("change, message", [
    (lambda lines: [line + (",frame" if k == 0 else ",7") for k, line in enumerate(lines)],
     "telemetry.csv: column(s) frame named twice in the header; keep one of each"),
    (lambda lines: [lines[0], lines[1] + "4" * 200_000, *lines[2:]], "telemetry.csv:2: not CSV (field larger than"),
], ids=["a column twice", "a cell over the csv module's limit"])
def test_telemetry_that_is_no_table_of_one_value_per_column_is_one_line_naming_the_file(change, message, flight,
                                                                                         tmp_path, capfd):
    edit_lines(flight / "telemetry.csv", change)
    assert message in refusal(kr_locate, locate_args(flight, tmp_path), capfd)


def test_telemetry_with_a_utf8_byte_order_mark_reads_as_without(flight):
    rows = Flight.open(flight).telemetry
    path = flight / "telemetry.csv"
    path.write_bytes(b"\xef\xbb\xbf" + path.read_bytes())
    assert Flight.open(flight).telemetry == rows


def test_telemetry_that_is_not_utf8_is_one_line_naming_the_file(flight, tmp_path, capfd):
    path = flight / "telemetry.csv"
    path.write_bytes(path.read_bytes().replace(b"\n", b"\n\xff\xfe", 1))
    text = refusal(kr_map, map_args(flight, tmp_path), capfd)
    assert f"{path}: not utf-8 text" in text


@pytest.mark.parametrize("change, message", [
    (lambda meta: meta.update(fps=0), "fps 0.0 must be a frame rate > 0"),
    (lambda meta: meta["camera"].update(fx=-1.0), "camera fx must be a focal length > 0"),
])
def test_impossible_flight_json_is_refused(change, message, flight, tmp_path, capfd):
    meta = json.loads((flight / "flight.json").read_text())
    change(meta)
    (flight / "flight.json").write_text(json.dumps(meta))
    assert message in refusal(kr_locate, locate_args(flight, tmp_path), capfd)


def deep_json(depth: int = 100_000) -> str:
    return "[" * depth + "]" * depth


def test_a_camera_larger_than_a_frame_can_be_decoded_at_is_refused(flight, tmp_path, capfd):
    meta = json.loads((flight / "flight.json").read_text())
    meta["camera"].update(width=40_000, height=40_000)
    (flight / "flight.json").write_text(json.dumps(meta))
    assert "camera 40000×40000 px is more than a frame can be decoded at (2^30 px)" in \
        refusal(kr_locate, locate_args(flight, tmp_path), capfd)


# -- every JSON input: one reader, one line naming the file --------------------------------------

HOSTILE_JSON = {  # what a JSON file may be instead, and the words of its refusal
    "nested 100 000 deep": (deep_json().encode(), "not valid JSON (nested deeper than 64 levels)"),
    "a pickle": (pickle.dumps({"camera": {}}), "is a Python pickle, not JSON; keyregion never unpickles"),
    "cut short": (b'{"camera": {"width": 25', "not valid JSON: it ends early at line 1 column 24"),
    "NaN": (b'{"fps": NaN}', "not valid JSON (NaN is not a JSON number)"),
    "1e400": (b'{"fps": 1e400}', "not valid JSON (1e400 is too large for a number)"),
    "empty": (b"\n", "is empty"),
    "not UTF-8": (b'{"notes": "caf\xe9"}', "not UTF-8 JSON text"),
}


def flight_json(flight: Path, small_world: Path, tmp_path: Path) -> tuple:
    return kr_locate, locate_args(flight, tmp_path), flight / "flight.json"


def detections_json(flight: Path, small_world: Path, tmp_path: Path) -> tuple:
    return kr_map, map_args(flight, tmp_path, "--detections", tmp_path / "dets.json"), tmp_path / "dets.json"


def world_json(flight: Path, small_world: Path, tmp_path: Path) -> tuple:
    world = shutil.copytree(small_world, tmp_path / "world")
    return kr_sim, ["flight", world, tmp_path / "f2", "-q"], world / "world.json"


def anchor_json(flight: Path, small_world: Path, tmp_path: Path) -> tuple:
    import cv2
    cv2.imwrite(str(tmp_path / "map.png"), np.zeros((64, 64, 3), np.uint8))
    return kr_index, [tmp_path / "map.png", "-o", tmp_path / "i.npz", "-q"], tmp_path / "map.anchor.json"


@pytest.mark.parametrize("where", [flight_json, detections_json, world_json, anchor_json],
                         ids=lambda f: f.__name__)
@pytest.mark.parametrize("kind", HOSTILE_JSON)
def test_every_json_input_refuses_what_is_not_json_in_one_line_naming_the_file(where, kind, flight, small_world,
                                                                                 tmp_path, capfd):
    main, argv, path = where(flight, small_world, tmp_path)
    content, message = HOSTILE_JSON[kind]
    path.write_bytes(content)
    assert f"{path}: {message}" in refusal(main, argv, capfd)


@pytest.mark.parametrize("key, value, message", [
    ("e", "north", "cars[2].e: expected a finite number, got 'north'"),
    ("lat", 200.0, "cars[2]: lat 200.0, lon "),
], ids=["the simulator's field", "a field for readers"])
def test_a_world_file_with_a_value_of_the_wrong_kind_is_refused_before_any_flight_is_flown(key, value, message,
                                                                                            small_world, tmp_path,
                                                                                            capfd):
    world = shutil.copytree(small_world, tmp_path / "world")
    doc = json.loads((world / "world.json").read_text())
    doc["cars"][2][key] = value
    (world / "world.json").write_text(json.dumps(doc))
    text = refusal(kr_sim, ["flight", world, tmp_path / "f", "-q"], capfd)
    assert f"{world / 'world.json'}: damaged world file ({message}" in text
    assert not (tmp_path / "f").exists()


def map_index(tmp_path: Path, change_meta=None, change_arrays=None) -> Path:
    """A SIFT index of a small random map, its JSON header and arrays changed as given."""
    from keyregion.geo import ReferenceMap
    from keyregion.mapindex import MapIndex
    from keyregion.matchers import make_matcher

    image = cv2_blur(np.random.default_rng(0).integers(0, 255, (300, 300, 3), dtype=np.uint8))
    ref_map = ReferenceMap.from_array(image, Affine(0.3, 0, 320000, 0, -0.3, 4430000), "EPSG:32617")
    path = MapIndex.build(ref_map, make_matcher("sift")).save(tmp_path / "index.npz")
    with np.load(path) as data:
        arrays = {k: data[k] for k in data.files}
    meta = json.loads(str(arrays.pop("meta")))
    if change_meta:
        change_meta(meta)
    if change_arrays:
        change_arrays(arrays)
    np.savez(path, **arrays, meta=np.array(json.dumps(meta)))
    return path


def cv2_blur(image: np.ndarray) -> np.ndarray:
    import cv2
    return cv2.GaussianBlur(image, (5, 5), 1.5)


INDEXES = [  # (change_meta, change_arrays, message)
    (lambda m: m.pop("config"), None, "its header is damaged (config: expected an object, got None)"),
    (lambda m: m["config"].update(bucket_px=0), None, "index levels must be >= 1, bucket_px >= 8"),
    (lambda m: m["map"].update(width="wide"), None, "its header is damaged (map.width: expected an integer"),
    (lambda m: m["matcher"].update(name="evil"), None, "its engine 'evil' is not one of"),
    (None, lambda a: a.update(keypoints=a["keypoints"][:, :1]), "keypoints are float32"),
    (None, lambda a: a.update(descriptors=a["descriptors"][:5]), "descriptors are uint8 (5, 128), not 720 rows"),
    (None, lambda a: a["keypoints"].__setitem__(0, np.nan), "keypoints, descriptors or scores hold NaN"),
    (None, lambda a: a["levels"].__setitem__(0, 3), "levels 0..3 are outside the 1 pyramid level(s)"),
]


@pytest.mark.parametrize("change_meta, change_arrays, message", INDEXES, ids=[m for *_, m in INDEXES])
def test_a_tampered_map_index_is_refused_naming_it_before_it_is_used(change_meta, change_arrays, message, tmp_path):
    from keyregion.mapindex import MapIndex

    path = map_index(tmp_path, change_meta, change_arrays)
    with pytest.raises(InputError, match="rebuild it with kr-index") as info:
        MapIndex.load(path)
    assert str(info.value).startswith(f"{path}: ") and message in str(info.value)


def test_a_map_index_holding_pickled_arrays_is_refused_without_unpickling(flight, small_world, tmp_path, capfd):
    path = tmp_path / "index.npz"
    np.savez(path, keypoints=np.array([Path("x")], object), meta=np.array("{}"))
    text = refusal(kr_locate, [flight, "--mode", "sift", "--map", small_world / "map.tif", "--index", path,
                               "-o", tmp_path / "t.csv", "-q"], capfd)
    assert f"{path}: not a keyregion map index (Object arrays cannot be loaded when allow_pickle=False)" in text


def test_json_nested_very_deep_is_bad_input_naming_the_file(flight, tmp_path, capfd):
    (flight / "flight.json").write_text(deep_json())
    assert f"{flight / 'flight.json'}: not valid JSON (nested deeper than 64 levels)" in \
        refusal(kr_map, map_args(flight, tmp_path), capfd)
    bad = tmp_path / "deep.json"
    bad.write_text(deep_json())
    assert f"{bad}: is not valid JSON (nested deeper than 64 levels)" in refusal(kr_dict, ["validate", bad], capfd)


def test_a_detection_scored_true_is_no_score(small_flight, tmp_path, capfd):
    bad = tmp_path / "dets.json"
    bad.write_text(json.dumps({"000001.jpg": [{"bbox_xyxy": [1, 1, 9, 9], "score": True}]}))
    assert "'000001.jpg' detection 0: score True must be a number in [0, 1]" in \
        refusal(kr_map, map_args(small_flight, tmp_path, "--detections", bad), capfd)


def test_a_detections_file_nested_very_deep_is_bad_input(small_flight, tmp_path, capfd):
    bad = tmp_path / "dets.json"
    bad.write_text('{"000000.jpg": ' + deep_json(5000) + "}")
    assert f"{bad}: not valid JSON" in refusal(kr_map, map_args(small_flight, tmp_path, "--detections", bad), capfd)


# -- frames -----------------------------------------------------------------------------------


def cut_frame(frame: Path) -> None:
    frame.write_bytes(frame.read_bytes()[: frame.stat().st_size * 2 // 3])


def tiny_frame(frame: Path) -> None:
    import cv2
    cv2.imwrite(str(frame), np.zeros((1, 1, 3), np.uint8))


def png_frame(frame: Path) -> None:
    import cv2
    frame.write_bytes(cv2.imencode(".png", np.zeros((108, 192, 3), np.uint8))[1].tobytes())


FRAMES = [(cut_frame, "truncated JPEG"), (tiny_frame, "is 1×1 px, but flight.json's camera is 192×108"),
          (png_frame, "not a JPEG")]


@pytest.mark.parametrize("command", [*COMMANDS, "kr-detect"])
@pytest.mark.parametrize("spoil, message", FRAMES, ids=[m for _, m in FRAMES])
def test_a_broken_frame_refuses_the_flight_before_any_work_naming_the_frame(command, spoil, message, flight,
                                                                              tmp_path, capfd):
    frame = flight / "frames" / "000003.jpg"
    spoil(frame)
    main, args = COMMANDS.get(command, (kr_detect, lambda f, t: [f, "-o", t / "dets.json", "-q"]))
    text = refusal(main, args(flight, tmp_path), capfd)
    assert f"{frame}: {message}" in text, text


def corrupt_scan(frame: Path) -> None:
    """Garbage in the middle of the entropy-coded data; the end-of-image marker stays."""
    data = frame.read_bytes()
    middle = data.index(b"\xff\xda") + (len(data) - data.index(b"\xff\xda")) // 2
    frame.write_bytes(data[:middle] + bytes(range(1, 120)) + data[middle + 119:])


def huge_png_header(frame: Path) -> None:
    """A PNG whose header claims 100 000 × 100 000 px (a decompression bomb's first bytes)."""
    import struct
    import zlib

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))
    frame.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", 100_000, 100_000, 8, 2, 0, 0, 0))
                      + chunk(b"IDAT", zlib.compress(b"\0" * 64)) + chunk(b"IEND", b""))


def gif_frame(frame: Path) -> None:
    frame.write_bytes(b"GIF89a\x01\x00\x01\x00\x00\x00\x00;")


DECODING = [(corrupt_scan, "corrupt JPEG (libjpeg: Corrupt JPEG data: "),
            (huge_png_header, "cannot be read as an image (its header claims more than 2^30 pixels)"),
            (gif_frame, "cannot be read as an image")]


@pytest.mark.parametrize("spoil, message", DECODING, ids=[m for _, m in DECODING])
def test_an_image_the_decoder_refuses_is_one_line_and_the_decoders_own_words_stay_off_stderr(spoil, message, flight,
                                                                                              tmp_path, capfd):
    images = tmp_path / "images"
    images.mkdir()
    spoil(shutil.copy(flight / "frames" / "000000.jpg", images / "a.jpg"))
    text = refusal(kr_detect, [images, "-o", tmp_path / "dets.json", "-q"], capfd)
    assert f"{images / 'a.jpg'}: {message}" in text   # refusal() saw one line: no libjpeg or OpenCV log line


def test_a_truncated_image_is_refused_without_libjpeg_writing_on_stderr(flight, tmp_path, capfd):
    images = tmp_path / "images"
    images.mkdir()
    cut_frame(shutil.copy(flight / "frames" / "000000.jpg", images / "a.jpg"))
    text = refusal(kr_detect, [images, "-o", tmp_path / "dets.json", "-q"], capfd)
    assert f"{images / 'a.jpg'}: truncated JPEG" in text  # refusal() saw one line: no "Premature end of JPEG file"


# -- dictionaries -----------------------------------------------------------------------------


def dictionary_file(tmp_path: Path, change=None, **kwargs) -> Path:
    doc = make_dictionary(**kwargs).to_json()
    if change:
        change(doc)
    path = tmp_path / "dict.json"
    path.write_text(json.dumps(doc))
    return path


def set_params(**values):
    return lambda doc: doc["encoder"]["params"].update(values)


def reshape_words(doc):
    doc["encoder"]["layers"]["conv3"]["words"] = [[0.0, 1.0]]


def name_other_layer(doc):
    doc["encoder"]["params"]["layers"] = ["conv4"]


def version_2(damage):
    """The encoder as version 2 writes it (float32 blocks), then `damage`d: block → block."""
    def change(doc):
        doc["encoder"] = fake_encoder(version=2)
        layer = doc["encoder"]["layers"]["conv3"]
        layer["unmixing"] = damage(layer["unmixing"])
    return change


ENCODERS = [
    (set_params(colour_wieght=1.0), "encoder.params: unknown key 'colour_wieght'"),
    (set_params(batch_size=0), "encoder.params.batch_size: 0 is out of range (must be ≥ 1)"),
    (set_params(n_words="many"), "encoder.params.n_words: the string 'many', expected an integer"),
    (set_params(assignment="fuzzy"), "encoder.params.assignment: the string 'fuzzy', expected one of soft, hard"),
    (reshape_words, "encoder.layers.conv3.words: rows of 2 letters, but unmixing makes 1"),
    (name_other_layer, "encoder.params.layers: conv4 but encoder.layers has conv3"),
    (version_2(lambda b: [[1.0, 0.0]]), "encoder.layers.conv3.unmixing: a list of 1, expected an object"),
    (version_2(lambda b: {**b, "dtype": "<f2"}), "encoder.layers.conv3.unmixing.dtype: the string '<f2', expected '<f4'"),
    (version_2(lambda b: {**b, "shape": [1 << 13, 1 << 12]}),
     "encoder.layers.conv3.unmixing.shape: [8192, 4096], 33554432 numbers, more than an encoder's matrix holds"),
    (version_2(lambda b: {**b, "shape": [2]}),
     "encoder.layers.conv3.unmixing.shape: a list of 1, expected 2 positive side(s)"),
    (version_2(lambda b: encoder_block(np.array([[np.inf, 0.0]], np.float32))),
     "encoder.layers.conv3.unmixing: holds a number that is not finite"),
    (version_2(lambda b: {**b, "sha256": "0" * 64}), "encoder.layers.conv3.unmixing.sha256: not the hash"),
]


@pytest.mark.parametrize("change, message", ENCODERS, ids=[m for _, m in ENCODERS])
def test_kr_dict_validate_and_kr_locate_refuse_a_bad_encoder_state_alike(change, message, small_flight, tmp_path,
                                                                          capfd):
    path = dictionary_file(tmp_path, change)
    assert message in refusal(kr_dict, ["validate", path], capfd)
    assert message in refusal(kr_locate, locate_args(small_flight, tmp_path, path), capfd)


def test_the_encoder_rebuilds_only_from_parameters_the_dictionary_validator_accepts():
    from keyregion.encoders import OmniModeler

    state = make_dictionary().encoder
    with pytest.raises(DictionaryError, match="encoder.params.batch_size: 0 is out of range"):
        OmniModeler.from_state({**state, "params": {**state["params"], "batch_size": 0}})
    with pytest.raises(DictionaryError, match="OmniModeler.n_words: 1 is out of range"):
        OmniModeler(n_words=1).fit([])


def test_the_schema_lists_every_encoder_parameter_so_a_new_one_cannot_make_saves_fail():
    from keyregion.dictionary import schema
    from keyregion.encoders import OmniModeler

    listed = set(schema()["$defs"]["encoder_params"]["properties"])
    assert listed == set(OmniModeler().get_params()) - {"backbone_weights"}  # a path of this machine: never stored


def test_an_old_dictionary_with_an_absolute_flight_path_still_loads(tmp_path, capfd):
    path = dictionary_file(tmp_path, flight="/home/someone/flights/mapping-1")
    code, _, err = run(kr_dict, ["info", path], capfd)
    assert code == 0 and "flight /home/someone/flights/mapping-1" in err


def test_a_detections_file_source_is_recorded_by_name_only(small_flight, tmp_path):
    dets = labels_as_detections(shutil.copytree(small_flight, tmp_path / "f"))
    assert FileDetections(dets.resolve(), ["000000.jpg"]).describe() == {"name": "file", "path": DETECTIONS}


# -- untrusted text ---------------------------------------------------------------------------

ESCAPES = "\x1b]0;owned\x07\x1b[2J\x9b31m\u202e"   # retitle, clear, colour (C1 CSI), right-to-left
CONTROLS = {"\x1b", "\x07", "\x9b", "\u202e"}


def test_kr_dict_info_escapes_control_characters_from_the_dictionary(tmp_path, capfd):
    def hostile(doc):
        doc["source"]["flight"] = f"flight{ESCAPES}"
        doc["detector"]["name"] = f"detector{ESCAPES}"
    code, _, err = run(kr_dict, ["info", dictionary_file(tmp_path, hostile)], capfd)
    assert code == 0 and not CONTROLS & set(err), err
    assert r"flight\x1b]0;owned\x07\x1b[2J\x9b31m\u202e" in err and r"detector\x1b]0;" in err


def test_an_error_message_quoting_the_input_escapes_its_control_characters(tmp_path, capfd):
    def hostile_layer(doc):
        layers = doc["encoder"]["layers"]
        layers[f"conv3{ESCAPES}"] = layers.pop("conv3")
    text = refusal(kr_dict, ["validate", dictionary_file(tmp_path, hostile_layer)], capfd)
    assert not CONTROLS & set(text) and r"conv3\x1b]0;owned" in text
    assert str(InputError("a\x1b[2Jb\nc")) == r"a\x1b[2Jb\nc"


# -- maps and options -------------------------------------------------------------------------


@pytest.fixture
def cut_geotiff(tmp_path) -> Path:
    rng = np.random.default_rng(0)
    path = tmp_path / "map.tif"
    write_geotiff(path, rng.integers(0, 255, (700, 600, 3), dtype=np.uint8), Affine(0.3, 0, 320000, 0, -0.3, 4430000),
                  "EPSG:32617")
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    return path


def test_a_truncated_geotiff_is_refused_in_one_line_naming_it(cut_geotiff, small_flight, tmp_path, capfd):
    message = f"{cut_geotiff}: cannot read its pixels: the GeoTIFF is truncated or corrupt"
    assert message in refusal(kr_map, [small_flight, "-o", tmp_path / "d.json", "--map", cut_geotiff, "-q"], capfd)
    saved = dictionary_file(tmp_path)
    assert message in refusal(kr_dict, ["info", saved, "--png", tmp_path / "a.png", "--map", cut_geotiff], capfd)


def geotiff(path: Path, **profile) -> Path:
    import rasterio
    with rasterio.open(path, "w", driver="GTiff", count=3, dtype="uint8", tiled=True, **profile) as dst:
        if not profile.get("sparse_ok"):
            dst.write(np.zeros((3, profile["height"], profile["width"]), np.uint8))
    return path


@pytest.mark.parametrize("profile, message", [
    (dict(width=300_000, height=300_000, sparse_ok=True, blockxsize=4096, blockysize=4096, crs="EPSG:32617",
          transform=Affine(0.3, 0, 320000, 0, -0.3, 4430000)),
     "300000×300000 px is more than keyregion reads (2^36 px"),
    (dict(width=300, height=200), "GeoTIFF has no CRS/geotransform; re-export it georeferenced"),
], ids=["a header claiming 9e10 px", "no georeference"])
def test_a_geotiff_that_cannot_be_a_map_is_refused_in_one_line(profile, message, tmp_path, capfd):
    with pytest.warns(Warning) if "crs" not in profile else contextlib.nullcontext():  # rasterio's, writing it
        path = geotiff(tmp_path / "map.tif", **profile)
    assert f"{path}: {message}" in refusal(kr_index, [path, "-o", tmp_path / "i.npz", "-q"], capfd)


def test_min_support_outside_a_share_names_the_option(flight, tmp_path, capfd):
    assert "--min-support 5.0 must be in [0, 1]" in refusal(kr_map, map_args(flight, tmp_path, "--min-support", "5"),
                                                             capfd)


def test_filters_that_leave_no_identity_name_their_options(flight, tmp_path, capfd):
    dets = labels_as_detections(flight)
    text = refusal(kr_map, map_args(flight, tmp_path, "--detections", dets, "--min-detections", "1000"), capfd)
    assert "is seen often enough (--min-detections 1000, --min-support 0.4): lower them" in text
    assert not (tmp_path / "d.json").exists()


# -- imports ----------------------------------------------------------------------------------


def params_folder(tmp_path: Path, *params: str) -> Path:
    import cv2
    src = tmp_path / "src"
    (src / "images").mkdir(parents=True)
    (src / "params").mkdir()
    for k, text in enumerate(params):
        cv2.imwrite(str(src / "images" / f"{k:06d}.jpg"), np.zeros((30, 40, 3), np.uint8))
        (src / "params" / f"{k:06d}.txt").write_text(text)
    return src


def test_an_import_leaves_heights_at_or_below_the_ground_empty_and_says_how_many(tmp_path, capfd):
    src = params_folder(tmp_path, "GPS = 40.5,-83.25\nheight = 92\n", "GPS = 40.5,-83.25\nheight = -3\n")
    code, out, err = run(kr_import, ["params", src, tmp_path / "f", "--json", "-q"], capfd)
    assert code == 0, err
    assert [row.alt_m for row in Flight.open(tmp_path / "f").telemetry] == [92.0, None]
    assert any("1 of 2 frames logged a height ≤ 0 m" in w for w in json.loads(out.splitlines()[-1])["warnings"])


@pytest.mark.parametrize("spoil, message", [
    (lambda image: image.write_bytes(b""), "cannot be read as an image"),
    (lambda image: image.write_bytes(image.read_bytes()[:-2]), "truncated JPEG"),
], ids=["empty", "cut short"])
def test_an_import_refuses_an_image_it_cannot_use_and_writes_nothing(spoil, message, tmp_path, capfd):
    src = params_folder(tmp_path, "GPS = 40.5,-83.25\n", "GPS = 40.5,-83.26\n")
    image = src / "images" / "000001.jpg"
    spoil(image)
    assert f"{image}: {message}" in refusal(kr_import, ["params", src, tmp_path / "f", "-q"], capfd)
    assert not (tmp_path / "f").exists()


def test_an_import_refuses_a_position_off_the_globe_and_writes_nothing(tmp_path, capfd):
    src = params_folder(tmp_path, "GPS = 40.5,-83.25\n", "GPS = 95.0,-83.25\n")
    assert "frame 1 (000001.jpg): lat 95.0 is out of range [-90, 90]" in \
        refusal(kr_import, ["params", src, tmp_path / "f", "-q"], capfd)
    assert not (tmp_path / "f").exists()


def video_with_log(tmp_path: Path, log: str, suffix: str) -> list:
    """kr-import video arguments for a small MJPG video with this telemetry log (.srt or .csv)."""
    from tests.test_importers import make_video

    video = make_video(tmp_path / "v.avi")
    path = tmp_path / f"log{suffix}"
    path.write_bytes(log.encode())
    return ["video", video, tmp_path / "f", "--srt" if suffix == ".srt" else "--telemetry", path, "-q"]


def srt_log() -> str:
    from tests.test_importers import mini2_line, srt_block
    return "".join(srt_block(i + 1, i * 0.1, mini2_line(40.0, -83.0, 50.0)) for i in range(10))


LOGS = [  # (log, suffix, message)
    (srt_log().replace("\n", "\n\0", 3), ".srt", "log.srt line 2: a NUL byte; this is not a subtitle text file"),
    ("time_s,lat,lon,alt_m,heading_deg\n0,40,-83,50,1e300\n1,40,-83,50,90\n", ".csv",
     "log.csv line 2: heading_deg 1e+300 is out of range [-720, 720] degrees"),
    ("time_s,lat,lon,alt_m,heading_deg\n0," + "4" * 200_000 + ",-83,50,90\n", ".csv", "log.csv:2: not CSV (field larger than field limit"),
]


@pytest.mark.parametrize("log, suffix, message", LOGS, ids=["SRT with a NUL byte", "a raw heading of 1e300",
                                                            "a cell over 128 kB"])
def test_a_video_log_that_is_no_telemetry_is_refused_before_interpolation_and_writes_nothing(log, suffix, message,
                                                                                             tmp_path, capfd):
    assert message in refusal(kr_import, video_with_log(tmp_path, log, suffix), capfd)
    assert not (tmp_path / "f").exists()


def test_a_video_cut_short_is_one_line_with_the_container_readers_words_inside_it(tmp_path, capfd):
    argv = video_with_log(tmp_path, srt_log(), ".srt")
    video = argv[1]
    video.write_bytes(video.read_bytes()[: video.stat().st_size * 2 // 5])
    assert f"{video}: cannot be opened as a video (Unexpected element." in refusal(kr_import, argv, capfd)


def test_a_video_frame_rate_of_nan_names_the_option(tmp_path, capfd):
    argv = video_with_log(tmp_path, srt_log(), ".srt")
    assert "--fps nan: give a rate > 0" in refusal(kr_import, [*argv, "--fps", "nan"], capfd)


def test_a_photo_cut_short_is_skipped_with_a_warning_and_the_flight_written_opens(tmp_path, capfd):
    from tests.test_importers import make_photo

    src = tmp_path / "photos"
    src.mkdir()
    for k in range(3):
        make_photo(src / f"DJI_{k:04d}.JPG", lat=40.0 + k * 1e-4, lon=-83.0, taken=f"2023:03:22 12:20:1{k}")
    cut = src / "DJI_0001.JPG"
    cut.write_bytes(cut.read_bytes()[: cut.stat().st_size // 2])
    code, out, err = run(kr_import, ["photos", src, tmp_path / "f", "-q", "--json"], capfd)
    assert code == 0, err
    assert f"skipped {cut}: truncated JPEG" in " ".join(json.loads(out.splitlines()[-1])["warnings"])
    assert len(Flight.open(tmp_path / "f").telemetry) == 2


def test_an_import_refusal_names_the_photo_the_bad_row_came_from(tmp_path, capfd):
    from tests.test_importers import make_photo

    src = tmp_path / "photos"
    src.mkdir()
    make_photo(src / "DJI_0000.JPG", lat=40.0, lon=-83.0, taken="2023:03:22 12:20:10")
    make_photo(src / "DJI_0001.JPG", lat=95.0, lon=-83.0, taken="2023:03:22 12:20:11")
    assert "frame 1 (DJI_0001.JPG): lat 95.0 is out of range [-90, 90]" in \
        refusal(kr_import, ["photos", src, tmp_path / "f", "-q"], capfd)


@pytest.mark.parametrize("argv, message", [
    (["sim", "world", "OUT", "--lat", "95"], "world centre lat 95.0, lon -83.1287 is off the map"),
    (["sim", "world", "OUT", "--size-m", "nan"], "world size nan m is out of range"),
    (["sim", "flight", "WORLD", "OUT", "--noise", "nan"], "noise nan must be 0 to 100 grey levels"),
    (["sim", "flight", "WORLD", "OUT", "--width", "0"], "frame width × height 0×720 must be 16 to 8192"),
    (["index", "MAP", "-o", "OUT.npz", "--nms-radius-px", "nan"], "index nms_radius_px must be a radius >= 0 px"),
], ids=["kr-sim world --lat 95", "kr-sim world --size-m nan", "kr-sim flight --noise nan", "kr-sim flight --width 0",
        "kr-index --nms-radius-px nan"])
def test_an_option_out_of_its_range_nan_included_is_refused(argv, message, small_world, tmp_path, capfd):
    places = {"OUT": tmp_path / "out", "OUT.npz": tmp_path / "out.npz", "WORLD": small_world,
              "MAP": small_world / "map.tif"}
    main = {"sim": kr_sim, "index": kr_index}[argv[0]]
    assert message in refusal(main, [places.get(a, a) for a in argv[1:]], capfd)
    assert not (tmp_path / "out").exists() and not (tmp_path / "out.npz").exists()


def test_a_world_without_its_orthophoto_is_refused_before_any_flight_is_flown(small_world, tmp_path, capfd):
    world = shutil.copytree(small_world, tmp_path / "world")
    (world / "ground.tif").unlink()
    assert f"{world / 'ground.tif'}: missing from the world folder" in \
        refusal(kr_sim, ["flight", world, tmp_path / "f", "-q"], capfd)


def test_detector_weights_that_are_a_foreign_pickle_are_one_line_without_torchs_warning(flight, tmp_path, capfd):
    weights = tmp_path / "w.pt"
    weights.write_bytes(pickle.dumps({"conv.weight": [1.0]}, protocol=4))
    text = refusal(kr_detect, [flight, "-o", tmp_path / "dets.json", "--model-path", weights, "-q"], capfd)
    assert f"car detector weights {weights} are unreadable (UnpicklingError)" in text


def test_a_failure_of_ours_is_one_line_even_when_its_message_has_line_breaks(capfd):
    import click

    from keyregion.cli._common import entry_point

    @click.command()
    def broken() -> None:
        raise RuntimeError("first\nsecond")

    code, _, err = run(entry_point(broken, "kr-test"), [], capfd)
    assert code == 1 and err.splitlines() == [r"kr-test: failed: RuntimeError: first\nsecond (set KEYREGION_DEBUG=1 for "
                                              "a traceback)"]
