"""A benchmark table as a record, written three ways: Markdown (ready for docs/BENCHMARKS.md),
CSV (for anyone's own plots) and a PNG plot. The paper's own figures sit in columns beside
ours, so every comparison is made in the table, not in a reader's head."""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass, field
from pathlib import Path

from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from ..fileio import atomic_path


@dataclass(frozen=True)
class Column:
    """A column's name and how its numbers are written (a format spec such as '.2f')."""

    name: str
    fmt: str = ""


@dataclass(frozen=True)
class Plot:
    """`ys` against `x`, one line per value of `series` (if any) and per y column."""

    x: str
    ys: tuple[str, ...]
    series: str | None = None
    ylabel: str = ""


@dataclass
class Table:
    """One table: the heading it has in BENCHMARKS.md, the command that made it, its rows."""

    key: str  # file stem: OUT/<key>.csv, OUT/<key>.png
    title: str
    command: str
    columns: list[Column]
    rows: list[list] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    plot: Plot | None = None

    def cell(self, value, column: Column) -> str:
        if value is None or (isinstance(value, float) and math.isnan(value)):
            return "—"
        return format(value, column.fmt) if column.fmt and isinstance(value, (int, float)) else str(value)

    def markdown(self, machine: str, image: str | None = None, heading: bool = True) -> list[str]:
        """The table as page lines; without `heading` it fits under a section someone else titles."""
        lines = [f"## {self.title}", ""] if heading else []
        lines += [f"Command: `{self.command}`. Machine: {machine}.", "",
                  "| " + " | ".join(c.name for c in self.columns) + " |", "|" + "---|" * len(self.columns)]
        lines += ["| " + " | ".join(self.cell(v, c) for v, c in zip(row, self.columns)) + " |" for row in self.rows]
        lines += [line for note in self.notes for line in ("", note)]
        if image:
            lines += ["", f"![{self.key}]({image})"]
        return lines + [""]

    def write_csv(self, path: Path) -> Path:
        with atomic_path(path) as tmp, open(tmp, "w", newline="") as f:
            writer = csv.writer(f)
            writer.writerow([c.name for c in self.columns])
            writer.writerows([["" if v is None else v for v in row] for row in self.rows])
        return path

    def write_plot(self, path: Path) -> Path | None:
        if self.plot is None or not self.rows:
            return None
        names = [c.name for c in self.columns]
        x, series = names.index(self.plot.x), names.index(self.plot.series) if self.plot.series else None
        fig = Figure(figsize=(8.0, 4.0), dpi=110)
        ax = fig.add_subplot()
        groups = list(dict.fromkeys(row[series] for row in self.rows)) if series is not None else [None]
        for group in groups:
            rows = [r for r in self.rows if series is None or r[series] == group]
            for y_name in self.plot.ys:
                y = names.index(y_name)
                label = " · ".join(str(s) for s in (group, y_name if len(self.plot.ys) > 1 else None) if s)
                ax.plot([r[x] for r in rows], [math.nan if r[y] is None else r[y] for r in rows], "o-",
                        label=label or y_name)
        ax.set_xlabel(self.plot.x)
        ax.set_ylabel(self.plot.ylabel or self.plot.ys[0])
        ax.set_title(self.title, fontsize=9)
        ax.set_ylim(bottom=0.0)  # errors and rates read against zero, not against the best row
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))  # never over a point
        fig.tight_layout()
        with atomic_path(path) as tmp:
            FigureCanvasAgg(fig).print_png(str(tmp))
        return path


def write_tables(out: Path, parts: list[Table | str], machine: str, heading: str) -> dict[str, list[str]]:
    """OUT/tables.md with every part (a Table, or a Markdown line), and per table OUT/<key>.csv and
    OUT/<key>.png; returns each table's files."""
    files: dict[str, list[str]] = {}
    body = [f"# {heading}", "", f"Machine: {machine}.", ""]
    for part in parts:
        if isinstance(part, str):
            body.append(part)
            continue
        made = [part.write_csv(out / f"{part.key}.csv"), part.write_plot(out / f"{part.key}.png")]
        body += part.markdown(machine, f"{part.key}.png" if made[1] else None)
        files[part.key] = [str(p) for p in made if p]
    (out / "tables.md").write_text("\n".join(body) + "\n")
    return files
