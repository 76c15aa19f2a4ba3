"""What every command shares: one-line errors with the right exit code, and `--json` output."""

from __future__ import annotations

import json
import os
import sys
import traceback
from collections.abc import Callable, Sequence

import click

from keyregion.errors import InputError

json_option = click.option("--json", "as_json", is_flag=True, help="Print one JSON summary object on stdout (last line).")
overwrite_option = click.option("--overwrite", is_flag=True, help="Replace OUT if it exists (atomically, only on success).")
quiet_option = click.option("--quiet", "-q", is_flag=True, help="No progress bars.")


def entry_point(command: click.Command, prog: str) -> Callable[[Sequence[str] | None], None]:
    """Wrap a click command: exit 0 ok, 2 bad input (one line, no traceback), 1 failure."""

    def main(argv: Sequence[str] | None = None) -> None:
        try:
            code = command.main(args=list(argv) if argv is not None else None, prog_name=prog, standalone_mode=False)
        except click.exceptions.Abort:
            click.echo(f"{prog}: aborted", err=True)
            sys.exit(1)
        except click.ClickException as exc:
            click.echo(f"{prog}: error: {exc.format_message()} (see {prog} --help)", err=True)
            sys.exit(exc.exit_code)
        except InputError as exc:
            click.echo(f"{prog}: error: {exc}", err=True)
            sys.exit(2)
        except KeyboardInterrupt:
            click.echo(f"{prog}: interrupted", err=True)
            sys.exit(130)
        except Exception as exc:  # a failure of ours, not of the input: say so, keep it to one line
            if os.environ.get("KEYREGION_DEBUG"):
                traceback.print_exc()
            click.echo(f"{prog}: failed: {type(exc).__name__}: {exc} (set KEYREGION_DEBUG=1 for a traceback)", err=True)
            sys.exit(1)
        sys.exit(code if isinstance(code, int) else 0)

    return main


def report(summary: dict, as_json: bool, lines: Sequence[str] = ()) -> None:
    """Human lines to stderr; with --json, the summary as the last line of stdout."""
    for line in lines:
        click.echo(line, err=True)
    for warning in summary.get("warnings", []):
        click.echo(f"warning: {warning}", err=True)
    if as_json:
        click.echo(json.dumps(summary, sort_keys=True))
