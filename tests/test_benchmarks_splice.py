"""benchmarks/run.py --only: regenerating one section of docs/BENCHMARKS.md leaves the others alone.

The page generator is checkout-only code (benchmarks/sections.py), loaded here from its file."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

SECTIONS_PY = Path(__file__).resolve().parents[1] / "benchmarks" / "sections.py"

OLD = """# Benchmarks

Machine: old.

## Simulator

old simulator table

## Detection

old detection table

## Localization

old localization table
"""


@pytest.fixture(scope="module")
def splice():
    spec = importlib.util.spec_from_file_location("benchmarks_sections", SECTIONS_PY)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.splice


def test_splicing_a_section_replaces_it_in_place_and_keeps_the_others_in_order(splice):
    text = splice(OLD, ["## Detection", "", "new detection table", "| a | b |", ""])
    assert text == OLD.replace("old detection table", "new detection table\n| a | b |")
    assert [line for line in text.splitlines() if line.startswith("#")] == [
        "# Benchmarks", "## Simulator", "## Detection", "## Localization"]


def test_splicing_a_new_section_appends_it(splice):
    text = splice(OLD, ["## MAVLink", "", "new table", ""])
    assert text == OLD + "## MAVLink\n\nnew table\n\n"


def test_splicing_several_sections_replaces_the_known_and_appends_the_new(splice):
    text = splice(OLD, ["## Localization", "", "new localization", "", "## Re-identification", "", "new reid", "",
                        "## Simulator", "", "new simulator", ""])
    headings = [line for line in text.splitlines() if line.startswith("## ")]
    assert headings == ["## Simulator", "## Detection", "## Localization", "## Re-identification"]
    assert "old simulator" not in text and "old localization" not in text and "old detection table" in text
    assert text.index("new simulator") < text.index("old detection") < text.index("new localization") \
        < text.index("new reid")
    assert text.startswith("# Benchmarks\n\nMachine: old.\n\n## Simulator\n\nnew simulator\n")


def test_splicing_nothing_changes_nothing(splice):
    assert splice(OLD, []) == OLD
