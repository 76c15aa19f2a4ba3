"""kr-eval: tables as Markdown + CSV beside the paper's figures, bad input, the real-data check list.

The tables' own runs (minutes) are benchmarks, not tests: here the pieces run on fabricated inputs.
"""

from __future__ import annotations

import csv
import json
from dataclasses import replace
from pathlib import Path

import pytest

from keyregion.bench import paper, real
from keyregion.bench.runner import Steps
from keyregion.bench.tables import Column, Plot, Table, write_tables
from keyregion.cli.eval import main


def _table() -> Table:
    return Table("table2", "Table 2: probability threshold", "kr-eval paper OUT --only table2",
                 [Column("altitude ft"), Column("P"), Column("mean error m", ".2f"), Column("paper mean error m", ".2f")],
                 [[300, 0.1, 0.384, 2.23], [300, 0.5, float("nan"), 2.23], [200, 0.1, 0.5, 3.36]],
                 notes=["a note"], plot=Plot("P", ("mean error m",), series="altitude ft"))


def test_tables_are_written_as_markdown_csv_and_plot_with_the_papers_column_beside_ours(tmp_path):
    files = write_tables(tmp_path, [_table(), "(`x`: skipped, no data folder.)"], "test machine", "kr-eval paper")
    md = (tmp_path / "tables.md").read_text()
    assert "## Table 2: probability threshold" in md and "Command: `kr-eval paper OUT --only table2`" in md
    assert "Machine: test machine." in md and "(`x`: skipped, no data folder.)" in md
    assert "| altitude ft | P | mean error m | paper mean error m |" in md
    assert "| 300 | 0.1 | 0.38 | 2.23 |" in md and "| 300 | 0.5 | — | 2.23 |" in md  # NaN: no position at all
    assert "![table2](table2.png)" in md
    with open(tmp_path / "table2.csv") as f:
        rows = list(csv.reader(f))
    assert rows[0] == ["altitude ft", "P", "mean error m", "paper mean error m"]
    assert rows[1] == ["300", "0.1", "0.384", "2.23"] and len(rows) == 4
    assert (tmp_path / "table2.png").read_bytes()[:4] == b"\x89PNG"
    assert files == {"table2": [str(tmp_path / "table2.csv"), str(tmp_path / "table2.png")]}


def test_a_table_fits_under_a_section_someone_else_titles():
    lines = _table().markdown("m", heading=False)
    assert not any(line.startswith("## ") for line in lines) and lines[0].startswith("Command:")


def test_table2_has_a_row_per_altitude_and_threshold_with_votes_needed_and_the_paper_figure(tmp_path, monkeypatch):
    asked = []

    def fake_locate(flight, setup, *options, index=None):
        asked.append((flight.name, options))
        p = float(options[1])
        return {"lock_rate": 0.0, "fps": 2.0} if p > 0.8 else {"lock_rate": 1.0, "mean_error_m": p,
                                                                "median_error_m": p / 2, "fps": 2.0}

    monkeypatch.setattr(paper, "locate", fake_locate)
    plan = replace(paper.Plan.make(quick=True), prob_thresholds=(0.1, 0.9))
    table = paper.table2(paper.Setup(plan, tmp_path, tmp_path), Steps(echo=lambda _: None))
    names = [c.name for c in table.columns]
    assert asked[0] == ("fp2_300ft", ("--prob-threshold", "0.1"))
    assert [(r[0], r[1]) for r in table.rows] == [(300, 0.1), (300, 0.9), (200, 0.1), (200, 0.9)]
    row = dict(zip(names, table.rows[0]))
    assert row["votes needed of k = 5"] == 1 and row["paper mean error m"] == 2.23
    assert dict(zip(names, table.rows[2]))["paper mean error m"] == 3.36
    no_lock = dict(zip(names, table.rows[1]))
    assert no_lock["votes needed of k = 5"] == 5 and no_lock["lock rate"] == 0.0
    assert no_lock["mean error m"] != no_lock["mean error m"]  # NaN: written as '—'
    assert "kr-eval paper OUT --quick --seed 0 --only table2" in table.command


def test_quick_plan_is_the_same_protocol_with_fewer_points():
    full, quick = paper.Plan.make(), paper.Plan.make(quick=True)
    assert full.prob_thresholds == (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9) and full.blurs == (0, 3, 5, 7)
    assert set(quick.prob_thresholds) < set(full.prob_thresholds) and quick.blurs == (0, 7)
    assert quick.iou_thresholds == full.iou_thresholds == (0.3, 0.4, 0.5, 0.6, 0.7, 0.8)


def test_quick_flights_fly_the_same_paths_at_half_the_frame_rate_with_the_setups_seeds():
    from keyregion.sim.paper import paper_flights

    full, quick = paper_flights(), paper_flights(quick=True, seed=2)
    assert quick["fp1_300ft"].area_m == full["fp1_300ft"].area_m
    assert quick["fp1_300ft"].fps == full["fp1_300ft"].fps / 2
    assert quick["fp2_300ft"].seed == full["fp2_300ft"].seed + 2000
    assert quick["fp2_200ft"].path == full["fp2_200ft"].path and quick["fp2_200ft"].altitude_m == full["fp2_200ft"].altitude_m


def test_the_real_check_list_skips_a_check_whose_folder_is_missing(tmp_path):
    (tmp_path / "data" / "here").mkdir(parents=True)
    ran = []

    def here(data: Path, work: Path) -> list:
        ran.append((data.name, work.is_dir()))
        return ["## Here", "", "ran", ""]

    checks = [real.Check("here", "here", here), real.Check("gone", "gone", here)]
    parts, status = real.run_checks(tmp_path / "data", tmp_path / "work", ["here", "gone"], Steps(echo=lambda _: None),
                                    checks)
    assert ran == [("here", True)]
    assert status == {"here": "ran", "gone": "skipped: no data folder"}
    assert parts[:4] == ["## Here", "", "ran", ""] and "`gone`: skipped, no data folder" in parts[4]


def test_the_real_checks_are_named_once_each():
    names = [c.name for c in real.CHECKS]
    assert names == ["cats-vehicles", "aerial-cars", "uas-columbus", "ilkeston", "ilkeston-keypoints", "brighton-beach",
                     "brighton-beach-keypoints", "uav-satellite-pairs"]
    assert len(set(names)) == len(names)
    assert {c.folder for c in real.CHECKS if c.name.endswith("-keypoints")} == {"ilkeston", "brighton-beach"}


def test_real_writes_its_page_and_json_summary_with_every_check_skipped(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    with pytest.raises(SystemExit) as done:
        main(["real", str(tmp_path / "out"), "--data", str(tmp_path / "empty"), "-q", "--json"])
    assert done.value.code == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert set(summary["checks"].values()) == {"skipped: no data folder"}
    md = (tmp_path / "out" / "tables.md").read_text()
    assert md.startswith("# kr-eval real") and md.count("skipped, no data folder") == len(real.CHECKS)


@pytest.mark.parametrize("args, says", [
    (["paper", "{out}", "--only", "table1,table9"], "unknown table table9"),
    (["paper", "{exists}"], "already exists"),
    (["real", "{out}", "--data", "{missing}"], "no such data folder"),
    (["real", "{out}", "--data", "{exists}", "--only", "nope"], "unknown check nope"),
])
def test_bad_input_exits_2_with_one_line(tmp_path, capsys, args, says):
    (tmp_path / "exists").mkdir()
    paths = {"out": tmp_path / "out", "exists": tmp_path / "exists", "missing": tmp_path / "missing"}
    with pytest.raises(SystemExit) as done:
        main([a.format(**paths) for a in args] + ["-q"])
    err = capsys.readouterr().err.strip().splitlines()
    assert done.value.code == 2 and len(err) == 1 and says in err[0] and err[0].startswith("kr-eval: error:")
    assert not (tmp_path / "out").exists()


def test_a_locate_run_with_the_same_flight_and_options_is_not_repeated(tmp_path, monkeypatch):
    calls = []
    monkeypatch.setattr(paper, "kr", lambda *args: calls.append(args) or {"lock_rate": 1.0, "fps": 3.0})
    setup = paper.Setup(paper.Plan.make(quick=True), tmp_path, tmp_path)
    first = paper.locate(tmp_path / "fp2_300ft", setup, "--prob-threshold", "0.6")
    again = paper.locate(tmp_path / "fp2_300ft", setup, "--prob-threshold", "0.6")
    other = paper.locate(tmp_path / "fp2_300ft", setup, "--mode", "sift", index=tmp_path / "thin.npz")
    assert first == again == other and len(calls) == 2
    assert calls[1][calls[1].index("--index") + 1] == str(tmp_path / "thin.npz")
