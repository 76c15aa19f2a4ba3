"""The real data sets keyregion is checked on, and how a clone gets a verified copy (`kr-data`).

None of them is in the repository. The manifest (`keyregion/data/datasets.json`, made by
`benchmarks/make_data_manifest.py`) pins each set's source repository and commit and every
file's size and SHA-256, so a copy fetched from the source or from an offline mirror
(`--from DIR`, laid out as DIR/NAME/...) is byte for byte the one the benchmarks were run on.

A file is one of three kinds: `source` (byte-identical to a file of the source repository at
the pinned commit: fetchable), `derived` (made from the source's files for the mirror, e.g.
re-encoded images or pickles turned into JSON: only a mirror has it) and `notes` (written for
the mirror, e.g. its README: no command reads it). A set with derived files is mirror-only;
from the network the other sets fetch their source files and leave their notes out.
"""

from __future__ import annotations

import hashlib
import http.client
import json
import os
import urllib.error
import urllib.parse
import urllib.request
from collections.abc import Iterable, Iterator
from dataclasses import asdict, dataclass
from functools import lru_cache
from importlib.resources import files as package_files
from pathlib import Path
from typing import BinaryIO

from tqdm import tqdm

from .errors import InputError
from .fileio import atomic_folder, atomic_path
from .progress import bar as progress_bar

FORMAT = "keyregion-datasets"
VERSION = 1
MANIFEST_RESOURCE = "data/datasets.json"
URL = "https://raw.githubusercontent.com/{repo}/{commit}/{path}"
"""Where a source file is downloaded from ({path} is URL-quoted)."""
TIMEOUT_S = 60.0
KINDS = ("source", "derived", "notes")
_CHUNK = 1 << 20


@dataclass(frozen=True)
class DataFile:
    """One file of a set: its path in the set, and where it came from."""

    path: str
    size: int
    sha256: str
    kind: str
    source: str | None = None  # its path in the source repository (kind "source")
    commit: str | None = None  # where it differs from the set's commit
    note: str = ""  # how a derived or notes file was made

    def __post_init__(self) -> None:
        if self.kind not in KINDS or (self.kind == "source") != (self.source is not None):
            raise ValueError(f"{self.path}: kind {self.kind!r} with source {self.source!r}")


@dataclass(frozen=True)
class Part:
    """A folder of a set under other terms than the rest (aerial-cars: train/ and eval/)."""

    folder: str
    licence: str
    training_allowed: bool


@dataclass(frozen=True)
class DataSet:
    """A named set: what it is, its licence and use, its source, and its files."""

    name: str
    description: str
    licence: str
    terms: str  # what the licence asks of a user, one line
    training_allowed: bool  # for the whole set; a Part may allow it for its folder
    repo: str
    commit: str
    files: tuple[DataFile, ...]
    parts: tuple[Part, ...] = ()
    mirror_only: str | None = None  # why it cannot be fetched from its source

    @property
    def size(self) -> int:
        return sum(f.size for f in self.files)

    @property
    def use(self) -> str:
        if self.training_allowed:
            return "training allowed"
        allowed = [p.folder for p in self.parts if p.training_allowed]
        if allowed:
            return f"training allowed for {', '.join(f + '/' for f in allowed)} only, the rest evaluation only"
        return "evaluation only"

    def network_files(self) -> tuple[DataFile, ...]:
        """What a fetch from the source gets: the byte-identical files."""
        return tuple(f for f in self.files if f.kind == "source")

    def url(self, file: DataFile, base_url: str | None = None) -> str:
        """Where `file` is downloaded from (`base_url` in the form of URL; the tests serve one on loopback)."""
        return (base_url or URL).format(repo=self.repo, commit=file.commit or self.commit,
                                        path=urllib.parse.quote(file.source or ""))

    def to_json(self) -> dict:
        return {k: v for k, v in asdict(self).items() if k != "files"} | {
            "files": [{k: v for k, v in asdict(f).items() if v not in (None, "")} for f in self.files]}

    @classmethod
    def from_json(cls, doc: dict) -> DataSet:
        return cls(**{**doc, "files": tuple(DataFile(**f) for f in doc["files"]),
                      "parts": tuple(Part(**p) for p in doc.get("parts", ()))})


@dataclass(frozen=True)
class Fetched:
    """What `fetch` left in the cache: a complete, verified set folder."""

    name: str
    folder: Path
    status: str  # "fetched" or "present" (there already; nothing done)
    files: int = 0
    bytes: int = 0
    left_out: tuple[str, ...] = ()  # notes files a network fetch does not get


def default_data_root() -> Path:
    """$KEYREGION_DATA, else the user's cache: a clone has no data of its own."""
    if os.environ.get("KEYREGION_DATA"):
        return Path(os.environ["KEYREGION_DATA"])
    cache = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(cache) / "keyregion" / "data"


def load_manifest(path: str | Path | None = None) -> dict[str, DataSet]:
    """The sets by name, from `path` or the manifest shipped with the package."""
    if path is None:
        return _shipped_manifest()
    return _parse(json.loads(Path(path).read_text()), str(path))


@lru_cache(maxsize=1)
def _shipped_manifest() -> dict[str, DataSet]:
    resource = package_files("keyregion").joinpath(MANIFEST_RESOURCE)
    return _parse(json.loads(resource.read_text(encoding="utf-8")), MANIFEST_RESOURCE)


def _parse(doc: dict, where: str) -> dict[str, DataSet]:
    if doc.get("format") != FORMAT or doc.get("version") != VERSION:
        raise InputError(f"{where}: not a {FORMAT} v{VERSION} manifest")
    return {s["name"]: DataSet.from_json(s) for s in doc["sets"]}


def manifest_json(sets: Iterable[DataSet]) -> str:
    """The manifest text: one line per file, so a change to the sets reads as a short diff."""
    sets = list(sets)
    doc = {"format": FORMAT, "version": VERSION, "sets": [{**s.to_json(), "files": f"@files {i}@"}
                                                          for i, s in enumerate(sets)]}
    text = json.dumps(doc, indent=2, ensure_ascii=False)
    for i, s in enumerate(sets):
        rows = ",\n".join(f"        {json.dumps(f, ensure_ascii=False)}" for f in s.to_json()["files"])
        text = text.replace(f'"@files {i}@"', f"[\n{rows}\n      ]")
    return text + "\n"


def named_sets(names: Iterable[str], sets: dict[str, DataSet] | None = None) -> list[DataSet]:
    """The named sets, or an InputError that lists the known ones."""
    sets = load_manifest() if sets is None else sets
    unknown = [n for n in names if n not in sets]
    if unknown:
        raise InputError(f"unknown data set(s) {', '.join(unknown)}; known: {', '.join(sets)} (kr-data list)")
    return [sets[n] for n in dict.fromkeys(names)]


def check_fetchable(dataset: DataSet, mirror: Path | None) -> None:
    """Refuse a mirror-only set without a mirror (asked before any set is fetched)."""
    if mirror is None and dataset.mirror_only:
        raise InputError(f"{dataset.name}: cannot be fetched from {dataset.repo}: {dataset.mirror_only}; "
                         f"copy it from an offline mirror with --from DIR")


def fetch(dataset: DataSet, dest: Path, mirror: Path | None = None, force: bool = False, base_url: str | None = None,
          timeout_s: float = TIMEOUT_S, progress: bool = False) -> Fetched:
    """Put DEST/NAME in place, every file checked against the manifest, or leave nothing.

    From `mirror` (DIR/NAME/...) every file is copied; from the network only the source files
    (a mirror-only set is refused). The set is built beside DEST/NAME and swapped in once all
    its files verify, so a failure leaves no partial set (and, with `force`, keeps the old one).
    """
    folder = dest / dataset.name
    if folder.exists() and not force:
        return Fetched(dataset.name, folder, "present")
    check_fetchable(dataset, mirror)
    chosen = dataset.files if mirror is not None else dataset.network_files()
    with atomic_folder(folder, overwrite=True) as tmp, \
            progress_bar(total=sum(f.size for f in chosen), desc=dataset.name, unit="B", unit_scale=True,
                         disable=not progress) as bar:
        for f in chosen:
            target = tmp / f.path
            target.parent.mkdir(parents=True, exist_ok=True)
            if mirror is not None:
                _copy(dataset, f, mirror / dataset.name / f.path, target, bar)
            else:
                _download(dataset, f, dataset.url(f, base_url), target, timeout_s, bar)
    left_out = tuple(f.path for f in dataset.files if f.kind != "source") if mirror is None else ()
    return Fetched(dataset.name, folder, "fetched", len(chosen), sum(f.size for f in chosen), left_out)


def _copy(dataset: DataSet, file: DataFile, origin: Path, target: Path, bar: tqdm) -> None:
    if not origin.is_file():
        raise InputError(f"{dataset.name}/{file.path}: not in the mirror ({origin} is missing)")
    with origin.open("rb") as fh:
        _write_verified(_chunks(fh), dataset, file, target, str(origin), bar)


def _download(dataset: DataSet, file: DataFile, url: str, target: Path, timeout_s: float, bar: tqdm) -> None:
    """urllib with a timeout; what arrives is checked like a mirror's copy."""
    try:
        with urllib.request.urlopen(url, timeout=timeout_s) as response:
            _write_verified(_chunks(response), dataset, file, target, url, bar)
    except urllib.error.HTTPError as exc:
        raise InputError(f"{dataset.name}/{file.path}: download failed ({url}: HTTP {exc.code} {exc.reason}); "
                         f"use --from DIR to copy it from an offline mirror") from None
    except (urllib.error.URLError, http.client.HTTPException, OSError) as exc:
        reason = exc.reason if isinstance(exc, urllib.error.URLError) else exc
        raise InputError(f"{dataset.name}/{file.path}: download failed ({url}: {reason}); check the network "
                         f"or use --from DIR to copy it from an offline mirror") from None


def _chunks(fh: BinaryIO) -> Iterator[bytes]:
    while chunk := fh.read(_CHUNK):
        yield chunk


def _write_verified(chunks: Iterable[bytes], dataset: DataSet, file: DataFile, target: Path, origin: str,
                    bar: tqdm) -> None:
    """Write to a temporary file, check size and SHA-256, and only then rename it to `target`.

    On a mismatch the temporary file is deleted and one line says which file failed and why.
    """
    digest, size = hashlib.sha256(), 0
    with atomic_path(target) as tmp:
        with tmp.open("wb") as out:
            for chunk in chunks:
                size += len(chunk)
                if size > file.size:
                    raise InputError(f"{dataset.name}/{file.path}: {origin} is larger than the manifest's "
                                     f"{file.size} bytes; not kept")
                digest.update(chunk)
                out.write(chunk)
                bar.update(len(chunk))
        if size != file.size:
            raise InputError(f"{dataset.name}/{file.path}: {origin} has {size} bytes, the manifest {file.size}; "
                             f"not kept")
        if digest.hexdigest() != file.sha256:
            raise InputError(f"{dataset.name}/{file.path}: SHA-256 of {origin} is {digest.hexdigest()[:16]}…, "
                             f"the manifest's {file.sha256[:16]}…; not kept")
