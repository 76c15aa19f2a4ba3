"""Signals, sent to real processes: Ctrl-C (SIGINT) and SIGTERM, during the seconds of heavy
imports at start-up and in the middle of a run, end a command with exit status 130 / 143 and one
line, no traceback, no output and no leftovers; a signal during the renames of a commit waits
for them. The processes run what the kr-* console scripts run (`keyregion.cli:kr_…`), or
`python -m keyregion.cli.<command>`."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import click
import pytest

from keyregion.fileio import TEMP_MARK, atomic_files
from keyregion.interrupts import Interrupted, raised_as_exceptions
from tests.conftest import DETECTIONS

ROOT = Path(__file__).resolve().parents[1]
ENDINGS = [(signal.SIGINT, 130, "interrupted"), (signal.SIGTERM, 143, "terminated")]
ids = ["SIGINT", "SIGTERM"]


def start(script: str, *args) -> subprocess.Popen:
    """`script` (kr_map, kr_locate, …) in a new interpreter, as its console script runs it."""
    code = f"from keyregion.cli import {script}\n{script}()\n"
    return subprocess.Popen([sys.executable, "-c", code, *map(str, args)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def ended(proc: subprocess.Popen) -> tuple[int, str]:
    _, err = proc.communicate(timeout=120)
    return proc.returncode, err


def test_the_console_scripts_start_in_a_module_that_imports_nothing_heavy():
    scripts = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
    assert scripts and all(target.startswith("keyregion.cli:kr_") for target in scripts.values())
    code = ("import sys, keyregion.cli as cli\n"
            f"assert all(callable(getattr(cli, t.split(':')[1])) for t in {list(scripts.values())!r})\n"
            "heavy = {'numpy', 'torch', 'cv2', 'click', 'sahi'} & set(sys.modules)\nassert not heavy, heavy\n")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr


def in_heavy_imports(proc: subprocess.Popen) -> bool:
    """Whether the process has begun loading compiled third-party modules (numpy first, then
    torch, OpenCV, …: seconds more), i.e. is past the launcher and inside the command's imports."""
    try:
        return "site-packages" in Path(f"/proc/{proc.pid}/maps").read_text()
    except FileNotFoundError:
        return False


def signalled_in_heavy_imports(proc: subprocess.Popen, signum: int) -> tuple[int, str]:
    deadline = time.monotonic() + 60
    while not in_heavy_imports(proc) and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.005)
    proc.send_signal(signum)
    return ended(proc)


@pytest.mark.skipif(not Path("/proc/self/maps").exists(), reason="needs /proc to see the imports")
@pytest.mark.parametrize("signum, code, word", ENDINGS, ids=ids)
def test_a_signal_during_the_start_up_imports_ends_with_one_line(signum, code, word):
    returncode, err = signalled_in_heavy_imports(start("kr_locate", "--help"), signum)
    assert (returncode, err.splitlines()) == (code, [f"kr-locate: {word}"]), err


@pytest.mark.skipif(not Path("/proc/self/maps").exists(), reason="needs /proc to see the imports")
@pytest.mark.parametrize("signum, code, word", ENDINGS, ids=ids)
def test_python_m_a_command_ends_as_its_console_script_on_a_signal_during_the_imports(signum, code, word):
    proc = subprocess.Popen([sys.executable, "-m", "keyregion.cli.map", "--help"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    returncode, err = signalled_in_heavy_imports(proc, signum)
    assert (returncode, err.splitlines()) == (code, [f"kr-map: {word}"]), err


@pytest.mark.parametrize("signum, code, word", ENDINGS, ids=ids)
def test_a_signal_in_the_middle_of_a_run_ends_with_one_line_and_no_outputs(signum, code, word, mapped,
                                                                          mapping_flight, tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    proc = start("kr_locate", mapping_flight, "--dictionary", mapped[1], "--detections", mapping_flight / DETECTIONS,
                 "-o", out / "track.csv")
    lines = []
    while not any("frames" in line for line in lines):  # stderr is a pipe: progress comes as plain lines
        line = proc.stderr.readline()
        assert line, f"ended before localizing: {''.join(lines)}"
        lines.append(line)
    proc.send_signal(signum)
    returncode, err = ended(proc)
    assert returncode == code, err
    assert err.splitlines()[-1] == f"kr-locate: {word}" and "Traceback" not in err, err
    assert list(out.iterdir()) == []  # neither outputs nor a staging folder


def test_a_signal_during_the_renames_of_a_commit_waits_for_them(tmp_path, monkeypatch):
    real_replace = os.replace

    def replace(src, dst):  # SIGTERM arrives while the first of the two members is renamed
        if Path(dst).name == "b.txt":
            os.kill(os.getpid(), signal.SIGTERM)
        real_replace(src, dst)

    monkeypatch.setattr(os, "replace", replace)
    with raised_as_exceptions("kr-test"), pytest.raises(Interrupted) as info:
        with atomic_files([tmp_path / "a.txt", tmp_path / "b.txt"]) as stage:
            stage(tmp_path / "a.txt").write_text("new a")
            stage(tmp_path / "b.txt").write_text("new b")
    assert info.value.exit_code == 143
    assert {p.name: p.read_text() for p in tmp_path.iterdir()} == {"a.txt": "new a", "b.txt": "new b"}
    assert not [p for p in tmp_path.iterdir() if TEMP_MARK in p.name]


def test_a_keyboard_interrupt_that_click_calls_abort_exits_130_and_the_handlers_come_back(capsys):
    from keyregion.cli._common import entry_point

    @click.command()
    def interrupted() -> None:
        raise KeyboardInterrupt  # as when Python's own handler is in place (a command run off the main thread)

    before = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)}
    with pytest.raises(SystemExit) as info:
        entry_point(interrupted, "kr-test")([])
    assert info.value.code == 130 and capsys.readouterr().err.split() == ["kr-test:", "interrupted"]
    assert {s: signal.getsignal(s) for s in before} == before


def test_a_signal_that_nohup_ignores_stays_ignored():
    before = signal.signal(signal.SIGHUP, signal.SIG_IGN)
    try:
        with raised_as_exceptions("kr-test"):
            assert signal.getsignal(signal.SIGHUP) is signal.SIG_IGN
            assert signal.getsignal(signal.SIGINT) is not signal.default_int_handler
    finally:
        signal.signal(signal.SIGHUP, before)
