"""What every benchmark shares: the machine it ran on, the console scripts it runs, step timing
and the splicing of regenerated sections into docs/BENCHMARKS.md."""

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

import cv2
import numpy as np

from ..errors import InputError

REPO = Path(__file__).resolve().parents[2]  # the checkout (editable install): docs/, benchmarks/ and ../shared


def machine() -> str:
    """One line naming the CPU, cores and memory: every figure is only true of its machine."""
    cpuinfo = Path("/proc/cpuinfo")
    cpu = next((line.split(":", 1)[1].strip() for line in cpuinfo.read_text().splitlines()
                if line.startswith("model name")), platform.processor()) if cpuinfo.exists() else platform.processor()
    mem = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30
    return f"{cpu}, {os.cpu_count()} cores, {mem:.0f} GiB, Python {platform.python_version()}, {platform.system()}"


def folder_mb(path: Path) -> float:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file()) / 1e6


def kr(*args: str) -> dict:
    """Run a console script with --json and return its summary (a failure names the command and its error)."""
    exe = Path(sys.executable).with_name(args[0])
    done = subprocess.run([str(exe), *args[1:], "--json", "-q"], capture_output=True, text=True)
    if done.returncode:
        tail = (done.stderr.strip().splitlines() or ["(no message)"])[-1]
        raise RuntimeError(f"{' '.join(args)} exited {done.returncode}: {tail}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def save_png(path: Path, rgb: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))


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


def splice(old: str, new_lines: list[str]) -> str:
    """Replace the sections (## headings) that `new_lines` holds, keeping the others as they were."""
    def blocks(text: str) -> list[str]:
        out: list[str] = []
        for line in text.splitlines():
            if line.startswith("## ") or not out:
                out.append("")
            out[-1] += line + "\n"
        return out
    new_blocks = {b.splitlines()[0]: b for b in blocks("\n".join(new_lines) + "\n") if b.startswith("## ")}
    kept = [new_blocks.pop(b.splitlines()[0], b) for b in blocks(old)]
    return "".join(kept + list(new_blocks.values()))
