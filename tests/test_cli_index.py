"""kr-index through its command line: a map's keypoint index, built once and reused."""

import json

import pytest

from keyregion.errors import InputError

from keyregion.cli.index import main
from keyregion.geo import ReferenceMap
from keyregion.mapindex import MapIndex
from keyregion.matchers import make_matcher


def run(argv, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return exit_info.value.code, out, err


def test_kr_index_writes_an_index_that_loads_for_its_own_map(small_world, tmp_path, capsys):
    out = tmp_path / "map_index.npz"
    code, stdout, err = run([small_world / "map.tif", "-o", out, "-q", "--json"], capsys)
    assert code == 0, err
    summary = json.loads(stdout.strip().splitlines()[-1])
    index = MapIndex.load(out, ReferenceMap.open(small_world / "map.tif"))
    assert summary["keypoints"] == len(index) > 100


def test_a_thinner_index_has_fewer_keypoints(small_world, tmp_path, capsys):
    sizes = []
    for radius in (0, 12):
        out = tmp_path / f"r{radius}.npz"
        code, stdout, err = run([small_world / "map.tif", "-o", out, "--nms-radius-px", radius, "-q", "--json"], capsys)
        assert code == 0, err
        sizes.append(json.loads(stdout.strip().splitlines()[-1])["keypoints"])
    assert sizes[1] < sizes[0]


def test_kr_index_refuses_to_overwrite_and_bad_maps_in_one_line(small_world, tmp_path, capsys):
    out = tmp_path / "i.npz"
    out.write_bytes(b"old")
    code, _, err = run([small_world / "map.tif", "-o", out, "-q"], capsys)
    assert code == 2 and "--overwrite" in err and out.read_bytes() == b"old"
    code, _, err = run([tmp_path / "missing.tif", "-o", tmp_path / "j.npz", "-q"], capsys)
    assert code == 2 and len(err.strip().splitlines()) == 1 and "not found" in err


def test_an_engine_option_builds_the_index_of_that_engine_and_only_it_loads_it(small_world, tmp_path, capsys):
    out, ref_map = tmp_path / "sparse.npz", ReferenceMap.open(small_world / "map.tif")
    code, _, err = run([small_world / "map.tif", "-o", out, "--engine-option", "contrast_threshold=0.04",
                        "--engine-option", "clahe=false", "-q"], capsys)
    assert code == 0, err
    index = MapIndex.load(out, ref_map, make_matcher("sift", contrast_threshold=0.04, clahe=False))
    assert index.meta["matcher"]["config"]["contrast_threshold"] == 0.04
    with pytest.raises(InputError, match="rebuild"):
        MapIndex.load(out, ref_map, make_matcher("sift"))
    code, _, err = run([small_world / "map.tif", "-o", tmp_path / "bad.npz", "--engine-option", "n_octave_layers=many",
                        "-q"], capsys)
    assert code == 2 and len(err.strip().splitlines()) == 1 and "expected a whole number" in err
    assert not (tmp_path / "bad.npz").exists()
