"""What every benchmark shares: the machine it ran on, the console scripts it runs and step timing.

Nothing here knows where a checkout is: every path comes in as an argument, so `kr-eval` runs
from any install."""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

from ..errors import InputError


def machine() -> str:
    """One line naming the CPU, cores and memory: every figure is only true of its machine."""
    cpuinfo = Path("/proc/cpuinfo")
    cpu = next((line.split(":", 1)[1].strip() for line in cpuinfo.read_text().splitlines()
                if line.startswith("model name")), platform.processor()) if cpuinfo.exists() else platform.processor()
    mem = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30
    return f"{cpu}, {os.cpu_count()} cores, {mem:.0f} GiB, Python {platform.python_version()}, {platform.system()}"


def kr(*args: str, quiet: bool = True, scripts: Path | None = None) -> dict:
    """Run a console script with --json (and -q, for the commands that have a progress bar to
    silence) and return its summary (a failure names the command and its error). `scripts`: the
    folder of another installation's scripts (an earlier commit's, for a before/after benchmark)."""
    exe = (scripts or Path(sys.executable).parent) / args[0]
    done = subprocess.run([str(exe), *args[1:], "--json", *(["-q"] if quiet else [])], capture_output=True, text=True)
    if done.returncode:
        tail = (done.stderr.strip().splitlines() or ["(no message)"])[-1]
        raise RuntimeError(f"{' '.join(args)} exited {done.returncode}: {tail}")
    return json.loads(done.stdout.strip().splitlines()[-1])


class Steps:
    """A progress line per step on stderr (a long benchmark must show where it is), and each step's time."""

    def __init__(self, echo: Callable[[str], None] | None = None) -> None:
        self.echo = echo or (lambda line: print(line, file=sys.stderr, flush=True))
        self.seconds: dict[str, float] = {}
        self._start = time.perf_counter()

    @contextmanager
    def step(self, name: str) -> Iterator[None]:
        self.echo(f"[{time.perf_counter() - self._start:6.0f} s] {name} …")
        start = time.perf_counter()
        yield
        self.seconds[name] = round(time.perf_counter() - start, 1)

    @property
    def total(self) -> float:
        return round(time.perf_counter() - self._start, 1)


def pick(names: str | None, known: list[str], what: str) -> list[str]:
    """The comma-separated names asked for (all when none), refusing unknown ones as bad input."""
    if not names:
        return list(known)
    asked = [n.strip() for n in names.split(",") if n.strip()]
    unknown = [n for n in asked if n not in known]
    if unknown or not asked:
        raise InputError(f"unknown {what} {', '.join(unknown) or repr(names)}; choose from {', '.join(known)}")
    return asked

