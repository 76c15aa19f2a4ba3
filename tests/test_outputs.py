"""What commands leave on disk: output sets that replace the old ones whole (or not at all, also
when the process is killed between two renames), the leftovers of killed runs cleaned by the next
run that writes there, modes kept, progress written as plain lines into logs, and no
bookkeeping files of onnxruntime's."""

from __future__ import annotations

import contextlib
import io
import os
import stat
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from keyregion import progress
from keyregion.errors import InputError
from keyregion.fileio import TEMP_MARK, atomic_files, atomic_folder, write_json
from tests.conftest import DETECTIONS

MEMBERS = ("track.csv", "track.geojson", "track.gpx", "track_errors.png")


def write_set(folder: Path, version: str, names=MEMBERS, overwrite: bool = True) -> None:
    with atomic_files([folder / n for n in MEMBERS], overwrite) as stage:
        for name in names:
            stage(folder / name).write_text(f"{version} {name}")


def contents(folder: Path) -> dict[str, str]:
    return {p.name: p.read_text() if p.is_file() else "<folder>" for p in sorted(folder.iterdir())}


def names(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir())


def leftovers(folder: Path) -> list[str]:
    return [p.name for p in folder.iterdir() if TEMP_MARK in p.name]


def test_an_output_set_replaces_the_old_one_whole_and_drops_members_it_no_longer_has(tmp_path):
    write_set(tmp_path, "v1")
    write_set(tmp_path, "v2", names=MEMBERS[:3])  # e.g. kr-locate --overwrite without --truth: no _errors.png
    assert contents(tmp_path) == {n: f"v2 {n}" for n in MEMBERS[:3]}


def test_a_failure_inside_the_block_changes_nothing_and_leaves_nothing(tmp_path):
    write_set(tmp_path, "v1")
    with pytest.raises(RuntimeError), atomic_files([tmp_path / n for n in MEMBERS]) as stage:
        stage(tmp_path / MEMBERS[0]).write_text("v2")
        raise RuntimeError("the plot failed")
    assert contents(tmp_path) == {n: f"v1 {n}" for n in MEMBERS}


def test_an_existing_member_is_refused_without_overwrite_and_two_members_at_one_path_always(tmp_path):
    (tmp_path / "track.gpx").write_text("someone's")
    with pytest.raises(InputError, match="track.gpx: already exists.*--overwrite"):
        write_set(tmp_path, "v1", overwrite=False)
    twice = [tmp_path / "a", tmp_path / "a"]  # kr-locate -o track.png: the track and its picture
    with pytest.raises(InputError, match="two of this command's outputs"), atomic_files(twice):
        pass
    assert contents(tmp_path) == {"track.gpx": "someone's"}


@pytest.fixture
def umask_022():
    before = os.umask(0o022)
    yield
    os.umask(before)


def mode(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


def test_an_output_path_the_user_cannot_write_is_bad_input_naming_the_folder(tmp_path):
    (tmp_path / "file").write_text("in the way")
    with pytest.raises(InputError, match=f"^{tmp_path / 'file'}: cannot write there \\(a file is in the way\\)"):
        write_json(tmp_path / "file" / "out.json", {})
    locked = tmp_path / "locked"
    locked.mkdir(mode=0o500)
    if os.access(locked, os.W_OK):   # root writes anywhere
        return
    with pytest.raises(InputError, match=f"^{locked}: cannot write there \\(Permission denied\\)"):
        write_json(locked / "out.json", {})


def test_new_files_get_the_umask_mode_and_a_replaced_one_keeps_its_own(tmp_path, umask_022):
    write_json(tmp_path / "new.json", {})
    assert mode(tmp_path / "new.json") == 0o644  # 0666 & ~umask, as `open` would make it (not mkstemp's 0600)
    for kept in (0o664, 0o600):
        os.chmod(tmp_path / "new.json", kept)
        write_json(tmp_path / "new.json", {"again": True})
        assert mode(tmp_path / "new.json") == kept
    with atomic_folder(tmp_path / "out") as tmp:
        (tmp / "a").write_text("1")
    os.chmod(tmp_path / "out", 0o750)
    with atomic_folder(tmp_path / "out", overwrite=True) as tmp:
        (tmp / "b").write_text("2")
    assert mode(tmp_path / "out") == 0o750 and contents(tmp_path / "out") == {"b": "2"}


# -- killed runs: SIGKILL at a chosen moment, simulated by os._exit in a child process ---------

KILLED_WRITER = textwrap.dedent("""
    import os, sys
    from pathlib import Path
    from keyregion.fileio import atomic_files

    folder, die_at = Path(sys.argv[1]), sys.argv[2]
    names = ("track.csv", "track.geojson", "track.gpx", "track_errors.png")
    renames, real_replace = [0], os.replace

    def replace(src, dst):  # the commit record is rename 1; the members follow, the track CSV last
        renames[0] += 1
        if die_at == f"rename {renames[0]}":
            os._exit(137)
        real_replace(src, dst)

    os.replace = replace
    with atomic_files([folder / n for n in names]) as stage:
        for n in names:
            stage(folder / n).write_text(f"v2 {n}")
        if die_at == "before commit":
            os._exit(137)
""")


def killed_writer(folder: Path, die_at: str) -> None:
    done = subprocess.run([sys.executable, "-c", KILLED_WRITER, str(folder), die_at], capture_output=True, text=True,
                          timeout=60)
    assert done.returncode == 137, done.stderr


def test_a_run_killed_between_two_renames_is_finished_by_the_next_write_there(tmp_path):
    write_set(tmp_path, "v1")
    killed_writer(tmp_path, "rename 3")  # the record and one member renamed, then SIGKILL
    seen = contents(tmp_path)
    assert seen["track.csv"] == "v1 track.csv"  # the main file is renamed last: an old one says "not done"
    assert len(leftovers(tmp_path)) == 1  # the staging folder, holding the commit record
    write_json(tmp_path / "other.json", {})  # any keyregion write into the folder
    assert contents(tmp_path) == {**{n: f"v2 {n}" for n in MEMBERS}, "other.json": "{}\n"}


def test_a_run_killed_before_its_commit_leaves_the_old_set_and_its_leftovers_go_with_the_next_write(tmp_path):
    write_set(tmp_path, "v1")
    killed_writer(tmp_path, "before commit")
    assert leftovers(tmp_path) and {n: t for n, t in contents(tmp_path).items() if TEMP_MARK not in n} == \
        {n: f"v1 {n}" for n in MEMBERS}
    write_set(tmp_path, "v3", names=MEMBERS[:1])
    assert contents(tmp_path) == {"track.csv": "v3 track.csv"}


def test_a_live_runs_staging_folder_is_never_taken_for_a_killed_ones(tmp_path):
    with atomic_files([tmp_path / "a.csv", tmp_path / "a.png"]) as stage:
        stage(tmp_path / "a.csv").write_text("mine")
        write_json(tmp_path / "b.json", {})  # another writer sweeps the folder meanwhile
        stage(tmp_path / "a.png").write_text("mine too")
    assert contents(tmp_path) == {"a.csv": "mine", "a.png": "mine too", "b.json": "{}\n"}


def test_kr_locate_writes_its_files_as_one_set(mapped, locate_flight_folder, tmp_path, umask_022):
    from keyregion.cli.locate import main as kr_locate

    track = tmp_path / "track.csv"
    argv = [locate_flight_folder, "--dictionary", mapped[1], "--detections", locate_flight_folder / DETECTIONS,
            "-o", track, "-q"]

    def run(*extra) -> tuple[int, str]:
        err = io.StringIO()
        with contextlib.redirect_stderr(err), pytest.raises(SystemExit) as exit_info:
            kr_locate([str(a) for a in [*argv, *extra]])
        return exit_info.value.code, err.getvalue()

    code, err = run("--truth", locate_flight_folder / "truth.csv")
    assert code == 0, err
    assert names(tmp_path) == ["track.csv", "track.geojson", "track.gpx", "track.png", "track_errors.png"]
    (tmp_path / "track.csv").unlink()
    code, err = run()  # the CSV is gone, but its GeoJSON, GPX and PNG are there: refused, not mixed
    assert code == 2 and "track.geojson: already exists" in err
    os.chmod(tmp_path / "track.gpx", 0o664)
    code, err = run("--overwrite")
    assert code == 0, err
    assert names(tmp_path) == ["track.csv", "track.geojson", "track.gpx", "track.png"]  # no stale _errors.png
    assert mode(tmp_path / "track.gpx") == 0o664 and mode(tmp_path / "track.csv") == 0o644


# -- logs ---------------------------------------------------------------------------------------


def log_of(monkeypatch, interval_s: float, run) -> list[str]:
    monkeypatch.setattr(progress, "INTERVAL_S", interval_s)
    err = io.StringIO()  # not a terminal, like a log file or a journal
    with contextlib.redirect_stderr(err), progress.labelled("kr-map"):
        run()
    assert "\r" not in err.getvalue()
    return err.getvalue().splitlines()


def test_progress_into_a_log_is_plain_lines_at_the_start_every_few_seconds_and_at_the_end(monkeypatch):
    def detect():
        bar = progress.bar(range(172), desc="detect", unit="image")
        for i in bar:
            bar.set_postfix(found=i)

    assert log_of(monkeypatch, 3600.0, detect) == ["kr-map: detect 0/172 images (0 %), 0 s",
                                                   "kr-map: detect 172/172 images (100 %), 0 s, found=171"]
    every_update = log_of(monkeypatch, 0.0, detect)
    assert len(every_update) > 172 and every_update[100].startswith("kr-map: detect ")


def test_progress_into_a_log_without_a_total_or_in_bytes(monkeypatch):
    def frames():
        for _ in progress.bar((i for i in range(3)), desc="video.mp4", unit="frame", leave=False):
            pass

    def download():
        with progress.bar(total=2_000_000, desc="kr-map data", unit="B", unit_scale=True) as bar:
            bar.update(2_000_000)

    assert log_of(monkeypatch, 3600.0, frames) == ["kr-map: video.mp4 0 frames, 0 s", "kr-map: video.mp4 3 frames, 0 s"]
    assert log_of(monkeypatch, 3600.0, download)[-1] == "kr-map data 2.00M/2.00M B (100 %), 0 s"


def test_progress_on_a_terminal_is_tqdms_bar_and_quiet_is_quiet(monkeypatch):
    class Terminal(io.StringIO):
        def isatty(self) -> bool:
            return True

    err = Terminal()
    with contextlib.redirect_stderr(err):
        for _ in progress.bar(range(3), desc="detect", unit="image"):
            pass
        for _ in progress.bar(range(3), desc="quiet", unit="image", disable=True):
            pass
    assert "\r" in err.getvalue() and "100%|" in err.getvalue() and "quiet" not in err.getvalue()


# -- onnxruntime's own files ---------------------------------------------------------------------


def test_running_the_built_in_detector_leaves_no_onnxruntime_files_in_home_or_tmp(tmp_path):
    home, tmp = tmp_path / "home", tmp_path / "tmp"
    home.mkdir()
    tmp.mkdir()
    env = {k: v for k, v in os.environ.items() if k != "ORT_DISABLE_TELEMETRY"} | {
        "HOME": str(home), "TMPDIR": str(tmp), "XDG_CACHE_HOME": str(home / ".cache")}
    code = ("import torch\nfrom keyregion.detection.builtin import load_onnx_carnet\n"
            "model = load_onnx_carnet()\nassert model is not None\nmodel(torch.rand(1, 3, 64, 64))\n")
    done = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert list(home.rglob("*")) == [] and list(tmp.rglob("*")) == []  # no ~/.cache/Microsoft/…, no $TMPDIR/.ses
