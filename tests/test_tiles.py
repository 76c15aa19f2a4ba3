"""Tile folders (keyregion/tiles.py): splitting by ground cell, the manifest, merging a flight into
tiles, guarded reading, and kr-locate on tiles giving the untiled dictionary's fixes."""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from keyregion.cli.dict import main as kr_dict
from keyregion.cli.locate import main as kr_locate
from keyregion.detection.sources import FileDetections
from keyregion.dictionary import IdentityDictionary, merge
from keyregion.errors import InputError
from keyregion.flight import Flight
from keyregion.localization import LocateConfig, build_localizer, locate_flight
from keyregion.localization.identities import RegionIndex
from keyregion.tiles import MANIFEST, TiledDictionary, cells_within, load_dictionary, merge_into_tiles, write_tiles
from tests.conftest import DETECTIONS
from tests.test_cli_map_locate import locate_args, one_line, run, summary_of
from tests.test_dictionary import make_dictionary, second_flight

CARS = ((0, 0), (6, 0), (9.8, 0), (18, 0), (24, 0), (3, -12))   # local metres: 10 m cells e0_n0, e1_n0, e2_n0, e0_n-2


def saved(dictionary: IdentityDictionary, path: Path) -> IdentityDictionary:
    """As a file holds it (centres to 8 decimals): what a tile folder is made of."""
    dictionary.save(path)
    return IdentityDictionary.load(path)


@pytest.fixture
def plain(tmp_path) -> IdentityDictionary:
    return saved(make_dictionary(CARS), tmp_path / "a.json")


@pytest.fixture
def folder(plain, tmp_path) -> Path:
    write_tiles(plain, tmp_path / "tiles", cell_m=10.0)
    return tmp_path / "tiles"


def test_cells_within_a_radius_are_those_whose_square_comes_that_close():
    assert cells_within(np.array([[5.0, 5.0]]), 4.0, 10.0) == {(0, 0)}
    assert cells_within(np.array([[9.0, 5.0]]), 1.5, 10.0) == {(0, 0), (1, 0)}
    assert cells_within(np.array([[9.0, 9.0]]), 1.2, 10.0) == {(0, 0), (1, 0), (0, 1)}   # the corner is 1.41 m away
    assert (1, 1) in cells_within(np.array([[9.0, 9.0]]), 1.5, 10.0)


def test_each_identity_goes_to_the_tile_of_its_centre_and_the_encoder_is_kept_once(plain, folder):
    manifest = json.loads((folder / MANIFEST).read_text())
    assert [t["id"] for t in manifest["tiles"]] == ["e0_n-2", "e0_n0", "e1_n0", "e2_n0"]
    assert [t["identities"] for t in manifest["tiles"]] == [1, 3, 1, 1]
    assert manifest["tiles"][1]["bounds_en"] == [0.0, 0.0, 10.0, 10.0]
    assert manifest["encoder"] == plain.encoder and manifest["identities"] == 6 and manifest["next_id"] == 6
    for t in manifest["tiles"]:
        data = (folder / t["file"]).read_bytes()
        assert hashlib.sha256(data).hexdigest() == t["sha256"] and len(data) == t["bytes"]
        assert "encoder" not in json.loads(data)
    whole = TiledDictionary.load(folder).whole()
    assert whole.to_json()["identities"] == plain.to_json()["identities"]


def test_a_region_holds_the_tiles_near_a_point_in_id_order_and_the_cache_keeps_only_a_few(folder):
    tiled = TiledDictionary.load(folder, cache_tiles=1)
    assert tiled.ids_near((1.0, 1.0), 0.5) == ["e0_n0"]
    assert tiled.reads == 0   # the manifest alone until a tile is asked for
    region = tiled.region(tiled.ids_near((9.0, 1.0), 2.0))
    assert [i.id for i in region.identities] == [0, 1, 2, 3]
    assert sorted(tiled.loaded) == ["e0_n0", "e1_n0"]
    tiled.region(["e2_n0"])
    assert tiled.loaded == ["e2_n0"] and tiled.reads == 3   # the least recently used went


def test_the_region_index_is_rebuilt_only_when_the_tiles_around_the_prior_change(folder):
    tiled = TiledDictionary.load(folder, cache_tiles=0)
    regions = RegionIndex(tiled)
    index = regions.around((2.0, 1.0), 3.0)
    assert regions.tile_ids == ["e0_n0"] and list(index.ids) == [0, 1, 2] and tiled.loaded == ["e0_n0"]
    assert regions.around((3.0, 2.0), 3.0) is index and regions.rebuilds == 1   # the same tile: the same index
    index = regions.around((15.0, 1.0), 3.0)
    assert list(index.ids) == [3] and tiled.loaded == ["e1_n0"] and regions.rebuilds == 2   # the old tile let go
    assert list(regions.around(None, None).ids) == [0, 1, 2, 3, 4, 5] and len(tiled.loaded) == 4   # no prior: all
    empty = regions.around((100.0, 100.0), 3.0)
    assert empty.n_identities == 0 and empty.match(np.ones((1, 16), np.float32), np.array([], int)) == []


def test_merging_a_flight_into_tiles_joins_a_car_seen_across_a_tile_edge_as_a_whole_merge_does(plain, folder, tmp_path):
    b = saved(second_flight([(10.3, 0.2), (40, 0), (24.5, 0)]), tmp_path / "b.json")   # cars 2 and 4 again, one new
    before = {p.name: p.read_bytes() for p in (folder / "tiles").iterdir()}
    new, _, touched = merge_into_tiles(TiledDictionary.load(folder), b, tmp_path / "merged", 1.5)
    assert touched == ["e0_n0", "e1_n0", "e2_n0"]   # within 1.5 m of b's cars; e0_n-2 is not
    assert (tmp_path / "merged" / "tiles" / "e0_n-2.json").read_bytes() == before["e0_n-2.json"]
    whole = TiledDictionary.load(tmp_path / "merged").whole()
    assert whole.to_json()["identities"] == merge(plain, b).to_json()["identities"]   # one car, one identity
    assert [len(i.detections) for i in whole.identities] == [3, 3, 4, 3, 4, 3, 1]
    assert new.next_id == 7 and len(whole.sources) == 2 and "e4_n0" in new.tiles


def test_a_tile_folder_is_written_whole_or_not_at_all(plain, folder, tmp_path, monkeypatch):
    before = sorted((p.relative_to(folder), p.read_bytes()) for p in folder.rglob("*") if p.is_file())
    with pytest.raises(InputError, match="already exists"):
        write_tiles(plain, folder, 10.0)
    calls = []

    def fail_on_the_third(self, *args, **kwargs):
        calls.append(1)
        if len(calls) == 3:
            raise OSError("disk full")
        return original(self, *args, **kwargs)
    original = IdentityDictionary.to_json   # once a tile
    monkeypatch.setattr(IdentityDictionary, "to_json", fail_on_the_third)
    with pytest.raises(OSError, match="disk full"):
        write_tiles(plain, folder, 5.0, overwrite=True)
    assert sorted((p.relative_to(folder), p.read_bytes()) for p in folder.rglob("*") if p.is_file()) == before
    assert [p.name for p in folder.parent.iterdir() if p.name.startswith(".")] == []


def test_version_3_tiles_hold_only_codes_and_the_manifest_the_one_codebook(plain, folder):
    manifest = json.loads((folder / MANIFEST).read_text())
    assert manifest["dictionary_version"] == 3 and manifest["codebook"]["shape"][0] == 4   # 16 numbers: 4 slices
    for t in manifest["tiles"]:
        doc = json.loads((folder / t["file"]).read_text())
        assert doc["version"] == 3 and sorted(doc["descriptors"]) == ["codes", "quantizer"]
    views, _ = TiledDictionary.load(folder).whole().descriptors()
    cosines = np.sum(views * plain.descriptors()[0], axis=1)
    assert cosines.min() > 0.99   # 18 views, as many centroids a slice: all but float16 exact


def test_version_2_tiles_are_written_on_request_and_stay_version_2_through_a_merge(plain, tmp_path):
    tiled = write_tiles(plain, tmp_path / "v2", cell_m=10.0, version=2)
    assert tiled.codebook is None and "codebook" not in json.loads((tmp_path / "v2" / MANIFEST).read_text())
    b = saved(second_flight([(10.3, 0.2), (40, 0)]), tmp_path / "b.json")
    new, _, _ = merge_into_tiles(TiledDictionary.load(tmp_path / "v2"), b, tmp_path / "m2")
    whole = TiledDictionary.load(tmp_path / "m2").whole()
    assert new.dictionary_version == 2 and whole.file_version == 2
    assert np.array_equal(whole.descriptors()[0], merge(plain, b).descriptors()[0])   # float16 as saved: exact


@pytest.fixture
def lossy(monkeypatch):
    """Two centroids a slice: codes that lose, so that re-encoding a decoded view could move them."""
    monkeypatch.setattr("keyregion.pq.CENTROIDS", 2)


def test_tiling_a_version_3_file_keeps_its_codebook_and_codes(plain, tmp_path, lossy):
    plain.save(tmp_path / "v3.json", version=3)
    v3 = IdentityDictionary.load(tmp_path / "v3.json")
    write_tiles(v3, tmp_path / "t", cell_m=10.0)
    assert json.loads((tmp_path / "t" / MANIFEST).read_text())["codebook"] == \
        json.loads((tmp_path / "v3.json").read_text())["descriptors"]["codebook"]
    whole = TiledDictionary.load(tmp_path / "t").whole()
    assert np.array_equal(whole.descriptors()[0], v3.descriptors()[0])
    assert not np.allclose(v3.descriptors()[0], plain.descriptors()[0], atol=1e-2)   # lossy indeed
    whole.save(tmp_path / "back.json", version=3)   # and back to one file: the same codes again
    assert (tmp_path / "back.json").read_text().split('"descriptors":')[1] == \
        (tmp_path / "v3.json").read_text().split('"descriptors":')[1]


def test_a_merge_into_version_3_tiles_keeps_the_codes_of_the_views_it_rewrites(plain, tmp_path, lossy):
    tiled = write_tiles(plain, tmp_path / "t", cell_m=10.0)
    before = tiled.whole()
    b = saved(second_flight([(10.3, 0.2), (40, 0)]), tmp_path / "b.json")
    new, _, touched = merge_into_tiles(TiledDictionary.load(tmp_path / "t"), b, tmp_path / "m")
    assert "e0_n0" in touched and new.codebook == tiled.codebook
    after = {(d.flight, d.frame, i.id): d.descriptor for i in new.whole().identities for d in i.detections}
    for identity in before.identities:   # the first flight's views decode as before: no drift
        for d in identity.detections:
            assert np.array_equal(after[0, d.frame, identity.id], d.descriptor)
    pq = new.quantizer   # the new flight's views: encoded with the folder's codebook
    joined = next(i for i in new.whole().identities if any(d.flight == 1 for d in i.detections) and i.id == 2)
    fresh = next(d.descriptor for d in joined.detections if d.flight == 1)
    original = next(d.descriptor for d in b.identities[0].detections)
    assert np.array_equal(fresh, pq.decode(pq.encode(original[None]))[0])


def corrupt_tile(folder: Path) -> None:
    tile = folder / "tiles" / "e1_n0.json"
    tile.write_text(tile.read_text().replace('"score":', '"score": ', 1))


def rewrite_tile(folder: Path, change) -> None:
    """Edit tile e0_n0 and record its new hash and size, as a careless tool would."""
    tile = folder / "tiles" / "e0_n0.json"
    doc = json.loads(tile.read_text())
    change(doc)
    data = json.dumps(doc).encode()
    tile.write_bytes(data)
    edit_manifest(folder, lambda d: d["tiles"][1].update(sha256=hashlib.sha256(data).hexdigest(), bytes=len(data)))


def edit_manifest(folder: Path, change) -> None:
    doc = json.loads((folder / MANIFEST).read_text())
    change(doc)
    (folder / MANIFEST).write_text(json.dumps(doc))


@pytest.mark.parametrize("damage, problem", [
    (lambda f: (f / "tiles" / "e1_n0.json").unlink(), "e1_n0.json: missing, but manifest.json lists it"),
    (corrupt_tile, "e1_n0.json: not the file manifest.json lists"),
    (lambda f: (f / MANIFEST).unlink(), "a folder without manifest.json"),
    (lambda f: (f / MANIFEST).write_text('{"format": "keyregion-tiled'), "manifest.json"),
    (lambda f: edit_manifest(f, lambda d: d["tiles"][0].update(identities=5)), "identities: 6, but the tiles hold 10"),
    (lambda f: edit_manifest(f, lambda d: d["tiles"][0].update(cell=[7, 7])), "tiles[0].id: 'e0_n-2', but cell"),
    (lambda f: edit_manifest(f, lambda d: d["encoder"].pop("layers")), "encoder: missing key 'layers'"),
    (lambda f: rewrite_tile(f, lambda d: d.update(encoder={})), "e0_n0.json: has an encoder of its own"),
    (lambda f: rewrite_tile(f, lambda d: d["descriptors"].update(codebook={})), "e0_n0.json: has a codebook of its own"),
    (lambda f: edit_manifest(f, lambda d: d.pop("codebook")), "manifest.json: missing key 'codebook'"),
    (lambda f: edit_manifest(f, lambda d: d["codebook"].update(shape=[3, 18, 4])), "codebook.shape: [3, 18, 4]"),
    (lambda f: edit_manifest(f, lambda d: d.update(dictionary_version=2, codebook=None) or d.pop("codebook")),
     "e0_n-2.json: version 3, but manifest.json says its tiles are version 2"),
    (lambda f: rewrite_tile(f, lambda d: d["identities"][0]["center"].update(lat=40.0)),
     "e0_n0.json: identities[0].center:"),   # the dictionary's own check: a centre off its quad
    (lambda f: edit_manifest(f, lambda d: (d["tiles"][1].update(identities=2), d.update(identities=5))),
     "e0_n0.json: holds other identities or detections than manifest.json counts"),
])
def test_a_missing_or_damaged_tile_or_manifest_is_one_line_and_exit_2(folder, damage, problem, capsys):
    damage(folder)
    for command in ("validate", "info"):
        with pytest.raises(SystemExit) as exit_info:
            kr_dict([command, str(folder)])
        assert exit_info.value.code == 2
        line = one_line(capsys.readouterr().err)
        assert line.startswith("kr-dict: error: ") and problem in line


def test_kr_dict_tiles_a_dictionary_and_reads_the_folder_back(plain, tmp_path, capsys):
    source = tmp_path / "a.json"
    for argv in (["tile", source, "-o", tmp_path / "t", "--cell-m", "10", "--json"],
                 ["info", tmp_path / "t", "--json"], ["validate", tmp_path / "t", "--json"]):
        with pytest.raises(SystemExit) as exit_info:
            kr_dict([str(a) for a in argv])
        assert exit_info.value.code == 0
        summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
        assert summary["identities"] == 6 and summary["tiles"] == 4
    assert summary["valid"] is True and TiledDictionary.load(tmp_path / "t").dictionary_version == 3
    with pytest.raises(SystemExit) as exit_info:
        kr_dict(["tile", str(source), "-o", str(tmp_path / "t2"), "--cell-m", "10", "--format-version", "2", "--json"])
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert exit_info.value.code == 0 and summary["version"] == 2 and summary["bytes_per_identity"] > 0
    b = tmp_path / "b.json"
    second_flight([(10.3, 0.2), (40, 0)]).save(b)
    with pytest.raises(SystemExit) as exit_info:
        kr_dict(["merge", str(tmp_path / "t"), str(b), "-o", str(tmp_path / "t"), "--overwrite", "--json"])
    assert exit_info.value.code == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert (summary["joined"], summary["identities"], summary["retiled"], summary["tiles"]) == (1, 7, 2, 5)
    assert isinstance(load_dictionary(tmp_path / "t"), TiledDictionary)


# -- kr-locate on tiles ------------------------------------------------------------------------


@pytest.fixture(scope="module")
def pipeline_tiles(mapped, tmp_path_factory) -> Path:
    """The session's mapped dictionary in 12 m tiles (the lot spans ~60 m: a few dozen tiles)."""
    out = tmp_path_factory.mktemp("tiles") / "mapped_tiles"
    write_tiles(IdentityDictionary.load(mapped[1]), out, cell_m=12.0)
    return out


def located(dictionary, flight_folder: Path, config: LocateConfig = LocateConfig(), watch=None) -> list:
    flight = Flight.open(flight_folder)
    localizer = build_localizer("key-region", flight.camera, dictionary=dictionary, config=config)
    cars = FileDetections(flight_folder / DETECTIONS, flight.frame_names)
    results = []
    for result in locate_flight(flight, localizer, cars, progress=False):
        results.append(result)
        if watch is not None:
            watch(localizer)
    return results


def test_tiles_give_the_untiled_dictionarys_fixes_cold_start_included(mapped, pipeline_tiles, locate_flight_folder):
    config = LocateConfig(search_margin_m=5.0)   # a tight search: a region of some of the lot's tiles
    plain = located(IdentityDictionary.load(mapped[1]), locate_flight_folder, config)
    tiled = TiledDictionary.load(pipeline_tiles, cache_tiles=0)
    held: list[int] = []
    tiles = located(tiled, locate_flight_folder, config, watch=lambda _: held.append(len(tiled.loaded)))
    assert [repr(r.fix) for r in tiles] == [repr(r.fix) for r in plain]
    assert [repr(r.point) for r in tiles] == [repr(r.point) for r in plain]
    assert sum(r.point.status == "lock" for r in plain) >= 4 and held[0] == len(tiled.tiles)   # cold: every tile


def test_kr_locate_takes_a_tile_folder_for_its_dictionary(mapped, pipeline_tiles, locate_flight_folder, tmp_path):
    tracks = []
    for k, dictionary in enumerate((mapped[1], pipeline_tiles)):
        code, out, err = run(kr_locate, locate_args(locate_flight_folder, dictionary, tmp_path / f"t{k}.csv", "--json"))
        assert code == 0, err
        tracks.append((tmp_path / f"t{k}.csv").read_text())
    assert tracks[0] == tracks[1] and summary_of(out)["locked_frames"] > 0


def test_kr_locate_with_a_damaged_tile_folder_is_one_line_and_exit_2(pipeline_tiles, locate_flight_folder, tmp_path):
    damaged = tmp_path / "damaged"
    shutil.copytree(pipeline_tiles, damaged)
    next((damaged / "tiles").iterdir()).write_text("{}")
    code, _, err = run(kr_locate, locate_args(locate_flight_folder, damaged, tmp_path / "t.csv"))
    assert code == 2 and "not the file manifest.json lists" in one_line(err)
