"""`kr-eval`: every claim reproducible by one command. `kr-eval paper OUT` regenerates the
synthetic setup and the paper's Tables 1–3; `kr-eval real OUT` runs the real-data checks.
Both write OUT/tables.md (ready for docs/BENCHMARKS.md: each table with its command and the
machine), one CSV and one PNG plot per table, and OUT/work (the data the tables came from)."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import click

from keyregion.bench.paper import TABLES, Plan, prepare
from keyregion.bench.real import CHECKS, default_data, run_checks
from keyregion.bench.runner import Steps, machine, pick
from keyregion.bench.tables import Table, write_tables
from keyregion.errors import InputError
from keyregion.fileio import atomic_folder

from ._common import entry_point, json_option, overwrite_option, report

# every kr- command takes -q; kr-eval draws no bars, and its step lines stay (a long run must show where it is)
quiet_option = click.option("--quiet", "-q", "_quiet", is_flag=True, help="Accepted for symmetry: kr-eval draws no bars.")


@click.group(help=__doc__)
def eval_group() -> None:
    pass


def _write(out: Path, overwrite: bool, as_json: bool, heading: str,
           make: Callable[[Path, Steps], tuple[list, dict]]) -> None:
    """Build OUT atomically (a failed run leaves no half-written folder) and report what it holds."""
    steps = Steps()
    with atomic_folder(out, overwrite) as tmp:
        parts, extra = make(tmp / "work", steps)
        files = write_tables(tmp, parts, machine(), heading)
    tables = [p for p in parts if isinstance(p, Table)]
    summary = {"output": str(out), "markdown": str(out / "tables.md"), "machine": machine(),
               "seconds": steps.total, "step_seconds": steps.seconds, **extra,
               "tables": {t.key: {"rows": len(t.rows), "files": [str(out / Path(f).name) for f in files[t.key]]}
                          for t in tables}}
    report(summary, as_json, [f"{len(tables)} tables in {steps.total:.0f} s → {out / 'tables.md'}"])


@eval_group.command()
@click.argument("out", type=click.Path(path_type=Path))
@click.option("--quick", is_flag=True, help="Half the frames, fewer thresholds, blur 0 and 7 only (minutes, not hours).")
@click.option("--seed", type=click.IntRange(min=0), default=0, show_default=True, help="World and flight seed of the synthetic setup.")
@click.option("--only", help=f"Comma-separated tables to make: {','.join(TABLES)} [default: all].")
@overwrite_option
@quiet_option
@json_option
def paper(out, quick, seed, only, overwrite, _quiet, as_json) -> None:
    """The paper's Tables 1–3 on a freshly simulated setup, beside the paper's figures."""
    names = pick(only, list(TABLES), "table")
    plan = Plan.make(quick=quick, seed=seed)

    def make(work: Path, steps: Steps) -> tuple[list, dict]:
        setup = prepare(work, plan, steps)
        return [TABLES[name](setup, steps) for name in names], {"quick": quick, "seed": seed}

    _write(out, overwrite, as_json, f"kr-eval paper{' --quick' if quick else ''} (seed {seed})", make)


@eval_group.command()
@click.argument("out", type=click.Path(path_type=Path))
@click.option("--data", type=click.Path(path_type=Path),
              help="The real data sets' root [default: the kr-data cache, `kr-data path`; kr-data fetch NAME fills it].")
@click.option("--only", help=f"Comma-separated checks: {','.join(c.name for c in CHECKS)} [default: all].")
@overwrite_option
@quiet_option
@json_option
def real(out, data, only, overwrite, _quiet, as_json) -> None:
    """The real-data checks; a check whose data folder is missing is skipped with a line saying so."""
    names = pick(only, [c.name for c in CHECKS], "check")
    data = data or default_data()
    if not data.is_dir():
        raise InputError(f"{data}: no such data folder; get the data with kr-data fetch NAME (kr-data list "
                         "names them), or pass --data DIR")

    def make(work: Path, steps: Steps) -> tuple[list, dict]:
        parts, status = run_checks(data, work, names, steps)
        return parts, {"data": str(data), "checks": status}

    _write(out, overwrite, as_json, "kr-eval real", make)


main = entry_point(eval_group, "kr-eval")

if __name__ == "__main__":
    main()
