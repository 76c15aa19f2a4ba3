"""Print the error table of one or more kr-locate tracks scored with --truth.

    python examples/error_table.py demo/track_300ft.csv demo/track_200ft.csv
"""

from __future__ import annotations

import sys
from pathlib import Path

from keyregion.tracks import read_track_csv, track_summary

PAPER = {"300ft": "2.23 m", "200ft": "3.36 m"}  # key-region navigation paper, Table 2


def main(paths: list[str]) -> None:
    print("| track | frames | lock rate | mean error | median | RMSE | max | paper |")
    print("|---|---|---|---|---|---|---|---|")
    for path in paths:
        s = track_summary(read_track_csv(path))
        if "mean_error_m" not in s:
            sys.exit(f"{path}: no errors in this track; run kr-locate with --truth")
        paper = next((v for k, v in PAPER.items() if k in Path(path).stem), "")
        print(f"| {Path(path).stem} | {s['frames']} | {s['lock_rate']:.3f} | {s['mean_error_m']:.2f} m | "
              f"{s['median_error_m']:.2f} m | {s['rmse_m']:.2f} m | {s['max_error_m']:.2f} m | {paper} |")


if __name__ == "__main__":
    main(sys.argv[1:])
