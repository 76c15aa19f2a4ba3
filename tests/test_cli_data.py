"""kr-data through its command line: list, path, fetch --from a mirror (verified, and a corrupted
copy refused with nothing left), a fetch over loopback HTTP, and the refusal of a mirror-only set."""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass

import pytest

from keyregion import datasets
from keyregion.cli.data import main
from tests.test_datasets import MIRROR, fake_set, leftovers, server  # noqa: F401  (server is a fixture)

needs_mirror = pytest.mark.skipif(not (MIRROR / "uav-satellite-pairs").is_dir(),
                                  reason="no offline mirror of the real sets here")


@pytest.fixture(autouse=True)
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("KEYREGION_DATA", str(tmp_path / "cache"))
    return tmp_path / "cache"


@dataclass(frozen=True)
class Ran:
    """One kr-data run: exit code, stdout, stderr."""

    code: int
    out: str
    err: str

    @property
    def summary(self) -> dict:
        return json.loads(self.out.strip().splitlines()[-1])

    @property
    def error(self) -> str:
        lines = [line for line in self.err.splitlines() if line.startswith("kr-data: error:")]
        assert len(lines) == 1, self.err
        return lines[0]


def kr_data(capsys, *argv) -> Ran:
    with pytest.raises(SystemExit) as done:
        main([str(a) for a in argv])
    return Ran(done.value.code, *capsys.readouterr())


def test_list_names_every_set_with_its_licence_use_and_source(capsys, cache):
    ran = kr_data(capsys, "list", "--json")
    assert ran.code == 0 and ran.summary["root"] == str(cache)
    sets = {s["name"]: s for s in ran.summary["sets"]}
    assert len(sets) == 6 and not sets["uas-columbus"]["fetchable"] and sets["ilkeston"]["fetchable"]
    assert sets["ilkeston"]["licence"] == "MIT" and sets["ilkeston"]["use"] == "training allowed"
    assert "rdslauder/DroneMapping@98d1aa8" in ran.err and "uas-columbus (80 files" in ran.err
    assert "cats-vehicles (385 files, 11.2 MB; fetchable): no licence — evaluation only" in ran.err


def test_path_prints_the_cache_or_a_set_in_it(capsys, cache):
    ran = kr_data(capsys, "path")
    assert ran.code == 0 and ran.out.strip() == str(cache) and "not there yet" in ran.err
    ran = kr_data(capsys, "path", "ilkeston")
    assert ran.code == 0 and ran.out.strip() == str(cache / "ilkeston")
    ran = kr_data(capsys, "path", "nope")
    assert ran.code == 2 and "unknown data set(s) nope" in ran.error


@needs_mirror
def test_fetch_from_the_mirror_verifies_and_says_the_licence(capsys, cache):
    ran = kr_data(capsys, "fetch", "uav-satellite-pairs", "--from", MIRROR, "-q", "--json")
    assert ran.code == 0, ran.err
    got = ran.summary["sets"]["uav-satellite-pairs"]
    assert (got["status"], got["files"], got["left_out"]) == ("fetched", 13, [])
    assert "uav-satellite-pairs: Apache-2.0; satellite images: Google / Esri terms — evaluation only" in ran.err
    assert (cache / "uav-satellite-pairs" / "exampleOfData" / "uav.png").is_file()
    ran = kr_data(capsys, "path", "uav-satellite-pairs")
    assert ran.out.strip() == str(cache / "uav-satellite-pairs") and "not there yet" not in ran.err
    ran = kr_data(capsys, "fetch", "uav-satellite-pairs", "--from", MIRROR)
    assert ran.code == 0 and "already in" in ran.err


@needs_mirror
def test_a_corrupted_mirror_copy_exits_2_and_leaves_no_partial_set(capsys, tmp_path, cache):
    mirror = tmp_path / "mirror"
    shutil.copytree(MIRROR / "uav-satellite-pairs", mirror / "uav-satellite-pairs")
    damaged = mirror / "uav-satellite-pairs" / "sat_2.png"
    data = bytearray(damaged.read_bytes())
    data[1000] ^= 0xFF
    damaged.write_bytes(bytes(data))
    ran = kr_data(capsys, "fetch", "uav-satellite-pairs", "--from", mirror, "-q")
    assert ran.code == 2 and "uav-satellite-pairs/sat_2.png: SHA-256 of" in ran.error and "not kept" in ran.error
    assert leftovers(cache) == []


def test_a_mirror_only_set_is_refused_before_anything_is_fetched(capsys, cache):
    ran = kr_data(capsys, "fetch", "uav-satellite-pairs", "uas-columbus")
    assert ran.code == 2
    assert "uas-columbus: cannot be fetched" in ran.error and "pickle" in ran.error and "--from DIR" in ran.error
    assert leftovers(cache) == []


def test_fetch_over_loopback_http_leaves_the_notes_out(capsys, tmp_path, server, monkeypatch):  # noqa: F811
    served, base_url = server
    fake = fake_set(tmp_path / "mirror", served)
    monkeypatch.setattr(datasets, "URL", base_url)
    monkeypatch.setattr(datasets, "load_manifest", lambda path=None: {"fake": fake})
    ran = kr_data(capsys, "fetch", "fake", "-q", "--json")
    assert ran.code == 0, ran.err
    got = ran.summary["sets"]["fake"]
    assert (got["files"], got["left_out"]) == (3, ["README.md"])
    assert "fake: MIT — training allowed (keep LICENSE)" in ran.err
    assert "left out, only in a mirror: README.md" in ran.err


def test_bad_input_exits_2_with_one_line(capsys, tmp_path):
    ran = kr_data(capsys, "fetch", "ilkeston", "--from", tmp_path / "nowhere")
    assert ran.code == 2 and "no such mirror folder" in ran.error
    ran = kr_data(capsys, "fetch")
    assert ran.code == 2 and "Missing argument" in ran.error
