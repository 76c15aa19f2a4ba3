"""Files written so that nothing is lost: a reader never sees half a file or folder, and a
failure leaves the old one as it was. And the one CSV reader, whose line numbers let every
table's errors name the file and line."""

from __future__ import annotations

import csv
import hashlib
import json
import os
import shutil
import tempfile
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import IO, Any

from .errors import InputError


def _make_room(path: Path, overwrite: bool) -> None:
    """Refuse to replace `path` unless asked to; create the folder it goes in."""
    if path.exists() and not overwrite:
        raise InputError(f"{path}: already exists; choose another path or pass --overwrite")
    path.parent.mkdir(parents=True, exist_ok=True)


@contextmanager
def atomic_path(path: str | Path, overwrite: bool = True) -> Iterator[Path]:
    """A temporary path beside `path` to write to; it replaces `path` only if the block succeeds."""
    path = Path(path)
    _make_room(path, overwrite)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=path.suffix, dir=path.parent)
    os.close(fd)
    try:
        yield Path(tmp)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


@contextmanager
def atomic_open(path: str | Path, mode: str = "w", overwrite: bool = True, **kwargs: Any) -> Iterator[IO]:
    """`open` for writing, atomically (see `atomic_path`)."""
    with atomic_path(path, overwrite) as tmp, tmp.open(mode, **kwargs) as fh:
        yield fh


@contextmanager
def atomic_folder(out: str | Path, overwrite: bool = False) -> Iterator[Path]:
    """Build a folder beside `out` and swap it in only when complete, so a failure loses nothing."""
    out = Path(out)
    _make_room(out, overwrite)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        yield tmp
        if out.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{out.name}.old.", dir=out.parent))
            os.replace(out, old / out.name)
            os.replace(tmp, out)
            shutil.rmtree(old)
        else:
            os.replace(tmp, out)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp)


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


def read_csv_rows(path: Path, required_columns: Sequence[str], expected: Sequence[str], *,
                  error: type[InputError] = InputError, encoding: str | None = "utf-8",
                  header_where: str | None = None) -> Iterator[tuple[int, dict[str, str]]]:
    """(line, {column: text}) for each row of a CSV with a header (line 1), so that the caller
    can name the file and line of a bad value; a cell the row lacks reads as "".

    A header without all of `required_columns` raises `error` at `header_where` (default: the
    path) listing the `expected` columns. A file that cannot be opened raises OSError.
    """
    with path.open(newline="", encoding=encoding) as fh:
        reader = csv.DictReader(fh)
        missing = [c for c in required_columns if c not in (reader.fieldnames or [])]
        if missing:
            raise error(f"{header_where or path}: missing column(s) {', '.join(missing)}; "
                        f"expected {','.join(expected)}")
        for line, row in enumerate(reader, start=2):
            yield line, {column: text or "" for column, text in row.items() if column is not None}
