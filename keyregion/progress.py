"""Progress bars that a log can keep: tqdm's bar on a terminal; when stderr is not one (CI,
`nohup`, a companion computer's journal, `make demo > log`), one plain line when a stage starts,
one every INTERVAL_S while it runs and one when it ends, e.g.

    kr-map: detect 120/172 images (70 %), 35 s

instead of a carriage-return redraw per frame. Every progress bar of the package comes from `bar`.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from typing import IO

from tqdm import tqdm

INTERVAL_S = 5.0
_program = ""   # the command's name, set by the command line (`labelled`), put before each line


@contextmanager
def labelled(program: str) -> Iterator[None]:
    """Lines printed within the block start with `program: ` (a command's name)."""
    global _program
    before, _program = _program, program
    try:
        yield
    finally:
        _program = before


class _Lines:
    """The file a log-mode tqdm writes to: tqdm's redraws ("\\r" + text) become whole lines, at
    most one per INTERVAL_S, and the last state is written when the bar closes."""

    def __init__(self, stream: IO[str]) -> None:
        self.stream, self.last, self.pending = stream, None, None

    def write(self, text: str) -> None:
        line = text.strip("\r\n ")
        if line:
            self.pending = line
        now = time.monotonic()
        closing = text.endswith("\n")   # tqdm.close() ends a bar it leaves with a newline
        if self.pending and (closing or self.last is None or now - self.last >= INTERVAL_S):
            self.stream.write(self.pending + "\n")
            self.stream.flush()
            self.last, self.pending = now, None

    def flush(self) -> None:
        pass


def bar(iterable: Iterable | None = None, *, desc: str, unit: str, total: int | None = None,
        disable: bool = False, leave: bool = True, unit_scale: bool = False) -> tqdm:
    """A tqdm over `iterable` (or updated by hand up to `total`): the interactive bar on a
    terminal, plain lines in a log (see the module's doc); `disable` (a command's -q) hides it."""
    stream = sys.stderr
    if disable or stream.isatty():
        return tqdm(iterable, desc=desc, total=total, unit=unit, unit_scale=unit_scale, disable=disable,
                    leave=leave)
    known = total is not None or hasattr(iterable, "__len__")
    units = unit if unit_scale else f"{unit}s"
    count = f"{{n_fmt}}/{{total_fmt}} {units} ({{percentage:.0f}} %)" if known else f"{{n_fmt}} {units}"
    label = desc if not _program or desc.startswith(_program) else f"{_program}: {desc}"
    return tqdm(iterable, desc=label, total=total, unit=unit, unit_scale=unit_scale, leave=True,
                file=_Lines(stream), bar_format=f"{{desc}} {count}, {{elapsed_s:.0f}} s{{postfix}}")
