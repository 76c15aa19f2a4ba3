"""Regenerate docs/BENCHMARKS.md (and the pictures under docs/img) with one command.

    python benchmarks/run.py docs/BENCHMARKS.md      (or: make benchmark)

The sections live in the installed package (`keyregion.bench.docs`), beside what `kr-eval` runs.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from keyregion.bench.docs import SECTIONS, main
from keyregion.bench.runner import splice as _splice  # noqa: F401  (tests/test_benchmarks_splice.py)

if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("target", nargs="?", default=str(Path(__file__).resolve().parents[1] / "docs" / "BENCHMARKS.md"))
    parser.add_argument("--only", action="append", choices=list(SECTIONS), help="regenerate only this section")
    args = parser.parse_args()
    main(args.target, args.only or [])
