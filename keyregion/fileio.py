"""Files written so that nothing is lost or mixed: a reader never sees half a file or folder, a
failure leaves the old ones as they were, and the files one command writes together (a track CSV
with its GeoJSON, GPX and pictures; a dictionary with its picture) replace the old ones together.
And the readers of what comes in: the one JSON reader for files keyregion did not write (a
pickle, a cut copy, a document nested 100 000 deep: one line naming the file), and the one CSV
reader, whose line numbers let every table's errors name the file and line.

How, on POSIX: the members of an output set are written into a staging folder beside them,
`.NAME.kr-tmp-RANDOM` (NAME: the first member's name, RANDOM: the temp folder's own suffix),
which the writing process holds locked
(flock) for as long as it lives. When all are written they are flushed to disk, a commit record
naming them is written into the staging folder (the commit point), and each is renamed over its
target, the first member last; then the staging folder goes. POSIX renames one file atomically,
never several, so a process killed between two renames (SIGKILL, power loss) leaves its staging
folder and record behind: the next write into that folder, by any keyregion command, finds it
unlocked and finishes the renames. An unlocked staging folder without a record is a run that
died before committing: it is removed, and the old files were never touched. docs/RELIABILITY.md
states the guarantee.
"""

from __future__ import annotations

import csv
import errno
import fcntl
import hashlib
import json
import math
import os
import re
import secrets
import shutil
import stat
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import IO, Any

from . import interrupts
from .errors import InputError
from .text import loads_json

TEMP_MARK = ".kr-tmp-"
_STAGING_NAME = re.compile(r"^\..*\.kr-tmp-[0-9a-f]{8}$")
_RECORD = ".kr-commit.json"    # in a staging folder: the members to rename and the old ones to remove
_REPLACED = ".kr-replaced"     # in a staging folder: the old folders that staged folders replace
COMMIT_WAIT_S = 10.0           # how long a commit waits for another one in the same folder


def check_new(paths: Iterable[str | Path], overwrite: bool) -> None:
    """Refuse outputs that would replace existing files, unless `overwrite`, or that name one path
    twice (commands call this before any work, so that a long run does not end in a refusal)."""
    seen = set()
    for path in paths:
        if os.path.abspath(path) in seen:
            raise InputError(f"{path}: two of this command's outputs would be written there; choose another name")
        seen.add(os.path.abspath(path))
        if os.path.lexists(path) and not overwrite:
            raise InputError(f"{path}: already exists; choose another path or pass --overwrite")


def _fsync(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _locked(path: Path, wait_s: float = 0.0) -> int | None:
    """An open descriptor of `path` (a file or folder) holding its exclusive flock; None when
    another open file holds it, also after `wait_s` seconds of trying. The lock goes when the
    descriptor is closed or its process dies, however it dies: that is how a killed run's
    leftovers are told apart."""
    fd = os.open(path, os.O_RDONLY)
    deadline = time.monotonic() + wait_s
    while True:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            return fd
        except BlockingIOError:
            if time.monotonic() >= deadline:
                os.close(fd)
                return None
            time.sleep(0.01)


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    elif os.path.lexists(path):
        path.unlink()


def _roll_forward(staging: Path, members: Sequence[str], removals: Sequence[str]) -> None:
    """Carry out a commit: remove the old members this set no longer has, then rename each staged
    member over its target, keeping the target's mode (a folder's old self is first moved aside
    into the staging folder), in reverse order so that the first member comes last. Idempotent,
    so that whoever finds the record of a killed run can finish it; one commit at a time per folder."""
    folder = staging.parent
    # one commit at a time per folder, waiting a bounded time (a commit takes milliseconds, and a
    # signal is held until this one ends); none in a staging folder: its owner holds it locked, and
    # only the owner writes there (a set built inside another one, as `atomic_folder` callers do)
    lock = None if _STAGING_NAME.match(folder.name) else _locked(folder, wait_s=COMMIT_WAIT_S)
    try:
        for name in removals:
            _remove(folder / name)
        for name in reversed(members):
            new, target = staging / name, folder / name
            if not os.path.lexists(new):
                continue  # renamed before the run was killed
            if target.exists():
                os.chmod(new, stat.S_IMODE(target.stat().st_mode))
                if target.is_dir() and not target.is_symlink():
                    (staging / _REPLACED).mkdir(exist_ok=True)
                    os.replace(target, staging / _REPLACED / name)
            os.replace(new, target)
        _fsync(folder)
    finally:
        if lock is not None:
            os.close(lock)


def _plain(name: object) -> bool:
    return isinstance(name, str) and name not in ("", ".", "..") and "/" not in name and "\0" not in name


def _sweep(folder: Path) -> None:
    """Finish or remove what killed runs left in `folder`: staging folders that no live process
    holds. One with a commit record died while renaming, and its renames are finished; one
    without died before committing, and is dropped. One that cannot be finished is left as it is."""
    try:
        names = [n for n in os.listdir(folder) if _STAGING_NAME.match(n)]
    except OSError:
        return
    for name in names:
        staging = folder / name
        try:
            fd = _locked(staging) if staging.is_dir() and not staging.is_symlink() else None
        except OSError:
            continue
        if fd is None:
            continue  # a live run's, or not ours
        try:
            record = staging / _RECORD
            if record.is_file():
                done = json.loads(record.read_text(encoding="utf-8"))
                members, removals = done["members"], done["removals"]
                if not all(map(_plain, [*members, *removals])):
                    continue
                _roll_forward(staging, members, removals)
            shutil.rmtree(staging)
        except (OSError, ValueError, KeyError, TypeError):
            continue
        finally:
            os.close(fd)


def _still_at(path: Path, fd: int) -> bool:
    """Whether `fd` is still the folder at `path` (a sweeper elsewhere may have taken and removed
    a new staging folder in the instant between its creation and its lock)."""
    try:
        return os.path.samestat(os.stat(path), os.fstat(fd))
    except FileNotFoundError:
        return False


class _Staging:
    """One folder's share of an output set: a new staging folder there, locked while this process
    lives, after the leftovers of killed runs in that folder are dealt with."""

    def __init__(self, folder: Path, name: str) -> None:
        while True:
            path = folder / f".{name[:64]}{TEMP_MARK}{secrets.token_hex(4)}"
            try:
                path.mkdir()
                fd = _locked(path)
            except (FileExistsError, FileNotFoundError):
                continue
            if fd is not None and _still_at(path, fd):
                break
            if fd is not None:
                os.close(fd)
        self.path, self.fd, self.recorded, self.done = path, fd, False, False

    def commit(self, members: Sequence[str], removals: Sequence[str]) -> None:
        """Flush the staged files, write the record when more than one rename is to come, rename."""
        for name in members:
            if (self.path / name).is_file():
                _fsync(self.path / name)
        folder = self.path.parent
        if len(members) + len(removals) > 1 or any((folder / n).is_dir() for n in members):
            part = self.path / f"{_RECORD}.part"
            part.write_text(json.dumps({"members": list(members), "removals": list(removals)}), encoding="utf-8")
            _fsync(part)
            os.replace(part, self.path / _RECORD)
            _fsync(self.path)
            self.recorded = True
        _roll_forward(self.path, members, removals)
        self.done = True

    def close(self) -> None:
        """Remove the staging folder, unless it holds a commit not carried out (the next run will)."""
        try:
            if self.done or not self.recorded:
                shutil.rmtree(self.path, ignore_errors=True)
        finally:
            os.close(self.fd)


@contextmanager
def _output_path(folder: Path) -> Iterator[None]:
    """A folder that cannot hold outputs because of the path the user gave (a file in the way,
    no permission, a read-only file system) as bad input; a full disk stays a failure."""
    try:
        yield
    except OSError as exc:
        if exc.errno not in (errno.EACCES, errno.EPERM, errno.EEXIST, errno.ENOTDIR, errno.ENOENT, errno.EROFS,
                             errno.ENAMETOOLONG):
            raise
        reason = "a file is in the way" if exc.errno in (errno.EEXIST, errno.ENOTDIR) else exc.strerror
        raise InputError(f"{folder}: cannot write there ({reason}); choose another output path") from None


class _OutputSet:
    """The members, staging folders and staged files of one `atomic_files` block."""

    def __init__(self, paths: Iterable[str | Path], overwrite: bool) -> None:
        paths = list(paths)
        self.targets = [Path(os.path.abspath(p)) for p in paths]
        folders = list(dict.fromkeys(t.parent for t in self.targets))
        for folder in folders:
            with _output_path(folder):
                folder.mkdir(parents=True, exist_ok=True)
            _sweep(folder)  # first: finishing a killed run's commit may bring back a file to refuse
        check_new(paths, overwrite)  # named as the caller named them
        self.staged: list[Path] = []
        self.stagings: dict[Path, _Staging] = {}
        try:
            for folder in folders:
                first = next(t for t in self.targets if t.parent == folder)
                with _output_path(folder):
                    self.stagings[folder] = _Staging(folder, first.name)
        except BaseException:
            self.close()
            raise

    def stage(self, path: str | Path) -> Path:
        target = Path(os.path.abspath(path))
        if target not in self.targets:
            raise ValueError(f"{path} is not one of this output set's files: {', '.join(map(str, self.targets))}")
        if target.name in (_RECORD, f"{_RECORD}.part", _REPLACED):
            raise InputError(f"{path}: a name keyregion keeps for its own bookkeeping; choose another")
        if target not in self.staged:
            self.staged.append(target)
        return self.stagings[target.parent].path / target.name

    def commit(self) -> None:
        for target in self.staged:
            new = self.stagings[target.parent].path / target.name
            if not os.path.lexists(new):
                raise OSError(f"{target}: nothing was written")
            if target.exists() and target.is_dir() != new.is_dir():
                raise InputError(f"{target}: is a {'folder' if target.is_dir() else 'file'}; choose another path")
        with interrupts.deferred():  # a signal now would leave the set half renamed: it waits for the renames
            for folder, staging in self.stagings.items():
                members = [t.name for t in self.targets if t.parent == folder and t in self.staged]
                removals = [t.name for t in self.targets if t.parent == folder and t not in self.staged
                            and os.path.lexists(t)]
                staging.commit(members, removals)

    def close(self) -> None:
        for staging in self.stagings.values():
            staging.close()


@contextmanager
def atomic_files(paths: Sequence[str | Path], overwrite: bool = True) -> Iterator[Callable[[str | Path], Path]]:
    """Write several files or folders as one output set. Yields `stage(path)`: where to write the
    member `path` (one of `paths`, the first one the set's main file). When the block succeeds,
    each staged member replaces its path, and each member the block did not stage is removed (the
    old set's, so that none is left beside the new ones); when it fails, nothing changes. An
    existing member is refused unless `overwrite`; a replaced file keeps its mode."""
    output_set = _OutputSet(paths, overwrite)
    try:
        yield output_set.stage
        output_set.commit()
    finally:
        output_set.close()


@contextmanager
def atomic_path(path: str | Path, overwrite: bool = True) -> Iterator[Path]:
    """A path to write `path` at (same name, in a staging folder); it replaces `path` only if the
    block succeeds. An output set of one file (see `atomic_files`)."""
    with atomic_files([path], overwrite) as stage:
        yield stage(path)


@contextmanager
def atomic_open(path: str | Path, mode: str = "w", overwrite: bool = True, **kwargs: Any) -> Iterator[IO]:
    """`open` for writing, atomically (see `atomic_path`)."""
    with atomic_path(path, overwrite) as tmp, tmp.open(mode, **kwargs) as fh:
        yield fh


@contextmanager
def atomic_folder(out: str | Path, overwrite: bool = False) -> Iterator[Path]:
    """Build a folder to stand at `out`, swapped in only when complete, so a failure loses nothing
    (an output set of one folder, see `atomic_files`)."""
    with atomic_files([out], overwrite) as stage:
        tmp = stage(out)
        tmp.mkdir()
        yield tmp


def file_sha256(path: str | Path) -> str:
    """SHA-256 of a file's bytes, read in blocks (weights files run to hundreds of MB)."""
    with Path(path).open("rb") as fh:
        return hashlib.file_digest(fh, "sha256").hexdigest()


def write_json(path: str | Path, doc: Any, overwrite: bool = True, indent: int | None = None) -> Path:
    """One JSON document, atomically, with a final newline."""
    with atomic_open(path, "w", overwrite, encoding="utf-8") as fh:
        json.dump(doc, fh, indent=indent, allow_nan=False)
        fh.write("\n")
    return Path(path)


def parse_json(data: bytes | str, where: object, error: type[InputError] = InputError) -> Any:
    """The document of an untrusted JSON text, or one `error` line naming `where` (the file) and
    what it is instead: a Python pickle (never unpickled: it could run code), empty, not UTF-8,
    cut short, not JSON, nested deeper than any keyregion file (`text.loads_json`), or holding
    a number JSON cannot hold (NaN, Infinity, 1e400). A UTF-8 byte order mark is allowed."""
    if isinstance(data, bytes):
        if data[:1] == b"\x80":
            raise error(f"{where}: is a Python pickle, not JSON; keyregion never unpickles (it could run code)")
        try:
            data = data.decode("utf-8-sig")
        except UnicodeDecodeError:
            raise error(f"{where}: not UTF-8 JSON text (binary data?)") from None
    text = data.removeprefix("\ufeff")
    if not text.strip():
        raise error(f"{where}: is empty (an interrupted copy?)")
    try:
        return loads_json(text, parse_constant=_no_constant, parse_float=_finite_float)
    except json.JSONDecodeError as exc:
        if exc.pos >= len(text.rstrip()) - 1:
            raise error(f"{where}: not valid JSON: it ends early at line {exc.lineno} column {exc.colno} "
                        "(truncated: an interrupted write or copy?)") from None
        raise error(f"{where}: not valid JSON (line {exc.lineno} column {exc.colno}: {exc.msg})") from None
    except ValueError as exc:  # too deep, or a number that is not one
        raise error(f"{where}: not valid JSON ({exc})") from None


def _no_constant(name: str) -> None:
    raise ValueError(f"{name} is not a JSON number")


def _finite_float(text: str) -> float:
    value = float(text)
    if not math.isfinite(value):
        raise ValueError(f"{text[:20]} is too large for a number")
    return value


def read_untrusted(path: str | Path, error: type[InputError] = InputError, expected: str = "a JSON file") -> bytes:
    """An input file's bytes, or one `error` line naming it: missing, a folder (not `expected`),
    or unreadable."""
    try:
        return Path(path).read_bytes()
    except FileNotFoundError:
        raise error(f"{path}: no such file") from None
    except IsADirectoryError:
        raise error(f"{path}: is a folder, expected {expected}") from None
    except OSError as exc:
        raise error(f"{path}: cannot be read ({exc.strerror})") from None


def read_json(path: str | Path, error: type[InputError] = InputError) -> Any:
    """An untrusted JSON file's document (see `parse_json`), or one `error` line naming it."""
    return parse_json(read_untrusted(path, error), path, error)


def read_csv_rows(path: Path, required_columns: Sequence[str], expected: Sequence[str], *,
                  error: type[InputError] = InputError, encoding: str | None = "utf-8",
                  header_where: str | None = None) -> Iterator[tuple[int, dict[str, str]]]:
    """(line, {column: text}) for each row of a CSV with a header (line 1), so that the caller
    can name the file and line of a bad value; a cell the row lacks reads as "".

    A header without all of `required_columns` raises `error` at `header_where` (default: the
    path) listing the `expected` columns, as does one naming a column twice (which value would
    count?); bytes that are not text in `encoding` (default: the locale's) and what is not CSV (a
    NUL byte, a cell over 128 kB) raise it naming the file. A UTF-8 byte order mark is allowed.
    A file that cannot be opened raises OSError.
    """
    with path.open(newline="", encoding=encoding) as fh:
        reader = csv.DictReader(fh)
        try:
            header = [name.removeprefix("\ufeff") for name in reader.fieldnames or []]
            reader.fieldnames = header
            twice = sorted({c for c in header if header.count(c) > 1})
            if twice:
                raise error(f"{header_where or path}: column(s) {', '.join(twice)} named twice in the header; "
                            "keep one of each")
            missing = [c for c in required_columns if c not in header]
            if missing:
                raise error(f"{header_where or path}: missing column(s) {', '.join(missing)}; "
                            f"expected {','.join(expected)}")
            for line, row in enumerate(reader, start=2):
                yield line, {column: text or "" for column, text in row.items() if column is not None}
        except UnicodeDecodeError as exc:
            raise error(f"{path}: not {exc.encoding} text (byte {exc.object[exc.start:exc.start + 1]!r}); "
                        "save it as UTF-8") from None
        except csv.Error as exc:
            raise error(f"{path}:{reader.reader.line_num}: not CSV ({exc})") from None
