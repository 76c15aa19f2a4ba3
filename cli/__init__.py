"""Thin click commands over the library (installed as `keyregion.cli`).

The console scripts start here (pyproject's [project.scripts]), not in the commands' modules:
importing a command pulls in torch, OpenCV and SAHI, seconds of work during which Ctrl-C must
already end the command with one line and exit status 130, not a traceback. So this module
imports nothing heavy, installs the signal handling, and only then imports the command.
`python -m keyregion.cli.<command>` imports this package first too, before the command's
module: then the signals end the process at once, with the same line and status.
"""

from __future__ import annotations

import importlib
import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

from keyregion.interrupts import STDERR, Interrupted, exit_on_signals, raised_as_exceptions


@contextmanager
def ending_on_signals(prog: str) -> Iterator[None]:
    """SIGINT, SIGTERM and SIGHUP end the block with one line on stderr and exit status 128 + the
    signal (130, 143, 129), after the block's own clean-up (`finally`, output transactions)."""
    with raised_as_exceptions(prog):
        try:
            yield
        except Interrupted as exc:
            after_bar = "\n" if sys.stderr.isatty() else ""  # a terminal's progress bar (and ^C) has no newline
            with STDERR:   # not while a frame decoder has stderr redirected
                print(f"{after_bar}{prog}: {exc}", file=sys.stderr, flush=True)
            raise SystemExit(exc.exit_code) from None


def _prog(module: str) -> str:
    """The command a module of this package is: import_ → kr-import."""
    return f"kr-{module.rstrip('_')}"


def _console_script(module: str) -> Callable[[], None]:
    prog = _prog(module)

    def main() -> None:
        with ending_on_signals(prog):
            command = importlib.import_module(f"{__name__}.{module}").main
            command()

    main.__doc__ = f"`{prog}`: signal handling first, then the command's imports (keyregion.cli.{module})."
    return main


kr_sim = _console_script("sim")
kr_detect = _console_script("detect")
kr_map = _console_script("map")
kr_locate = _console_script("locate")
kr_dict = _console_script("dict")
kr_index = _console_script("index")
kr_eval = _console_script("eval")
kr_import = _console_script("import_")
kr_data = _console_script("data")
kr_mosaic = _console_script("mosaic")


def _run_as_main() -> str | None:
    """X while `python -m keyregion.cli.X` imports this package on its way to module X: Python
    sets sys.argv[0] to "-m" only while it locates the module it is asked to run."""
    if sys.argv[:1] != ["-m"]:
        return None
    for i, arg in enumerate(sys.orig_argv[1:], start=1):
        if arg.startswith("-m"):
            target = arg[2:] or next(iter(sys.orig_argv[i + 1:]), "")
            module = target.removeprefix(f"{__name__}.")
            command = module != target and not module.startswith("_")
            return module if command and (Path(__file__).parent / f"{module}.py").is_file() else None
    return None


if (_module := _run_as_main()) is not None:
    exit_on_signals(_prog(_module))
