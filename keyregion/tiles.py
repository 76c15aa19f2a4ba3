"""A dictionary as a folder of tiles, so that kr-locate holds only the ground around it.

```
FOLDER/manifest.json      format, version, cell_m, the shared metadata and encoder (once), the tiles,
                          and in version 3 the descriptors' product-quantization codebook (once)
FOLDER/tiles/eI_nJ.json   a dictionary document (version 3, or 2) without `encoder` or codebook: the
                          identities whose centre lies in cell (I, J)
```

New folders are version 3 (product-quantized, keyregion/pq.py): the codebook, ~0.5 MB, is fitted
once on the whole dictionary's views (or is the version-3 file's own) and each tile holds only its
codes, a byte per 4 numbers, so the folder costs ~2 kB an identity against ~6 kB in version 2.
A merge encodes the new views with the folder's codebook and keeps every other code as it was.

Cells are `cell_m` squares of the dictionary's own local frame (`source.origin`, the frame all
its geometry is computed in), cell (I, J) covering east [I·cell_m, (I+1)·cell_m) and north
likewise. That frame, not UTM, because it is already every identity's metric frame (no zone
edges inside a city, no second projection to keep in step), and over the tens of km a city
spans its scale error (< 1e-5 at 25 km) moves no identity out of its cell by a centimetre.

Every tile is read through the dictionary's own guarded loader (`IdentityDictionary.from_bytes`),
its SHA-256 checked against the manifest first; the manifest's shared part is validated as a
dictionary without identities. A tile's `source` is the whole folder's when it was written, so
its detections' `flight` indexes a prefix of the manifest's flights (a merge rewrites only the
tiles it touches). Schema: `schemas/tiles.schema.json`; docs/FORMATS.md.
"""

from __future__ import annotations

import hashlib
import json
import math
import shutil
from collections import OrderedDict
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from functools import lru_cache
from importlib.resources import files
from pathlib import Path

import numpy as np

from .dictionary import (DictionaryError, Identity, IdentityDictionary, SchemaCheck, _enu, document_text, merge,
                         read_codebook, tile_document, utc_now, validate)
from .fileio import atomic_folder, read_json, write_json
from .pq import ProductQuantizer

FORMAT = "keyregion-tiled-dictionary"
VERSION = 1
TILE_VERSIONS = (2, 3)   # the tiles' format, one for a whole folder
TILE_VERSION = 3         # new folders': product-quantized, one codebook in the manifest (2: ~2× the folder)
MANIFEST = "manifest.json"
SCHEMA_RESOURCE = "schemas/tiles.schema.json"
CELL_M = 250.0       # default cell side: a parking lot or two, about a 300 ft frame's footprint and a half
CACHE_TILES = 16     # tiles kept loaded beyond those a region needs (least recently used go first)


def tile_id(cell: tuple[int, int]) -> str:
    return f"e{cell[0]}_n{cell[1]}"


def tile_file(cell: tuple[int, int]) -> str:
    return f"tiles/{tile_id(cell)}.json"


def cells_of(en: np.ndarray, cell_m: float) -> np.ndarray:
    """N×2 integer cells of N×2 local (e, n) points."""
    return np.floor(np.asarray(en, np.float64).reshape(-1, 2) / cell_m).astype(np.int64)


def cells_within(en: np.ndarray, radius_m: float, cell_m: float) -> set[tuple[int, int]]:
    """The cells whose square comes within `radius_m` of any of the N×2 points `en`."""
    out: set[tuple[int, int]] = set()
    for e, n in np.asarray(en, np.float64).reshape(-1, 2):
        for i in range(math.floor((e - radius_m) / cell_m), math.floor((e + radius_m) / cell_m) + 1):
            for j in range(math.floor((n - radius_m) / cell_m), math.floor((n + radius_m) / cell_m) + 1):
                de = max(i * cell_m - e, 0.0, e - (i + 1) * cell_m)
                dn = max(j * cell_m - n, 0.0, n - (j + 1) * cell_m)
                if math.hypot(de, dn) <= radius_m:
                    out.add((i, j))
    return out


@dataclass(frozen=True)
class Tile:
    """A manifest's entry for one tile file: where it is on the ground and what it holds."""

    cell: tuple[int, int]
    identities: int
    detections: int
    views: int          # encoded detections
    bytes: int
    sha256: str

    @property
    def id(self) -> str:
        return tile_id(self.cell)

    @property
    def file(self) -> str:
        return tile_file(self.cell)

    def to_json(self, cell_m: float) -> dict:
        i, j = self.cell
        return {"id": self.id, "cell": [i, j], "file": self.file,
                "bounds_en": [i * cell_m, j * cell_m, (i + 1) * cell_m, (j + 1) * cell_m],
                "identities": self.identities, "detections": self.detections, "views": self.views,
                "bytes": self.bytes, "sha256": self.sha256}


@dataclass(eq=False)
class TiledDictionary:
    """A tile folder: its manifest in memory, its tiles read on demand and kept in a small LRU cache.

    Offers what the localizer reads of an `IdentityDictionary` (`source`, `encoder`,
    `descriptor_dim`, `path`, `local_frame`, `centers_latlon`) and `region(ids)`, the identities
    of some tiles as one `IdentityDictionary`, in id order (the order kr-map writes them in, so a
    search over a region breaks ties as one over the untiled dictionary does). `reads` counts the
    tile files read, `loaded` names the tiles in memory.
    """

    path: Path
    cell_m: float
    source: dict
    detector: dict
    association: dict
    encoder: dict
    descriptor_dim: int
    next_id: int
    tiles: dict[str, Tile]
    dictionary_version: int = TILE_VERSION
    codebook: dict | None = None        # version 3: the product-quantization codebook block every tile's codes index
    created: str = field(default_factory=utc_now)
    cache_tiles: int = CACHE_TILES
    reads: int = field(default=0, init=False)
    _cache: OrderedDict[str, IdentityDictionary] = field(default_factory=OrderedDict, init=False, repr=False)

    # -- reading ------------------------------------------------------------------------------

    @classmethod
    def load(cls, path: str | Path, cache_tiles: int = CACHE_TILES) -> TiledDictionary:
        """The manifest of the tile folder `path`, checked (tiles are read later, each when needed)."""
        path = Path(path)
        manifest = path / MANIFEST
        if not manifest.is_file():
            raise DictionaryError(f"{path}: a folder without {MANIFEST}; a tile folder is made by kr-dict tile")
        doc = read_json(manifest, DictionaryError)
        try:
            _check_manifest(doc)
        except DictionaryError as exc:
            raise DictionaryError(f"{manifest}: {exc}") from None
        tiles = {t["id"]: Tile(tuple(t["cell"]), t["identities"], t["detections"], t["views"], t["bytes"],
                               t["sha256"]) for t in doc["tiles"]}
        return cls(path, float(doc["cell_m"]), doc["source"], doc["detector"], doc["association"], doc["encoder"],
                   int(doc["descriptor_dim"]), int(doc["next_id"]), tiles, doc["dictionary_version"],
                   doc.get("codebook"), doc["created"], cache_tiles)

    def tile(self, tile_id: str, keep: Iterable[str] = ()) -> IdentityDictionary:
        """One tile's identities (read, hash-checked and validated the first time, then cached; the
        least recently used beyond `cache_tiles`, other than `keep`, are let go)."""
        if tile_id in self._cache:
            self._cache.move_to_end(tile_id)
        else:
            self._cache[tile_id] = self._read(self.tiles[tile_id])
        self._trim({*keep, tile_id})
        return self._cache[tile_id]

    def _trim(self, keep: set[str]) -> None:
        excess = len(self._cache) - max(self.cache_tiles, len(keep))
        for old in [k for k in self._cache if k not in keep][: max(0, excess)]:
            del self._cache[old]

    def _read(self, tile: Tile) -> IdentityDictionary:
        where = self.path / tile.file
        try:
            data = where.read_bytes()
        except FileNotFoundError:
            raise DictionaryError(f"{where}: missing, but {MANIFEST} lists it; copy the whole folder again") from None
        except OSError as exc:
            raise DictionaryError(f"{where}: cannot read ({exc.strerror})") from None
        if hashlib.sha256(data).hexdigest() != tile.sha256:
            raise DictionaryError(f"{where}: not the file {MANIFEST} lists (its SHA-256 differs: damaged, edited or "
                                  "from another folder); copy the whole folder again, or re-tile with kr-dict tile")
        shared = {"version": self.dictionary_version, "encoder": self.encoder, "codebook": self.codebook}
        dictionary = IdentityDictionary.from_bytes(data, where, shared)
        self.reads += 1
        frame = self.local_frame()
        problem = None
        flights = _flights(dictionary.source)
        if flights != _flights(self.source)[:len(flights)]:
            problem = "its flights are not the manifest's (a tile of another folder?)"
        elif (len(dictionary.identities), sum(len(i.detections) for i in dictionary.identities)) != \
                (tile.identities, tile.detections):
            problem = f"holds other identities or detections than {MANIFEST} counts"
        elif dictionary.identities:
            cells = cells_of(_enu(frame, dictionary), self.cell_m)
            outside = np.flatnonzero((cells != np.array(tile.cell)).any(axis=1))
            if outside.size:
                problem = f"identity {dictionary.identities[outside[0]].id}'s centre lies outside the tile's cell"
        if problem is None and any(i.id >= self.next_id for i in dictionary.identities):
            problem = f"an identity id is not below the manifest's next_id {self.next_id}"
        if problem is not None:
            raise DictionaryError(f"{where}: {problem}; re-tile the dictionary with kr-dict tile")
        return dictionary

    @property
    def loaded(self) -> list[str]:
        return list(self._cache)

    sources = IdentityDictionary.sources            # of `source`, as a dictionary's
    local_frame = IdentityDictionary.local_frame

    def ids_near(self, en: tuple[float, float], radius_m: float) -> list[str]:
        """The tiles whose cell comes within `radius_m` of `en`: all the identities within it."""
        return sorted(tile_id(c) for c in cells_within(np.asarray(en), radius_m, self.cell_m)
                      if tile_id(c) in self.tiles)

    def region(self, tile_ids: Iterable[str], codes: bool = False) -> IdentityDictionary:
        """The identities of these tiles as one dictionary, in id order, with the folder's metadata;
        `codes` (version 3): holding the tiles' codes, to be written again as they are (a merge, a re-tile)."""
        tile_ids = list(tile_ids)
        identities = [x for t in tile_ids for x in self.tile(t, keep=tile_ids).identities]
        ids = [x.id for x in identities]
        if len(set(ids)) != len(ids):
            twice = next(i for i in ids if ids.count(i) > 1)
            raise DictionaryError(f"{self.path}: identity {twice} is in two tiles; re-tile the dictionary with "
                                  "kr-dict tile")
        region = IdentityDictionary(self.source, self.detector, self.association, self.encoder,
                                    sorted(identities, key=lambda x: x.id), self.created, self.descriptor_dim)
        region.path, region.file_version = self.path, self.dictionary_version
        if codes and self.codebook is not None:
            known = {}
            for t in tile_ids:
                known.update(self.tile(t, keep=tile_ids).quantized()[1])
            region.keep_codes(self.codebook, known)
        return region

    @property
    def quantizer(self) -> ProductQuantizer | None:
        """Version 3: the codebook every tile's codes index (a merge encodes new views with it)."""
        return None if self.codebook is None else read_codebook(self.codebook, self.descriptor_dim, "codebook", 0)

    def whole(self) -> IdentityDictionary:
        """Every tile as one dictionary (kr-dict info, validate and merge; not kr-locate)."""
        region = self.region(self.tiles, codes=True)
        region.file_bytes = self.bytes
        return region

    def centers_latlon(self) -> np.ndarray:
        """N×2 [lat, lon] of every identity (a track's picture): the loaded tiles' and, read past the
        cache, the others'."""
        parts = [(self._cache[k] if k in self._cache else self._read(t)).centers_latlon()
                 for k, t in self.tiles.items()]
        return np.concatenate(parts) if parts else np.zeros((0, 2))

    @property
    def bytes(self) -> int:
        """The folder's size: the manifest and the tiles."""
        return (self.path / MANIFEST).stat().st_size + sum(t.bytes for t in self.tiles.values())

    @property
    def views(self) -> int:
        return sum(t.views for t in self.tiles.values())

    def manifest(self) -> dict:
        return {"format": FORMAT, "version": VERSION, "created": self.created, "cell_m": self.cell_m,
                "grid": "local", "dictionary_version": self.dictionary_version, "source": self.source,
                "detector": self.detector, "association": self.association, "encoder": self.encoder,
                **({"codebook": self.codebook} if self.codebook is not None else {}),
                "descriptor_dim": self.descriptor_dim, "next_id": self.next_id,
                "identities": sum(t.identities for t in self.tiles.values()),
                "detections": sum(t.detections for t in self.tiles.values()), "views": self.views,
                "tiles": [t.to_json(self.cell_m) for t in self.tiles.values()]}


def load_dictionary(path: str | Path) -> IdentityDictionary | TiledDictionary:
    """A dictionary file, or a tile folder (its manifest; tiles read when needed)."""
    return TiledDictionary.load(path) if Path(path).is_dir() else IdentityDictionary.load(path)


def whole(dictionary: IdentityDictionary | TiledDictionary) -> IdentityDictionary:
    """A dictionary or every tile of a folder as one dictionary."""
    return dictionary.whole() if isinstance(dictionary, TiledDictionary) else dictionary


# -- writing ----------------------------------------------------------------------------------


def write_tiles(dictionary: IdentityDictionary, out: str | Path, cell_m: float = CELL_M, overwrite: bool = False,
                next_id: int | None = None, kept: TiledDictionary | None = None, rewritten: Iterable[str] = (),
                version: int = TILE_VERSION, known: dict[bytes, np.ndarray] | None = None) -> TiledDictionary:
    """Split `dictionary`'s identities by the cell of their centre into a tile folder at `out`,
    written as a whole (staged beside it, swapped in when complete). `kept`: a folder whose
    tiles other than `rewritten` are copied in as they are (a merge's untouched ground); their
    ids must not be `dictionary`'s; its version and codebook are the new folder's. `version` 3:
    one codebook for every tile (a version-3 dictionary's own, else fitted on its views); `known`:
    codes to keep, by the bytes of the view they decode to (`IdentityDictionary.quantized`)."""
    if not cell_m > 0 or not math.isfinite(cell_m):
        raise DictionaryError(f"cell size {cell_m} m must be a positive number")
    if version not in TILE_VERSIONS:
        raise DictionaryError(f"tile format version {version}: tiles are version {' or '.join(map(str, TILE_VERSIONS))}")
    carried = {} if kept is None else {k: t for k, t in kept.tiles.items() if k not in set(rewritten)}
    if not dictionary.identities and not carried:
        raise DictionaryError(f"{dictionary.path or 'the dictionary'}: no identities to tile")
    groups: dict[tuple[int, int], list[Identity]] = {}
    if dictionary.identities:
        lat, lon = np.array([[round(float(v), 8) for v in i.center_latlon] for i in dictionary.identities]).T
        en = np.column_stack(dictionary.local_frame().to_enu(lat, lon))   # as the tile will hold it (8 decimals)
        for cell, identity in zip(map(tuple, cells_of(en, cell_m).tolist()), dictionary.identities, strict=True):
            groups.setdefault(cell, []).append(identity)
    clash = sorted({tile_id(c) for c in groups} & set(carried))
    if clash:
        raise ValueError(f"tiles {', '.join(clash)} are both kept and rewritten")
    version, quantizer, codebook, known = _codebook(dictionary, version, kept, dict(known or {}))
    ids = max((x.id for x in dictionary.identities), default=-1) + 1
    next_id = max(ids, next_id or 0)
    with atomic_folder(out, overwrite) as tmp:
        (tmp / "tiles").mkdir()
        tiles = dict(carried)
        for tile in carried.values():
            shutil.copyfile(kept.path / tile.file, tmp / tile.file)
        for cell, identities in groups.items():
            part = IdentityDictionary(dictionary.source, dictionary.detector, dictionary.association,
                                      dictionary.encoder, identities, dictionary.created, dictionary.descriptor_dim)
            doc = part.to_json(version, quantizer, known)
            validate(doc)
            codebook = doc["descriptors"]["codebook"] if version == 3 and codebook is None else codebook
            data = document_text(tile_document(doc)).encode("utf-8")
            (tmp / tile_file(cell)).write_bytes(data)
            tiles[tile_id(cell)] = Tile(cell, len(identities), sum(len(x.detections) for x in identities),
                                        sum(d.descriptor is not None for x in identities for d in x.detections),
                                        len(data), hashlib.sha256(data).hexdigest())
        tiled = TiledDictionary(Path(out), float(cell_m), dictionary.source, dictionary.detector,
                                dictionary.association, dictionary.encoder, dictionary.descriptor_dim, next_id,
                                dict(sorted(tiles.items(), key=lambda kv: kv[1].cell)), version, codebook,
                                dictionary.created)
        write_json(tmp / MANIFEST, tiled.manifest())
    return tiled


def _codebook(dictionary: IdentityDictionary, version: int, kept: TiledDictionary | None,
              known: dict[bytes, np.ndarray]) -> tuple[int, ProductQuantizer | None, dict | None, dict]:
    """The new folder's version, the codebook to encode its tiles' views with (and its block, where
    one is written already) and the codes to keep: a kept folder's, a version-3 dictionary's own,
    or (None) one fitted on the dictionary's views by its first tile."""
    if kept is not None:
        return kept.dictionary_version, kept.quantizer, kept.codebook, known
    if version == 2:
        return 2, None, None, known
    quantized = dictionary.quantized()
    if quantized is not None:
        return 3, quantized[0], None, {**quantized[1], **known}
    views = dictionary.descriptors()[0]
    return 3, ProductQuantizer.fit(views) if len(views) else None, None, known


def merge_into_tiles(tiled: TiledDictionary, other: IdentityDictionary, out: str | Path, distance_m: float = 1.5,
                     overwrite: bool = False) -> tuple[TiledDictionary, IdentityDictionary, list[str]]:
    """Merge a flight's dictionary into a tile folder, written at `out`: `merge` (mutual nearest
    ground centres within `distance_m`: one car, one identity) over the tiles within `distance_m`
    of `other`'s identities, which alone can hold a partner; those are re-tiled with `other`'s
    identities (version 3: the new views encoded with the folder's codebook, the others' codes
    kept), and the other tiles are copied as they are. Returns (the new folder, the merged region,
    the tiles it replaced)."""
    if not distance_m > 0:
        raise DictionaryError(f"merge distance {distance_m} m must be > 0")
    touched = sorted(tile_id(c) for c in cells_within(_enu(tiled.local_frame(), other), distance_m, tiled.cell_m)
                     if tile_id(c) in tiled.tiles) if other.identities else []
    region = tiled.region(touched, codes=True)
    merged = merge(region, other, distance_m, first_new_id=tiled.next_id)
    quantized = region.quantized()
    new = write_tiles(merged, out, tiled.cell_m, overwrite, tiled.next_id, kept=tiled, rewritten=touched,
                      known=None if quantized is None else quantized[1])
    return new, merged, touched


def check_tiles(tiled: TiledDictionary) -> Iterator[str]:
    """Read every tile (one at a time, past the cache): the tile ids, as each passes."""
    seen: set[int] = set()
    for k, tile in tiled.tiles.items():
        dictionary = tiled._read(tile)
        ids = {x.id for x in dictionary.identities}
        if ids & seen:
            raise DictionaryError(f"{tiled.path / tile.file}: identity {min(ids & seen)} is also in another tile; "
                                  "re-tile the dictionary with kr-dict tile")
        seen |= ids
        yield k


# -- the manifest -----------------------------------------------------------------------------


@lru_cache(maxsize=1)
def schema() -> dict:
    """The published JSON Schema (Draft 2020-12) of a tile folder's manifest."""
    return json.loads(files("keyregion").joinpath(SCHEMA_RESOURCE).read_text(encoding="utf-8"))


@lru_cache(maxsize=1)
def _manifest_check() -> SchemaCheck:
    return SchemaCheck(schema())


def _check_manifest(doc: object) -> None:
    """The schema, the shared part as a dictionary without identities (the dictionary's own rules),
    then what neither says: ids, files and bounds that follow from the cells, totals that add up."""
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        found = doc.get("format") if isinstance(doc, dict) else None
        raise DictionaryError(f"not a keyregion tile manifest (format {found!r}, expected {FORMAT!r})")
    if isinstance(doc.get("version"), int) and doc["version"] > VERSION:
        raise DictionaryError(f"version: {doc['version']} is newer than this keyregion reads ({VERSION}): "
                              "upgrade keyregion")
    _manifest_check().check(doc)
    shared = IdentityDictionary(doc["source"], doc["detector"], doc["association"], doc["encoder"], [],
                                doc["created"], doc["descriptor_dim"])
    validate(shared.to_json())
    if doc["dictionary_version"] == 3:
        read_codebook(doc["codebook"], doc["descriptor_dim"], "codebook", doc["views"])
    cell_m, seen = float(doc["cell_m"]), set()
    for k, t in enumerate(doc["tiles"]):
        cell = tuple(t["cell"])
        i, j = cell
        expected = {"id": tile_id(cell), "file": tile_file(cell),
                    "bounds_en": [i * cell_m, j * cell_m, (i + 1) * cell_m, (j + 1) * cell_m]}
        for key, value in expected.items():
            if t[key] != value:
                raise DictionaryError(f"tiles[{k}].{key}: {t[key]!r}, but cell {list(cell)} makes it {value!r}")
        if cell in seen:
            raise DictionaryError(f"tiles[{k}]: cell {list(cell)} is listed twice")
        seen.add(cell)
        if t["views"] > t["detections"]:
            raise DictionaryError(f"tiles[{k}].views: {t['views']} is more than its {t['detections']} detections")
    for key in ("identities", "detections", "views"):
        total = sum(t[key] for t in doc["tiles"])
        if doc[key] != total:
            raise DictionaryError(f"{key}: {doc[key]}, but the tiles hold {total}")
    if doc["next_id"] < doc["identities"]:
        raise DictionaryError(f"next_id: {doc['next_id']} is below the {doc['identities']} identities' count")


def _flights(source: dict) -> list[dict]:
    """A source's flights, each without `merged_from` (a tile written before a merge has fewer)."""
    return [{k: v for k, v in source.items() if k != "merged_from"}, *source.get("merged_from", [])]
