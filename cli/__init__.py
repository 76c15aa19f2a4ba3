"""Thin click commands over the library (installed as `keyregion.cli`).

The console scripts start here (pyproject's [project.scripts]), not in the commands' modules:
importing a command pulls in torch, OpenCV and SAHI, seconds of work during which Ctrl-C must
already end the command with one line and exit status 130, not a traceback. So this module
imports nothing heavy, installs the signal handling, and only then imports the command.
"""

from __future__ import annotations

import importlib
import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager

from keyregion.interrupts import Interrupted, raised_as_exceptions


@contextmanager
def ending_on_signals(prog: str) -> Iterator[None]:
    """SIGINT, SIGTERM and SIGHUP end the block with one line on stderr and exit status 128 + the
    signal (130, 143, 129), after the block's own clean-up (`finally`, output transactions)."""
    with raised_as_exceptions(prog):
        try:
            yield
        except Interrupted as exc:
            after_bar = "\n" if sys.stderr.isatty() else ""  # a terminal's progress bar (and ^C) has no newline
            print(f"{after_bar}{prog}: {exc}", file=sys.stderr, flush=True)
            raise SystemExit(exc.exit_code) from None


def _console_script(module: str, prog: str) -> Callable[[], None]:
    def main() -> None:
        with ending_on_signals(prog):
            command = importlib.import_module(f"{__name__}.{module}").main
            command()

    main.__doc__ = f"`{prog}`: signal handling first, then the command's imports (keyregion.cli.{module})."
    return main


kr_sim = _console_script("sim", "kr-sim")
kr_detect = _console_script("detect", "kr-detect")
kr_map = _console_script("map", "kr-map")
kr_locate = _console_script("locate", "kr-locate")
kr_dict = _console_script("dict", "kr-dict")
kr_index = _console_script("index", "kr-index")
kr_eval = _console_script("eval", "kr-eval")
kr_import = _console_script("import_", "kr-import")
kr_data = _console_script("data", "kr-data")
