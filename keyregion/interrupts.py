"""SIGINT, SIGTERM and SIGHUP as an exception that names its signal, so that a command stops
where it is, lets its `finally` blocks and output transactions clean up, and ends with one line
and exit status 128 + the signal's number (130 for Ctrl-C, 143 for SIGTERM, 129 for SIGHUP).

Python runs a handler in the main thread between two bytecodes: a long call into C (an ONNX
Runtime inference, an OpenCV warp) finishes before the exception is raised. A second signal
while the first is being handled ends the process at once; whatever it was writing is finished
or removed by the next run that writes there (`keyregion.fileio`).
"""

from __future__ import annotations

import os
import signal
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager

SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
STDERR = threading.RLock()
"""Held while file descriptor 2 is redirected (`flight.decoder_messages`, in whichever thread
decodes) and while a command's last line is printed, so that line never goes into the redirect."""
_WORDS = {signal.SIGINT: "interrupted", signal.SIGTERM: "terminated", signal.SIGHUP: "hung up"}


class Interrupted(BaseException):
    """A signal that ends the command. Not an `Exception`, so that no `except Exception` swallows
    it, and not a `KeyboardInterrupt`, which click turns into "Aborted!" and exit status 1."""

    def __init__(self, signum: int) -> None:
        super().__init__(_WORDS.get(signum, f"signal {signum}"))
        self.signum = signum

    @property
    def exit_code(self) -> int:
        return 128 + self.signum


_prog = ""
_deferring = 0              # depth of `deferred()` blocks
_pending: int | None = None  # a signal held by `deferred()`
_raised = False             # Interrupted is on its way up: the next signal exits at once


def _handle(signum: int, _frame) -> None:
    global _pending, _raised
    if _raised or _pending is not None:
        os.write(2, f"{_prog}: {_WORDS.get(signum, 'signal')} again: stopping at once\n".encode())
        os._exit(128 + signum)
    if _deferring:
        _pending = signum
        return
    _raised = True
    raise Interrupted(signum)


@contextmanager
def raised_as_exceptions(prog: str) -> Iterator[None]:
    """Within the block, each of SIGNALS raises `Interrupted` (in the main thread; elsewhere
    nothing changes). A signal the parent set to be ignored (nohup ignores SIGHUP) stays ignored;
    the previous handlers come back afterwards."""
    global _prog, _pending, _raised
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    _prog, _pending, _raised = prog, None, False
    with handled_by(_handle):
        yield


@contextmanager
def handled_by(handler: Callable[[int, object], None]) -> Iterator[Callable[[], None]]:
    """Each of SIGNALS that is not ignored goes to `handler` within the block (main thread only);
    the previous handlers come back after it, or earlier when the `restore` it yields is called."""
    previous = {s: signal.getsignal(s) for s in SIGNALS}

    def restore() -> None:
        for s, before in previous.items():
            if before is not None:  # None: set outside Python, cannot be put back
                signal.signal(s, before)

    for s, before in previous.items():
        if before is not signal.SIG_IGN:
            signal.signal(s, handler)
    try:
        yield restore
    finally:
        restore()


def exit_on_signals(prog: str) -> None:
    """Until a command installs its own handling (`raised_as_exceptions`), each of SIGNALS ends
    the process with one line and 128 + the signal, as `SystemExit` (no traceback). For the
    seconds before any output exists: `python -m keyregion.cli.<command>` imports torch,
    OpenCV and SAHI before any of the command runs. Ignored signals stay ignored."""
    global _prog
    _prog = prog
    for s in SIGNALS:
        if signal.getsignal(s) is not signal.SIG_IGN:
            signal.signal(s, _exit)


def _exit(signum: int, _frame) -> None:
    os.write(2, f"{_prog}: {_WORDS.get(signum, f'signal {signum}')}\n".encode())
    for s in SIGNALS:  # a second signal while this one unwinds ends the process at once
        if signal.getsignal(s) is _exit:
            signal.signal(s, signal.SIG_DFL)
    raise SystemExit(128 + signum)


@contextmanager
def deferred() -> Iterator[None]:
    """Hold a signal that arrives inside the block (a few renames that must all happen) and raise
    it when the block is done. Only under `raised_as_exceptions`: Python's own handler is not held."""
    global _deferring, _pending, _raised
    _deferring += 1
    try:
        yield
    finally:
        _deferring -= 1
    if not _deferring and _pending is not None:
        signum, _pending, _raised = _pending, None, True
        raise Interrupted(signum)
