"""Files written so that nothing is lost: a reader never sees half a file, and a failure
leaves the old file as it was."""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import IO, Any

from .errors import InputError


@contextmanager
def atomic_path(path: str | Path, overwrite: bool = True) -> Iterator[Path]:
    """A temporary path beside `path` to write to; it replaces `path` only if the block succeeds."""
    path = Path(path)
    if path.exists() and not overwrite:
        raise InputError(f"{path}: already exists; choose another path or pass --overwrite")
    path.parent.mkdir(parents=True, exist_ok=True)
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


def write_json(path: str | Path, doc: Any, overwrite: bool = True, indent: int | None = None) -> Path:
    """One JSON document, atomically, with a final newline."""
    with atomic_open(path, "w", overwrite, encoding="utf-8") as fh:
        json.dump(doc, fh, indent=indent, allow_nan=False)
        fh.write("\n")
    return Path(path)
