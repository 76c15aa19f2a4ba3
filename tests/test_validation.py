"""Bad input is refused at the boundary, once, in one line with exit 2: flights (flight.json,
telemetry, frames), dictionaries (encoder parameters included: `kr-dict validate` and kr-locate
agree), detections files, maps and options; strings from the input never reach the terminal raw;
a dictionary keeps no path of the mapping machine. Each case goes through the command line."""

from __future__ import annotations

import csv
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from affine import Affine

from keyregion.cli.detect import main as kr_detect
from keyregion.cli.dict import main as kr_dict
from keyregion.cli.import_ import main as kr_import
from keyregion.cli.locate import main as kr_locate
from keyregion.cli.map import main as kr_map
from keyregion.detection.sources import FileDetections
from keyregion.dictionary import DictionaryError, IdentityDictionary
from keyregion.errors import InputError
from keyregion.flight import Flight
from keyregion.geo import write_geotiff
from tests.conftest import DETECTIONS, labels_as_detections
from tests.test_dictionary import make_dictionary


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


def test_json_nested_very_deep_is_bad_input_naming_the_file(flight, tmp_path, capfd):
    (flight / "flight.json").write_text(deep_json())
    assert f"{flight / 'flight.json'}: not valid JSON (nested deeper than 64 levels)" in \
        refusal(kr_map, map_args(flight, tmp_path), capfd)
    bad = tmp_path / "deep.json"
    bad.write_text(deep_json())
    assert f"{bad}: is not valid JSON (nested deeper than 64 levels)" in refusal(kr_dict, ["validate", bad], capfd)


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


ENCODERS = [
    (set_params(colour_wieght=1.0), "encoder.params: unknown key 'colour_wieght'"),
    (set_params(batch_size=0), "encoder.params.batch_size: 0 is out of range (must be ≥ 1)"),
    (set_params(n_words="many"), "encoder.params.n_words: the string 'many', expected an integer"),
    (set_params(assignment="fuzzy"), "encoder.params.assignment: the string 'fuzzy', expected one of soft, hard"),
    (reshape_words, "encoder.layers.conv3.words: rows of 2 letters, but unmixing makes 1"),
    (name_other_layer, "encoder.params.layers: conv4 but encoder.layers has conv3"),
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


def test_an_import_refuses_a_position_off_the_globe_and_writes_nothing(tmp_path, capfd):
    src = params_folder(tmp_path, "GPS = 40.5,-83.25\n", "GPS = 95.0,-83.25\n")
    assert "frame 1: lat 95.0 is out of range [-90, 90]" in refusal(kr_import, ["params", src, tmp_path / "f", "-q"],
                                                                    capfd)
    assert not (tmp_path / "f").exists()
