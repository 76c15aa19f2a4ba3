"""kr-dict through its command line: info (with a picture), validate, merge, convert, and bad files."""

from __future__ import annotations

import json
import pickle
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyproj
import pytest
from affine import Affine
from keyregion.cli.dict import main

from keyregion.dictionary import IdentityDictionary
from keyregion.geo import write_geotiff
from tests.test_dictionary import ORIGIN, fake_encoder, half_ulp, make_dictionary, second_flight


def run(argv, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return exit_info.value.code, out, err


def one_line(err: str) -> str:
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1, err
    return lines[0]


@pytest.fixture
def saved(tmp_path) -> Path:
    path = tmp_path / "a.json"
    make_dictionary().save(path)
    return path


def test_info_summarises_and_writes_a_png_of_the_identities(saved, tmp_path, capsys):
    code, out, err = run(["info", saved, "--png", tmp_path / "ids.png", "--json"], capsys)
    assert code == 0, err
    summary = json.loads(out.strip().splitlines()[-1])
    assert {"identities", "detections", "avg_detections", "descriptor_dim", "encoder", "area_m2", "bytes",
            "bytes_per_identity", "bytes_per_detection", "flights", "frames", "png", "version"} <= set(summary)
    assert (summary["identities"], summary["detections"], summary["flights"], summary["version"]) == (5, 15, 1, 2)
    assert (tmp_path / "ids.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert (tmp_path / "ids.png").stat().st_size > 5000
    assert "5 identities, 15 detections" in err


def test_info_draws_over_a_reference_map(saved, tmp_path, capsys):
    x0, y0 = pyproj.Transformer.from_crs(4326, 3857, always_xy=True).transform(ORIGIN[1], ORIGIN[0])
    image = np.full((500, 500, 3), 120, np.uint8)
    write_geotiff(tmp_path / "map.tif", image, Affine(0.2, 0, x0 - 20, 0, -0.2, y0 + 30), "EPSG:3857")
    code, out, err = run(["info", saved, "--png", tmp_path / "ids.png", "--map", tmp_path / "map.tif"], capsys)
    assert code == 0, err
    assert out == "" and (tmp_path / "ids.png").stat().st_size > 5000


def test_info_map_without_png_is_a_usage_error(saved, tmp_path, capsys):
    code, _, err = run(["info", saved, "--map", tmp_path / "map.tif"], capsys)
    assert code == 2 and "give --png" in one_line(err)


def test_validate_says_valid(saved, capsys):
    code, out, err = run(["validate", saved, "--json"], capsys)
    assert code == 0 and "valid (5 identities, 15 detections)" in err
    assert json.loads(out.strip().splitlines()[-1]) == {"valid": True, "path": str(saved), "identities": 5,
                                                        "detections": 15}


def cut_descriptor(doc):
    doc["identities"][3]["detections"][0]["descriptor"] = doc["identities"][3]["detections"][0]["descriptor"][:11]


def wrong_hash(doc):
    doc["descriptors"]["sha256"] = "0" * 64


@pytest.mark.parametrize("version, spoil, message", [
    (1, cut_descriptor, "identities[3].detections[0].descriptor: 11 numbers, expected 16"),
    (2, wrong_hash, "descriptors.sha256: not the hash of the descriptors' bytes"),
])
def test_validate_names_the_first_problem_in_one_line_and_exits_2(version, spoil, message, tmp_path, capsys):
    path = make_dictionary().save(tmp_path / "d.json", version=version)
    doc = json.loads(path.read_text())
    spoil(doc)
    path.write_text(json.dumps(doc))
    code, out, err = run(["validate", path, "--json"], capsys)
    line = one_line(err)
    assert code == 2 and line.startswith("kr-dict: error: ")
    assert f"{path}: {message}" in line
    assert json.loads(out.strip().splitlines()[-1])["valid"] is False


def test_convert_writes_a_version_1_file_as_version_2_with_the_same_identities(tmp_path, capsys):
    old = make_dictionary().save(tmp_path / "v1.json", version=1)
    code, _, err = run(["info", old], capsys)
    assert code == 0 and "format version 1 (kr-dict convert writes version 2" in err
    code, out, err = run(["convert", old, "-o", tmp_path / "v2.json", "--json"], capsys)
    assert code == 0, err
    summary = json.loads(out.strip().splitlines()[-1])
    new = IdentityDictionary.load(tmp_path / "v2.json")
    assert (summary["from_version"], summary["version"], new.file_version) == (1, 2, 2)
    assert (summary["bytes_in"], summary["bytes"]) == (old.stat().st_size, (tmp_path / "v2.json").stat().st_size)
    assert summary["identities"] == 5 and "→" in one_line(err)
    before = IdentityDictionary.load(old)
    assert [i.to_json()["corners"] for i in new.identities] == [i.to_json()["corners"] for i in before.identities]
    vectors, owners = new.descriptors()
    assert (np.abs(vectors - before.descriptors()[0]) <= half_ulp(vectors, 2)).all()
    assert owners.tolist() == before.descriptors()[1].tolist()


def test_convert_writes_version_1_for_older_keyregions_on_request(saved, tmp_path, capsys):
    code, _, err = run(["convert", saved, "-o", tmp_path / "v1.json", "--format-version", "1"], capsys)
    assert code == 0, err
    doc = json.loads((tmp_path / "v1.json").read_text())
    assert doc["version"] == 1 and "descriptors" not in doc
    assert len(doc["identities"][0]["detections"][0]["descriptor"]) == 16


def test_convert_writes_the_product_quantized_version_3_on_request(tmp_path, capsys):
    old = make_dictionary().save(tmp_path / "v2.json")
    code, out, err = run(["convert", old, "-o", tmp_path / "v3.json", "--format-version", "3", "--json"], capsys)
    assert code == 0, err
    summary = json.loads(out.strip().splitlines()[-1])
    new = IdentityDictionary.load(tmp_path / "v3.json")
    assert (summary["from_version"], summary["version"], new.file_version) == (2, 3, 3)
    assert json.loads((tmp_path / "v3.json").read_text())["descriptors"]["quantizer"] == "product"
    before = IdentityDictionary.load(old).descriptors()[0]
    assert (np.einsum("nd,nd->n", new.descriptors()[0], before) > 0.999).all()


def test_convert_refuses_an_unknown_version_and_an_existing_output(saved, tmp_path, capsys):
    code, _, err = run(["convert", saved, "-o", tmp_path / "out.json", "--format-version", "4"], capsys)
    assert code == 2 and "--format-version" in one_line(err) and not (tmp_path / "out.json").exists()
    code, _, err = run(["convert", saved, "-o", saved], capsys)
    assert code == 2 and "already exists" in one_line(err)


@pytest.mark.parametrize("kind, message", [("truncated", "truncated"), ("pickle", "pickle, not JSON")])
@pytest.mark.parametrize("command", ["validate", "info", "convert"])
def test_a_truncated_or_pickled_file_is_refused_with_exit_2(kind, message, command, saved, tmp_path, capsys):
    data = saved.read_bytes()
    bad = tmp_path / "bad.json"
    bad.write_bytes(data[: len(data) * 2 // 3] if kind == "truncated" else pickle.dumps(json.loads(data)))
    code, out, err = run([command, bad, *(["-o", tmp_path / "out.json"] if command == "convert" else [])], capsys)
    assert code == 2 and message in one_line(err) and out == ""


def test_merge_writes_the_joined_dictionary(saved, tmp_path, capsys):
    second_flight([(40, 0), (12.8, 0.4), (18.2, 0)]).save(tmp_path / "b.json")
    code, out, err = run(["merge", saved, tmp_path / "b.json", "-o", tmp_path / "c.json", "--json"], capsys)
    assert code == 0, err
    summary = json.loads(out.strip().splitlines()[-1])
    assert (summary["a_identities"], summary["b_identities"], summary["joined"], summary["identities"]) == (5, 3, 2, 6)
    assert summary["flights"] == 2 and summary["warnings"] == []
    merged = IdentityDictionary.load(tmp_path / "c.json")
    assert len(merged.identities) == 6 and merged.source["merged_from"][0]["flight"] == "mapping-2"


def test_merge_refuses_to_overwrite_without_overwrite(saved, tmp_path, capsys):
    second_flight([(40, 0)]).save(tmp_path / "b.json")
    (tmp_path / "c.json").write_text("keep me")
    code, _, err = run(["merge", saved, tmp_path / "b.json", "-o", tmp_path / "c.json"], capsys)
    assert code == 2 and "already exists" in one_line(err)
    assert (tmp_path / "c.json").read_text() == "keep me"
    code, _, err = run(["merge", saved, tmp_path / "b.json", "-o", tmp_path / "c.json", "--overwrite"], capsys)
    assert code == 0, err
    assert len(IdentityDictionary.load(tmp_path / "c.json").identities) == 6


def test_merge_refuses_differing_encoders_and_says_how_to_build_the_second(saved, tmp_path, capsys):
    second_flight([(40, 0)], encoder=fake_encoder(tag=1)).save(tmp_path / "b.json")
    code, _, err = run(["merge", saved, tmp_path / "b.json", "-o", tmp_path / "c.json"], capsys)
    line = one_line(err)
    assert code == 2 and "not comparable" in line and f"--encoder-from {saved}" in line
    assert not (tmp_path / "c.json").exists()


def test_installed_kr_dict_script_refuses_a_truncated_file(saved, tmp_path):
    script = Path(sys.executable).with_name("kr-dict")
    bad = tmp_path / "bad.json"
    bad.write_bytes(saved.read_bytes()[:100])
    result = subprocess.run([str(script), "validate", str(bad)], capture_output=True, text=True, timeout=120,
                            check=False)
    assert result.returncode == 2 and result.stdout == ""
    assert "truncated" in one_line(result.stderr)
