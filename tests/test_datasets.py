"""The data-set stage: the shipped manifest, the cache root, and fetching from a mirror or over
HTTP (a real server on 127.0.0.1, serving a tiny fake set) with every file checked."""

from __future__ import annotations

import hashlib
import threading
from collections.abc import Iterator
from functools import partial
from http.server import SimpleHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import pytest

from keyregion.datasets import (DataFile, DataSet, default_data_root, fetch, load_manifest, manifest_json,
                                named_sets)
from keyregion.errors import InputError

MIRROR = Path(__file__).resolve().parents[2] / "shared" / "data" / "real"
REPO, COMMIT, OLD = "someone/fake-set", "a" * 40, "b" * 40
FAKE = {  # path in the set → (its bytes, kind, path in the source repository, commit if not the set's)
    "images/Drone2_(9) a.jpg": (b"\xff\xd8 not really a jpeg", "source", "data/images/Drone2_(9) a.jpg", None),
    "labels/one.txt": (b"0 0.5 0.5 0.1 0.2\n", "source", "data/labels/one.txt", None),
    "old/meta": (b"55.5 38.2\n", "source", "exampleOfData/meta", OLD),
    "README.md": (b"# fake: written for the mirror\n", "notes", None, None),
}


def fake_set(mirror: Path, served: Path, files: dict = FAKE, name: str = "fake") -> DataSet:
    """A set laid out as a mirror (mirror/NAME/...) and as its repository (served/REPO/COMMIT/...)."""
    records = []
    for path, (data, kind, source, commit) in files.items():
        (mirror / name / path).parent.mkdir(parents=True, exist_ok=True)
        (mirror / name / path).write_bytes(data)
        if source is not None:
            (served / REPO / (commit or COMMIT) / source).parent.mkdir(parents=True, exist_ok=True)
            (served / REPO / (commit or COMMIT) / source).write_bytes(data)
        records.append(DataFile(path, len(data), hashlib.sha256(data).hexdigest(), kind, source, commit,
                                "" if kind == "source" else "made for the mirror"))
    return DataSet(name, "a fake set", "MIT", "keep LICENSE", True, REPO, COMMIT, tuple(records))


@pytest.fixture
def server(tmp_path) -> Iterator[tuple[Path, str]]:
    """A real HTTP peer on loopback serving tmp_path/served; yields (that folder, base URL)."""
    served = tmp_path / "served"
    served.mkdir()
    httpd = ThreadingHTTPServer(("127.0.0.1", 0), partial(_Quiet, directory=str(served)))
    thread = threading.Thread(target=httpd.serve_forever, daemon=True)
    thread.start()
    try:
        yield served, f"http://127.0.0.1:{httpd.server_port}/{{repo}}/{{commit}}/{{path}}"
    finally:
        httpd.shutdown()
        httpd.server_close()
        thread.join(timeout=5)


class _Quiet(SimpleHTTPRequestHandler):
    def log_message(self, *args) -> None:
        pass


def leftovers(dest: Path) -> list[str]:
    return sorted(p.name for p in dest.iterdir()) if dest.exists() else []


def test_the_cache_root_is_keyregion_data_then_xdg_then_home(monkeypatch, tmp_path):
    monkeypatch.setenv("KEYREGION_DATA", str(tmp_path / "mine"))
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert default_data_root() == tmp_path / "mine"
    monkeypatch.delenv("KEYREGION_DATA")
    assert default_data_root() == tmp_path / "xdg" / "keyregion" / "data"
    monkeypatch.delenv("XDG_CACHE_HOME")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert default_data_root() == tmp_path / "home" / ".cache" / "keyregion" / "data"


def test_the_shipped_manifest_names_each_set_its_licence_and_use():
    sets = load_manifest()
    assert list(sets) == ["aerial-cars", "brighton-beach", "cats-vehicles", "ilkeston", "uas-columbus",
                          "uav-satellite-pairs"]
    assert [n for n, s in sets.items() if s.training_allowed] == ["brighton-beach", "ilkeston"]
    assert [(p.folder, p.training_allowed) for p in sets["aerial-cars"].parts] == [("train", True), ("eval", False)]
    assert sets["aerial-cars"].use.startswith("training allowed for train/ only")
    assert sets["cats-vehicles"].use == "evaluation only"
    for s in sets.values():
        assert len(s.commit) == 40 and s.repo.count("/") == 1 and s.files
        assert all(len(f.sha256) == 64 and f.size > 0 for f in s.files)
        assert any(f.path == "README.md" and f.kind == "notes" for f in s.files)


def test_only_uas_columbus_is_mirror_only_because_of_its_derived_files():
    sets = load_manifest()
    assert [n for n, s in sets.items() if s.mirror_only] == ["uas-columbus"]
    columbus = {f.path: f for f in sets["uas-columbus"].files}
    assert columbus["images/001001.jpg"].kind == "derived" and "001001.png" in columbus["images/001001.jpg"].note
    assert columbus["tracks_json/001001.json"].kind == "derived" and "pickle" in columbus["tracks_json/001001.json"].note
    assert columbus["params/001001.txt"].source == "sampleData/params/001001.txt"


def test_source_paths_and_commits_follow_the_readmes():
    sets = load_manifest()
    ilkeston = {f.path: f for f in sets["ilkeston"].files}
    assert ilkeston["images/DJI_0713.JPG"].source == "Test_Images/1_Standard/DJI_0713.JPG"
    assert ilkeston["metadata.csv"].kind == "notes"
    pairs = sets["uav-satellite-pairs"]
    files = {f.path: f for f in pairs.files}
    assert files["aer_1.png"].source == "new_tool/tests/exp_data/aer_1.png" and files["aer_1.png"].commit is None
    assert pairs.url(files["exampleOfData/uav.png"]) == ("https://raw.githubusercontent.com/AnNyiiik/"
                                                         "AlignmentOfUAVImages/af435f9613008cfd6a5f06479adac5227cae4b39/"
                                                         "exampleOfData/uav.png")
    cats = sets["cats-vehicles"]
    odd = next(f for f in cats.files if "(" in f.path)
    assert "%28" in cats.url(odd) and "(" not in cats.url(odd)


def test_the_manifest_text_reads_back_as_the_same_sets(tmp_path):
    sets = load_manifest()
    (tmp_path / "m.json").write_text(manifest_json(sets.values()))
    assert load_manifest(tmp_path / "m.json") == sets
    with pytest.raises(InputError, match="unknown data set"):
        named_sets(["ilkeston", "nope"])


def test_fetch_from_a_mirror_copies_and_verifies_every_file(tmp_path):
    dataset = fake_set(tmp_path / "mirror", tmp_path / "served")
    got = fetch(dataset, tmp_path / "cache", mirror=tmp_path / "mirror")
    assert (got.status, got.files, got.left_out) == ("fetched", 4, ())
    assert (tmp_path / "cache" / "fake" / "images" / "Drone2_(9) a.jpg").read_bytes() == FAKE["images/Drone2_(9) a.jpg"][0]
    assert fetch(dataset, tmp_path / "cache", mirror=tmp_path / "mirror").status == "present"


def test_a_corrupted_mirror_file_fails_with_its_name_and_leaves_no_partial_set(tmp_path):
    dataset = fake_set(tmp_path / "mirror", tmp_path / "served")
    (tmp_path / "mirror" / "fake" / "labels" / "one.txt").write_bytes(b"0 0.5 0.5 0.1 0.3\n")
    with pytest.raises(InputError, match=r"fake/labels/one.txt: SHA-256 .* not kept"):
        fetch(dataset, tmp_path / "cache", mirror=tmp_path / "mirror")
    assert leftovers(tmp_path / "cache") == []
    (tmp_path / "mirror" / "fake" / "labels" / "one.txt").unlink()
    with pytest.raises(InputError, match="not in the mirror"):
        fetch(dataset, tmp_path / "cache", mirror=tmp_path / "mirror")
    assert leftovers(tmp_path / "cache") == []


def test_a_failed_forced_fetch_keeps_the_old_set(tmp_path):
    dataset = fake_set(tmp_path / "mirror", tmp_path / "served")
    fetch(dataset, tmp_path / "cache", mirror=tmp_path / "mirror")
    (tmp_path / "mirror" / "fake" / "README.md").write_bytes(b"# a longer README than the manifest's\n")
    with pytest.raises(InputError, match="fake/README.md: .* larger than the manifest's"):
        fetch(dataset, tmp_path / "cache", mirror=tmp_path / "mirror", force=True)
    assert leftovers(tmp_path / "cache") == ["fake"]
    assert (tmp_path / "cache" / "fake" / "README.md").read_bytes() == FAKE["README.md"][0]


def test_fetch_over_http_gets_the_source_files_and_leaves_out_the_notes(tmp_path, server):
    served, base_url = server
    dataset = fake_set(tmp_path / "mirror", served)
    got = fetch(dataset, tmp_path / "cache", base_url=base_url, timeout_s=5)
    assert (got.status, got.files, got.left_out) == ("fetched", 3, ("README.md",))
    folder = tmp_path / "cache" / "fake"
    assert sorted(p.relative_to(folder).as_posix() for p in folder.rglob("*") if p.is_file()) == [
        "images/Drone2_(9) a.jpg", "labels/one.txt", "old/meta"]
    assert (folder / "old" / "meta").read_bytes() == FAKE["old/meta"][0]


def test_a_wrong_download_is_deleted_and_named(tmp_path, server):
    served, base_url = server
    dataset = fake_set(tmp_path / "mirror", served)
    (served / REPO / COMMIT / "data" / "labels" / "one.txt").write_bytes(b"0 0.9 0.5 0.1 0.2\n")
    with pytest.raises(InputError, match=r"fake/labels/one.txt: SHA-256 of http://127\.0\.0\.1:\d+/.*not kept"):
        fetch(dataset, tmp_path / "cache", base_url=base_url, timeout_s=5)
    assert leftovers(tmp_path / "cache") == []
    (served / REPO / OLD / "exampleOfData" / "meta").unlink()
    (served / REPO / COMMIT / "data" / "labels" / "one.txt").write_bytes(FAKE["labels/one.txt"][0])
    with pytest.raises(InputError, match=r"fake/old/meta: download failed \(.*HTTP 404.*--from DIR"):
        fetch(dataset, tmp_path / "cache", base_url=base_url, timeout_s=5)
    assert leftovers(tmp_path / "cache") == []


def test_a_mirror_only_set_is_refused_from_the_network(tmp_path):
    columbus = load_manifest()["uas-columbus"]
    with pytest.raises(InputError, match="uas-columbus: cannot be fetched from .*pickle.*--from DIR"):
        fetch(columbus, tmp_path / "cache", base_url="http://127.0.0.1:9/{repo}/{commit}/{path}")
    assert leftovers(tmp_path / "cache") == []


@pytest.mark.skipif(not (MIRROR / "uav-satellite-pairs").is_dir(), reason="no offline mirror of the real sets here")
def test_the_shipped_manifest_verifies_against_the_mirror(tmp_path):
    got = fetch(load_manifest()["uav-satellite-pairs"], tmp_path / "cache", mirror=MIRROR)
    assert (got.status, got.files) == ("fetched", 13)
