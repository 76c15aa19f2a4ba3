"""Regenerate docs/BENCHMARKS.md (and the pictures under docs/img) with one command.

    python benchmarks/run.py docs/BENCHMARKS.md      (or: make benchmark)

The sections live beside this file (`sections.py`): they write the checkout's docs/, so they
are developer code, not part of the installed package; what they measure is `keyregion.bench`.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from sections import SECTIONS, main

if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("target", nargs="?", default=str(Path(__file__).resolve().parents[1] / "docs" / "BENCHMARKS.md"))
    parser.add_argument("--only", action="append", choices=list(SECTIONS), help="regenerate only this section")
    args = parser.parse_args()
    main(args.target, args.only or [])
