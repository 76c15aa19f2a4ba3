"""The identity dictionary: what a mapping flight leaves behind for later flights to localize with.

One self-contained JSON file (DESIGN.md §4; schema in `schemas/dictionary.schema.json`): the
parked cars seen (identities), where each sits on the ground, every detection of it with its
descriptor, and the encoder state that made the descriptors, so another machine encodes new
crops the same way. It is read as data only; nothing is ever unpickled.

Version 2 (written) keeps the descriptors, nine tenths of a version-1 file (read, and written on
request), as one float16 array inside the JSON: zlib-compressed, base64, SHA-256-checked, decoded
with `numpy.frombuffer`. Each encoded detection names its row, in file order. Version 3 (read, and
written on request) keeps them product-quantized (keyregion/pq.py): a byte per 4 numbers, with
the codebook fitted on the file's own views beside them, both arrays stored as version 2 stores
its one. The codebook is ~0.5 MB, so a version-3 file is half a version-2 one at Flight Path #1's
748 identities and ~2 kB an identity only beyond a few thousand; a tile folder (keyregion/tiles.py)
holds one codebook for all its tiles, which is where version 3 is written by default.

Merged dictionaries keep their first flight in `source` and the others, in order, in
`source.merged_from`; each detection's `flight` indexes `[source, *source.merged_from]`, so a
single-flight dictionary is simply the case with no `merged_from` and every `flight` 0.
"""

from __future__ import annotations

import base64
import copy
import hashlib
import itertools
import json
import math
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field, replace
from datetime import datetime, timezone
from functools import lru_cache
from importlib.resources import files
from pathlib import Path
from typing import Any

import jsonschema_rs
import numpy as np
from jsonschema import Draft202012Validator, ValidationError
from scipy.spatial import cKDTree
from shapely.geometry import MultiPoint, Point, Polygon

from .errors import InputError
from .fileio import atomic_open, read_untrusted
from .formats import ENCODER_FORMAT, ENCODER_VERSIONS, ENCODER_VERSIONS_TEXT
from .geo import LocalFrame
from .pq import CODEBOOK_DTYPE, ProductQuantizer
from .text import loads_json

FORMAT = "keyregion-identity-dictionary"
VERSION = 2                # written by default: exact to float16 (3, on request and in tile folders: lossy, ~half)
VERSIONS = (1, 2, 3)       # read, and written on request
_VERSIONS_TEXT = ", ".join(map(str, VERSIONS[:-1])) + f" or {VERSIONS[-1]}"
SCHEMA_RESOURCE = "schemas/dictionary.schema.json"
DESCRIPTOR_DTYPE = "<f2"   # version 2: float16, 11 significant bits: a cosine of unit rows moves by < 1e-3
CODE_DTYPE = "|u1"         # version 3: a product-quantization code a slice (the codebook: CODEBOOK_DTYPE)
ENCODER_DTYPE = "<f4"      # encoder version 2's fitted matrices: float32, as the encoder computes
MATRICES = {"mean": 1, "unmixing": 2, "words": 2}   # an encoder layer's fitted matrices, and their dimensions
MAX_ENCODER_NUMBERS = 1 << 24                       # per matrix: checked before a block is inflated
DESCRIPTOR_DECIMALS = 6    # version 1: ≤ 5e-7 per number, so a cosine moves by < 2e-5 (~7 kB per 960)
NORM_TOLERANCE = 1e-3      # descriptors are L2-normalised; rounding moves the norm by ~1e-5
CENTRE_TOLERANCE_M = 0.5   # how far outside its quad an identity's centre may sit
MIN_SIDE_M = 0.01          # shorter quad sides mean repeated corners


class DictionaryError(InputError):
    """An identity dictionary that cannot be used; the message names the first problem and where it is."""


def utc_now() -> str:
    """ISO-8601 UTC, to the second: when a dictionary was made."""
    return datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")


@dataclass(frozen=True, eq=False)
class DetectionRecord:
    """One sighting of an identity: the frame, its image box and the crop's descriptor.

    Only some sightings of an identity are encoded (kr-map's `views_per_identity`, spread over
    the flight); the others have `descriptor` None and no `descriptor` key in the file.
    `flight` is 0 except in merged dictionaries (index into `IdentityDictionary.sources`).
    Compare records through `to_json()`: the descriptor is an array.
    """

    frame: int
    bbox_xyxy: tuple[float, float, float, float]
    score: float
    descriptor: np.ndarray | None = None   # (descriptor_dim,) float32, L2-normalised
    flight: int = 0

    def __post_init__(self) -> None:
        if self.descriptor is not None and (np.ndim(self.descriptor) != 1 or np.size(self.descriptor) == 0):
            raise ValueError(f"frame {self.frame}: a descriptor must be 1-D, got {np.shape(self.descriptor)}")

    def to_json(self, row: int | None = None) -> dict:
        """As a file holds it: `flight` only when not 0; the descriptor as `row` of the file's
        `descriptors` block (versions 2 and 3) or, without a row, as its numbers (version 1)."""
        doc = {"flight": int(self.flight)} if self.flight else {}
        doc.update(frame=int(self.frame), bbox_xyxy=[round(float(v), 2) for v in self.bbox_xyxy],
                   score=round(float(self.score), 4))
        if self.descriptor is not None:
            doc["descriptor"] = row if row is not None else [round(v, DESCRIPTOR_DECIMALS) or 0
                                                             for v in np.asarray(self.descriptor).tolist()]
        return doc

    @classmethod
    def from_json(cls, d: dict, descriptor: np.ndarray | None = None) -> DetectionRecord:
        """`descriptor`: the vector the file's `descriptor` stands for (the file's own numbers are read by `load`)."""
        x1, y1, x2, y2 = (float(v) for v in d["bbox_xyxy"])
        return cls(int(d["frame"]), (x1, y1, x2, y2), float(d["score"]), descriptor, int(d.get("flight", 0)))


@dataclass(frozen=True, eq=False)
class Identity:
    """One parked car on the ground: its quadrilateral, metric size, long-axis heading and sightings."""

    id: int
    center_latlon: tuple[float, float]
    corners_latlon: np.ndarray    # 4×2 [lat, lon], in ring order
    length_m: float
    width_m: float
    heading_deg: float            # long axis, clockwise from north, [0, 180)
    detections: list[DetectionRecord] = field(default_factory=list)

    def to_json(self, rows: Iterator[int] | None = None) -> dict:
        """`rows` numbers the encoded detections' descriptors (versions 2, 3); without it they are written out."""
        lat, lon = self.center_latlon
        return {"id": int(self.id), "center": {"lat": round(float(lat), 8), "lon": round(float(lon), 8)},
                "corners": [[round(float(a), 8), round(float(b), 8)] for a, b in np.asarray(self.corners_latlon)],
                "length_m": round(float(self.length_m), 3), "width_m": round(float(self.width_m), 3),
                "heading_deg": round(float(self.heading_deg) % 180.0, 2) % 180.0,
                "detections": [d.to_json(next(rows) if rows is not None and d.descriptor is not None else None)
                               for d in self.detections]}

    @classmethod
    def from_json(cls, d: dict, descriptors: Iterator[np.ndarray]) -> Identity:
        """`descriptors`: the file's descriptors in file order; each encoded detection takes the next."""
        return cls(int(d["id"]), (float(d["center"]["lat"]), float(d["center"]["lon"])),
                   np.asarray(d["corners"], np.float64), float(d["length_m"]), float(d["width_m"]),
                   float(d["heading_deg"]),
                   [DetectionRecord.from_json(x, next(descriptors) if "descriptor" in x else None)
                    for x in d["detections"]])


@dataclass(eq=False)
class IdentityDictionary:
    """A mapping flight's identities and the encoder of their descriptors (DESIGN.md §4).

    `descriptor_dim` defaults to the length of the first descriptor. `path`, `file_bytes` and
    `file_version` are set by `load` (they are not part of the document). Compare dictionaries
    through `to_json()`.
    """

    source: dict
    detector: dict
    association: dict
    encoder: dict
    identities: list[Identity]
    created: str = field(default_factory=utc_now)
    descriptor_dim: int | None = None
    path: Path | None = field(default=None, init=False, repr=False)
    file_bytes: int | None = field(default=None, init=False, repr=False)
    file_version: int | None = field(default=None, init=False, repr=False)
    # a version-3 file's descriptors as decoded and its `descriptors` block: written back as they were while the
    # descriptors are unchanged (re-encoding decoded views moves ~10 % of their codes: round trips would drift)
    _quantized: tuple[np.ndarray, dict] | None = field(default=None, init=False, repr=False)

    def __post_init__(self) -> None:
        if self.descriptor_dim is None:
            first = next((d for i in self.identities for d in i.detections if d.descriptor is not None), None)
            if first is None:
                raise DictionaryError("descriptor_dim is needed for a dictionary without detections")
            self.descriptor_dim = int(np.asarray(first.descriptor).size)

    # -- JSON -------------------------------------------------------------------------------

    def to_json(self, version: int = VERSION, quantizer: ProductQuantizer | None = None,
                known: dict[bytes, np.ndarray] | None = None) -> dict:
        """The document in format `version`, numbers rounded as written (a second round trip changes nothing).
        Version 3: `quantizer`, a codebook to encode with (a tile folder's, shared by its tiles) instead of one
        fitted on these views; `known`, codes by the bytes of the view they decode to, kept as they are."""
        if version not in VERSIONS:
            raise DictionaryError(f"format version {version}: this keyregion writes {_VERSIONS_TEXT}")
        rows = itertools.count() if version > 1 else None
        doc = {"format": FORMAT, "version": version, "created": self.created, "source": _plain(self.source),
               "detector": _plain(self.detector), "association": _plain(self.association),
               "encoder": self.encoder, "descriptor_dim": int(self.descriptor_dim),
               "identities": [i.to_json(rows) for i in self.identities]}
        if version == 2:
            doc["descriptors"] = _encode_array(self.descriptors()[0], DESCRIPTOR_DTYPE)
        elif version == 3:
            doc["descriptors"] = self._quantized_block(doc["identities"], quantizer, known or {})
        return doc

    def _quantized_block(self, identities: list[dict], quantizer: ProductQuantizer | None,
                         known: dict[bytes, np.ndarray]) -> dict:
        """Version 3's `descriptors` (`identities`: as the document has them): the codebook, fitted on
        these views unless given, and their codes. The views are checked first: their codes cannot show a NaN."""
        views = _unit_rows(self.descriptors()[0], [where for where, _ in _encoded(identities)])
        if quantizer is None and self._quantized is not None and np.array_equal(self._quantized[0], views):
            return self._quantized[1]
        if quantizer is None and len(views):
            quantizer = ProductQuantizer.fit(views)
        if quantizer is None:
            subspaces = ProductQuantizer.subspaces_for(int(self.descriptor_dim))
            codebook = np.zeros((subspaces, 0, int(self.descriptor_dim) // subspaces))
            codes = np.zeros((0, subspaces))
        else:
            codebook, codes = quantizer.centroids, np.zeros((len(views), quantizer.subspaces), np.uint8)
            kept = [known.get(view.tobytes()) for view in views]
            fresh = [k for k, code in enumerate(kept) if code is None]
            codes[fresh] = quantizer.encode(views[fresh])
            for k, code in enumerate(kept):
                if code is not None:
                    codes[k] = code
        return {"quantizer": "product", "codebook": _encode_array(codebook, CODEBOOK_DTYPE),
                "codes": _encode_array(codes, CODE_DTYPE)}

    def keep_codes(self, codebook: dict, known: dict[bytes, np.ndarray]) -> None:
        """Version 3: hold these views' codes (`known`, by the bytes of the view each decodes to) against
        `codebook` (a block) as a version-3 file read holds them: `quantized` gives them back, and a
        version-3 file is written with them as they are."""
        views = self.descriptors()[0]
        codes = np.array([known[v.tobytes()] for v in views], np.uint8).reshape(len(views), codebook["shape"][0])
        self._quantized = (views, {"quantizer": "product", "codebook": codebook, "codes": _encode_array(codes, CODE_DTYPE)})

    def quantized(self) -> tuple[ProductQuantizer, dict[bytes, np.ndarray]] | None:
        """A version-3 file's codebook, and its codes by the bytes of the view each decodes to (to write
        them again as they were: re-encoding a decoded view moves ~10 % of its codes, so round trips
        would drift); None for other versions, or once the descriptors changed."""
        if self._quantized is None or not np.array_equal(self._quantized[0], self.descriptors()[0]):
            return None
        views, block = self._quantized
        quantizer = read_codebook(block["codebook"], int(self.descriptor_dim), "descriptors.codebook", len(views))
        codes = _decode_array(block["codes"], "descriptors.codes", [len(views), quantizer.subspaces], CODE_DTYPE, "")
        return quantizer, {v.tobytes(): c for v, c in zip(views, codes, strict=True)}

    @classmethod
    def from_json(cls, doc: Any, encoder_checked: bool = False) -> IdentityDictionary:
        """Build from a parsed document, after `validate` (so a bad one never gets half-used);
        `encoder_checked`: its encoder was validated already (a tile's, with its folder's manifest)."""
        views = _validated(doc, encoder_checked)
        rows = iter(views)
        dictionary = cls(doc["source"], doc["detector"], doc["association"], doc["encoder"],
                         [Identity.from_json(i, rows) for i in doc["identities"]], doc["created"],
                         int(doc["descriptor_dim"]))
        dictionary.file_version = doc["version"]
        if doc["version"] == 3:
            dictionary._quantized = (views, doc["descriptors"])
        return dictionary

    def to_text(self, version: int = VERSION) -> str:
        """The file's text, validated: one line per top-level key and per identity (versions 2 and 3:
        the descriptors, the last line), so `grep`, `wc -l` and diffs work."""
        doc = self.to_json(version)
        validate(doc)
        return document_text(doc)

    def save(self, path: str | Path, overwrite: bool = False, version: int = VERSION) -> Path:
        """Validate, then write atomically: an existing file is replaced only with `overwrite` and only whole.
        `version` 1 is for keyregion releases that read only it (a file three times the size)."""
        try:
            text = self.to_text(version)
        except DictionaryError as exc:
            raise DictionaryError(f"not saving {path}: {exc}") from None
        with atomic_open(path, "w", overwrite=overwrite, encoding="utf-8") as fh:
            fh.write(text)
        return Path(path)

    @classmethod
    def load(cls, path: str | Path) -> IdentityDictionary:
        """Read a dictionary file as JSON data (never pickle); any problem is one DictionaryError line."""
        path = Path(path)
        return cls.from_bytes(read_untrusted(path, DictionaryError, "an identity dictionary .json file"), path)

    @classmethod
    def from_bytes(cls, data: bytes, path: str | Path, shared: dict | None = None) -> IdentityDictionary:
        """A dictionary file's bytes, read from `path`, as `load` reads them. `shared`: what a tile's
        folder holds once for its tiles (keyregion/tiles.py, validated with its manifest): their `version`,
        the `encoder` and, in version 3, the `codebook` of the descriptors, put in before the rest is validated."""
        try:
            doc = _parse(data)
            if shared is not None and isinstance(doc, dict):
                doc = _with_shared(doc, shared)
            dictionary = cls.from_json(doc, encoder_checked=shared is not None)
        except DictionaryError as exc:
            raise DictionaryError(f"{path}: {exc}") from None
        dictionary.path, dictionary.file_bytes = Path(path), len(data)
        return dictionary

    # -- queries ----------------------------------------------------------------------------

    @property
    def sources(self) -> list[dict]:
        """Every mapping flight, in the order detections' `flight` indexes them."""
        return [self.source, *self.source.get("merged_from", [])]

    def local_frame(self) -> LocalFrame:
        """The metric frame all of this dictionary's geometry is computed in."""
        origin = self.source["origin"]
        return LocalFrame(float(origin["lat"]), float(origin["lon"]))

    def centers_latlon(self) -> np.ndarray:
        """N×2 [lat, lon] of the identities, in list order."""
        return np.array([i.center_latlon for i in self.identities], np.float64).reshape(-1, 2)

    def descriptors(self) -> tuple[np.ndarray, np.ndarray]:
        """(N×D float32 descriptors of the encoded detections, N indices into `identities`): the k-NN index."""
        rows = [d.descriptor for i in self.identities for d in i.detections if d.descriptor is not None]
        owners = np.array([k for k, i in enumerate(self.identities) for d in i.detections
                           if d.descriptor is not None], np.int64)
        if not rows:
            return np.zeros((0, self.descriptor_dim), np.float32), owners
        return np.vstack(rows).astype(np.float32, copy=False), owners

    def summary(self) -> dict:
        """What `kr-dict info` reports (and `--json` prints)."""
        n_ident = len(self.identities)
        n_det = sum(len(i.detections) for i in self.identities)
        frame = self.local_frame()
        corners = np.concatenate([np.asarray(i.corners_latlon) for i in self.identities]) if n_ident else None
        area = extent = None
        if corners is not None:
            e, n = frame.to_enu(corners[:, 0], corners[:, 1])
            area = round(MultiPoint(np.column_stack([e, n])).convex_hull.area, 1)
            extent = [round(float(np.ptp(e)), 1), round(float(np.ptp(n)), 1)]
        summary = {
            "created": self.created, "flight": self.source["flight"], "flights": len(self.sources),
            "frames": sum(s["frames"] for s in self.sources),
            "registered_frames": sum(s["registered_frames"] for s in self.sources),
            "georef": self.source["georef"], "identities": n_ident, "detections": n_det,
            "avg_detections": round(n_det / n_ident, 2) if n_ident else 0.0,
            "max_detections": max((len(i.detections) for i in self.identities), default=0),
            "descriptor_dim": int(self.descriptor_dim), "encoder": self.encoder["backbone"]["id"],
            "encoder_layers": list(self.encoder["layers"]), "detector": self.detector["name"],
            "iou_threshold": self.association["iou_threshold"], "area_m2": area, "extent_m": extent,
        }
        if self.path is not None:
            summary.update(path=str(self.path), version=self.file_version, bytes=self.file_bytes,
                           bytes_per_identity=round(self.file_bytes / n_ident) if n_ident else None,
                           bytes_per_detection=round(self.file_bytes / n_det) if n_det else None)
        return summary


# -- geometry ---------------------------------------------------------------------------------


def rectangle_latlon(frame: LocalFrame, center_latlon: tuple[float, float], length_m: float, width_m: float,
                     heading_deg: float) -> np.ndarray:
    """4×2 [lat, lon] corners (ring order) of a car-sized rectangle, its long axis at `heading_deg`."""
    e0, n0 = frame.to_enu(*center_latlon)
    h = math.radians(heading_deg)
    along, across = np.array([math.sin(h), math.cos(h)]), np.array([math.cos(h), -math.sin(h)])
    signs = np.array([(1, -1), (1, 1), (-1, 1), (-1, -1)], np.float64)
    en = np.array([e0, n0]) + (signs[:, :1] * length_m / 2) * along + (signs[:, 1:] * width_m / 2) * across
    lat, lon = frame.to_latlon(en[:, 0], en[:, 1])
    return np.column_stack([lat, lon])


# -- merging ----------------------------------------------------------------------------------


def merge(a: IdentityDictionary, b: IdentityDictionary, distance_m: float = 1.5,
          first_new_id: int | None = None) -> IdentityDictionary:
    """Join two mapping flights over overlapping ground into one dictionary.

    Identities whose ground centres are mutual nearest neighbours within `distance_m` (in
    `a`'s local frame) become one: detections concatenated, centre, size and heading the
    detection-weighted means, the quad rebuilt as that rectangle. `a`'s ids are kept; `b`'s
    other identities follow with new ids, from `first_new_id` (default: after `a`'s; a tile
    folder's `a` is some of its tiles, and its ids go on from the whole folder's). `b`'s flights
    are appended to `source.merged_from`.
    """
    if not distance_m > 0:
        raise DictionaryError(f"merge distance {distance_m} m must be > 0")
    _require_same_encoder(a, b)
    frame = a.local_frame()
    pairs = _mutual_nearest(_enu(frame, a), _enu(frame, b), distance_m)
    offset = len(a.sources)

    def moved(identity: Identity, **changes: Any) -> Identity:
        shifted = [replace(d, flight=d.flight + offset) for d in identity.detections]
        return replace(identity, detections=shifted, **changes)

    identities = [replace(x, detections=list(x.detections)) if k not in pairs
                  else _join(frame, x, moved(b.identities[pairs[k]])) for k, x in enumerate(a.identities)]
    next_id = max((x.id for x in a.identities), default=-1) + 1 if first_new_id is None else first_new_id
    joined = set(pairs.values())
    rest = [y for k, y in enumerate(b.identities) if k not in joined]
    identities += [moved(y, id=next_id + k) for k, y in enumerate(rest)]
    b_own = {k: v for k, v in b.source.items() if k != "merged_from"}
    source = {**a.source, "merged_from": [*a.source.get("merged_from", []), b_own, *b.source.get("merged_from", [])]}
    return IdentityDictionary(copy.deepcopy(source), copy.deepcopy(a.detector),
                              {**a.association, "merge_distance_m": float(distance_m)}, a.encoder, identities,
                              descriptor_dim=a.descriptor_dim)


def _require_same_encoder(a: IdentityDictionary, b: IdentityDictionary) -> None:
    if _fitted(a.encoder) == _fitted(b.encoder):
        return
    ba, bb = a.encoder.get("backbone", {}), b.encoder.get("backbone", {})
    if ba.get("weights_sha256") != bb.get("weights_sha256"):
        why = f"their encoders use different backbones ({ba.get('id')} vs {bb.get('id')})"
    elif a.encoder.get("params") != b.encoder.get("params"):
        why = "their encoders have different parameters"
    else:
        why = "their encoders were fitted on different crops"
    first, second = a.path or "the first dictionary", b.path or "the second"
    raise DictionaryError(f"cannot merge: {why}, so their descriptors are not comparable; build {second} with "
                          f"{first}'s encoder (kr-map FLIGHT ... --encoder-from {first})")


def _enu(frame: LocalFrame, d: IdentityDictionary) -> np.ndarray:
    centres = d.centers_latlon()
    return np.column_stack(frame.to_enu(centres[:, 0], centres[:, 1])).reshape(-1, 2)


def _mutual_nearest(pa: np.ndarray, pb: np.ndarray, distance_m: float) -> dict[int, int]:
    """a index → b index for pairs that are each other's nearest neighbour within `distance_m`."""
    if not len(pa) or not len(pb):
        return {}
    dist, to_b = cKDTree(pb).query(pa)
    _, to_a = cKDTree(pa).query(pb)
    return {i: int(j) for i, (d, j) in enumerate(zip(dist, to_b, strict=True)) if d <= distance_m and to_a[j] == i}


def _join(frame: LocalFrame, x: Identity, y: Identity) -> Identity:
    """One identity from two sightings of the same car: detection-count-weighted geometry."""
    w = len(y.detections) / (len(x.detections) + len(y.detections))
    ex, nx = frame.to_enu(*x.center_latlon)
    ey, ny = frame.to_enu(*y.center_latlon)
    centre = frame.to_latlon((1 - w) * ex + w * ey, (1 - w) * nx + w * ny)
    length, width = (1 - w) * x.length_m + w * y.length_m, (1 - w) * x.width_m + w * y.width_m
    axis = (1 - w) * np.exp(2j * math.radians(x.heading_deg)) + w * np.exp(2j * math.radians(y.heading_deg))
    heading = math.degrees(np.angle(axis)) / 2 % 180.0   # headings are axes: average the doubled angles
    return Identity(x.id, centre, rectangle_latlon(frame, centre, length, width, heading), length, width, heading,
                    [*x.detections, *y.detections])


# -- validation -------------------------------------------------------------------------------


@lru_cache(maxsize=1)
def schema() -> dict:
    """The published JSON Schema (Draft 2020-12) of the dictionary."""
    return json.loads(files("keyregion").joinpath(SCHEMA_RESOURCE).read_text(encoding="utf-8"))


class SchemaCheck:
    """One schema, two validators: jsonschema-rs says in milliseconds whether a document is valid
    (Flight Path #1's dictionary: 6 ms against jsonschema's 1.4 s, most of kr-locate's start-up and
    of a tile's load); jsonschema then walks an invalid one for the problem, in the words of this
    project's messages (`_schema_problem`)."""

    def __init__(self, schema: dict) -> None:
        self.reference = Draft202012Validator(schema)
        self.fast = jsonschema_rs.validator_for(schema)

    def check(self, doc: Any, root: list = ()) -> None:
        """Raise DictionaryError naming the first problem in document order; `root`: where `doc` sits."""
        errors = [] if self.fast.is_valid(doc) else list(self.reference.iter_errors(doc))
        if errors:
            raise DictionaryError(_schema_problem(min(errors, key=lambda e: _sort_key(e.absolute_path)), root))


@lru_cache(maxsize=1)
def _params_validator() -> SchemaCheck:
    return SchemaCheck(schema()["$defs"]["encoder_params"])


def check_encoder_params(params: Any, where: str = "encoder.params") -> None:
    """The Omni-Modeler's parameters against the schema: what `validate` checks of a file and what
    the encoder checks of itself (`OmniModeler._check`, `from_state`), so the two always agree."""
    _params_validator().check(params, [where])


@lru_cache(maxsize=4)
def _validator(version: int, encoder_checked: bool = False) -> SchemaCheck:
    """The schema for one version: its version branch (`allOf`) resolved, so that jsonschema walks the
    identities once, not twice, and version 1's descriptor items left to numpy (`_descriptor_rows`):
    jsonschema takes ~3 ms per 800 numbers."""
    fast = copy.deepcopy(schema())
    del fast["allOf"]
    if version > 1:
        fast["required"].append("descriptors")
        fast["properties"]["descriptors"] = {"$ref": f"#/$defs/{'quantized' if version == 3 else 'descriptor'}_block"}
    del fast["$defs"]["descriptor_numbers"]["items"]
    kind = "descriptor_row" if version > 1 else "descriptor_numbers"
    fast["$defs"]["detection"]["properties"]["descriptor"] = {"$ref": f"#/$defs/{kind}"}
    if encoder_checked:   # a tile's, checked with its folder's manifest: ~20 ms a tile saved (Flight Path #1's)
        fast["properties"]["encoder"] = {"type": "object"}
    return SchemaCheck(fast)


def validate(doc: Any) -> None:
    """Raise DictionaryError naming the first problem (`where: what`), or return if the document is usable.

    Format and version first, then finite numbers, the schema, what the schema cannot say, and the
    descriptors themselves (versions 2 and 3: decoded, their hashes checked).
    """
    _validated(doc)


def _validated(doc: Any, encoder_checked: bool = False) -> np.ndarray:
    """`validate`, returning what it had to read anyway: the descriptors, float32, one row per encoded
    detection in file order. `encoder_checked`: but for the encoder, validated already."""
    if not isinstance(doc, dict):
        raise DictionaryError(f"not an identity dictionary: the JSON is {_describe(doc)}, expected an object")
    if doc.get("format") != FORMAT:
        raise DictionaryError(f"not a keyregion identity dictionary (format {doc.get('format')!r}, "
                              f"expected {FORMAT!r})")
    if "version" not in doc:
        raise DictionaryError("missing key 'version'")
    version = doc["version"]
    if type(version) is int and version > VERSIONS[-1]:
        raise DictionaryError(f"version: {version} is newer than this keyregion reads ({VERSIONS[-1]}): upgrade "
                              "keyregion")
    if version not in VERSIONS or type(version) is not int:   # before the schema, whose checks depend on it
        raise DictionaryError(f"version: {_describe(version)}, expected {_VERSIONS_TEXT}")
    _check_finite({k: v for k, v in doc.items() if k != "encoder"} if encoder_checked else doc, [])
    _validator(version, encoder_checked).check(doc)
    _check_semantics(doc, encoder_checked)
    return _descriptor_rows(doc)


def _check_finite(value: Any, path: list) -> None:
    if isinstance(value, float) and not math.isfinite(value):
        raise DictionaryError(f"{_where(path)}: {value} is not a finite number")
    if isinstance(value, dict):
        for k, v in value.items():
            if k != "descriptor":   # checked with numpy
                _check_finite(v, [*path, k])
    elif isinstance(value, list):
        for k, v in enumerate(value):
            _check_finite(v, [*path, k])


def _check_semantics(doc: dict, encoder_checked: bool = False) -> None:
    for k, src in enumerate([doc["source"], *doc["source"].get("merged_from", [])]):
        where = "source" if k == 0 else f"source.merged_from[{k - 1}]"
        if src["registered_frames"] > src["frames"]:
            raise DictionaryError(f"{where}.registered_frames: {src['registered_frames']} is more than frames "
                                  f"{src['frames']}")
    n_flights = 1 + len(doc["source"].get("merged_from", []))
    encoder = doc["encoder"]
    if not encoder_checked:
        if encoder["format"] != ENCODER_FORMAT:
            raise DictionaryError(f"encoder.format: {encoder['format']!r}, expected {ENCODER_FORMAT!r}")
        if encoder["version"] not in ENCODER_VERSIONS:
            raise DictionaryError(f"encoder.version: {encoder['version']}, this keyregion reads {ENCODER_VERSIONS_TEXT}")
        _check_encoder_layers(encoder)
    identities = doc["identities"]
    if not identities:
        return
    origin = doc["source"]["origin"]
    frame = LocalFrame(float(origin["lat"]), float(origin["lon"]))
    points = np.array([[i["center"]["lat"], i["center"]["lon"]] for i in identities]
                      + [c for i in identities for c in i["corners"]], np.float64)
    e, n = frame.to_enu(points[:, 0], points[:, 1])
    centres = np.column_stack([e, n])[:len(identities)]
    quads = np.column_stack([e, n])[len(identities):].reshape(-1, 4, 2)
    seen: dict[int, int] = {}
    for k, ident in enumerate(identities):
        where = f"identities[{k}]"
        if ident["id"] in seen:
            raise DictionaryError(f"{where}.id: {ident['id']} is also identities[{seen[ident['id']]}].id")
        seen[ident["id"]] = k
        _check_quad(where, quads[k], centres[k])
        if ident["width_m"] > ident["length_m"]:
            raise DictionaryError(f"{where}.width_m: {ident['width_m']} is more than length_m {ident['length_m']} "
                                  "(length is the long axis)")
        frames: dict[tuple[int, int], int] = {}
        for j, det in enumerate(ident["detections"]):
            at = f"{where}.detections[{j}]"
            flight = det.get("flight", 0)
            if flight >= n_flights:
                raise DictionaryError(f"{at}.flight: {flight}, but the dictionary has {n_flights} flight(s)")
            if (flight, det["frame"]) in frames:
                raise DictionaryError(f"{at}.frame: frame {det['frame']} is also detections"
                                      f"[{frames[flight, det['frame']]}]'s; two detections of one frame are never "
                                      "one identity")
            frames[flight, det["frame"]] = j
            x1, y1, x2, y2 = det["bbox_xyxy"]
            if not (x2 > x1 and y2 > y1):
                raise DictionaryError(f"{at}.bbox_xyxy: {det['bbox_xyxy']} needs x2 > x1 and y2 > y1")


def _check_encoder_layers(encoder: dict) -> None:
    """What the encoder needs to run: the same layers in params, backbone taps and fitted models, and
    each model's matrices shaped to chain (mean C, unmixing letters × C, words n × letters)."""
    models = encoder["layers"]
    named_in = {"params.layers": encoder["params"].get("layers"), "backbone.taps": encoder["backbone"].get("taps")}
    for key, named in named_in.items():
        if named is not None and set(named) != set(models):
            raise DictionaryError(f"encoder.{key}: {', '.join(named)} but encoder.layers has {', '.join(models)}")
    taps = encoder["backbone"].get("taps") or {}
    for name, model in models.items():
        where = f"encoder.layers.{name}"
        mean, unmixing, words = (encoder_matrix(f"{where}.{key}", model[key], ndim) for key, ndim in MATRICES.items())
        channels = taps[name]["channels"] if name in taps else len(mean)
        if len(mean) != channels or unmixing.shape[1] != channels:
            raise DictionaryError(f"{where}: mean of {len(mean)} and unmixing of {unmixing.shape[1]} channels, "
                                  f"expected {channels}")
        if words.shape[1] != unmixing.shape[0]:
            raise DictionaryError(f"{where}.words: rows of {words.shape[1]} letters, but unmixing makes "
                                  f"{unmixing.shape[0]}")


def encoder_block(matrix: np.ndarray) -> dict:
    """One fitted matrix of an encoder state (version 2), as the encoder computes with it: float32."""
    return _encode_array(matrix, ENCODER_DTYPE)


def encoder_matrix(where: str, value: Any, ndim: int) -> np.ndarray:
    """One fitted matrix of an encoder state, float32: an array block (version 2) or a list (ndim 1) or list
    of equal rows (ndim 2) of numbers (version 1), finite as float32."""
    if isinstance(value, dict):
        shape = value.get("shape")
        if not (isinstance(shape, list) and len(shape) == ndim and all(type(n) is int and n > 0 for n in shape)):
            raise DictionaryError(f"{where}.shape: {_describe(shape)}, expected {ndim} positive side(s)")
        if math.prod(shape) > MAX_ENCODER_NUMBERS:
            raise DictionaryError(f"{where}.shape: {shape}, {math.prod(shape)} numbers, more than an encoder's "
                                  f"matrix holds (at most {MAX_ENCODER_NUMBERS})")
        array = _decode_array(value, where, shape, ENCODER_DTYPE, "")
    else:
        try:
            with np.errstate(over="ignore"):   # past float32's range: inf, refused below
                array = np.asarray(value, np.float64).astype(np.float32)
        except (TypeError, ValueError):
            array = None
        if array is None or array.ndim != ndim or not array.size:
            kind = "a list" if ndim == 1 else "a list of equal-length rows"
            raise DictionaryError(f"{where}: expected {kind} of finite numbers")
    if not np.isfinite(array).all():
        raise DictionaryError(f"{where}: holds a number that is not finite (as float32)")
    return array


def _fitted(encoder: dict) -> dict:
    """An encoder state with its matrices as their float32 bytes' hashes: one fit compares equal whether it
    was stored as encoder version 1 or 2 (a dictionary made `--encoder-from` an older one holds version 2)."""
    layers = {name: {k: (hashlib.sha256(encoder_matrix(k, v, MATRICES[k]).tobytes()).hexdigest() if k in MATRICES
                         else v) for k, v in model.items()} for name, model in encoder["layers"].items()}
    return {**{k: v for k, v in encoder.items() if k != "version"}, "layers": layers}


def _check_quad(where: str, quad: np.ndarray, centre: np.ndarray) -> None:
    sides = np.linalg.norm(quad - np.roll(quad, 1, axis=0), axis=1)
    if sides.min() < MIN_SIDE_M:
        raise DictionaryError(f"{where}.corners: two corners coincide (a side of {sides.min():.3f} m)")
    polygon = Polygon(quad)
    hull = polygon.convex_hull.area   # a bow-tie's own area may cancel out; its hull's does not
    if hull < 1e-3 * sides.max() ** 2:
        raise DictionaryError(f"{where}.corners: degenerate quad ({hull:.3f} m² for sides up to {sides.max():.2f} m)")
    if not polygon.is_valid:
        raise DictionaryError(f"{where}.corners: the quad crosses itself (corners not in ring order?)")
    gap = polygon.distance(Point(centre))
    if gap > CENTRE_TOLERANCE_M:
        raise DictionaryError(f"{where}.center: {gap:.1f} m outside its quad (corners of another car, or lat/lon "
                              "swapped?)")


def _encoded(identities: list[dict]) -> list[tuple[str, Any]]:
    """(where, `descriptor` value) of each encoded detection, in file order."""
    return [(f"identities[{k}].detections[{j}].descriptor", det["descriptor"])
            for k, ident in enumerate(identities) for j, det in enumerate(ident["detections"]) if "descriptor" in det]


def _descriptor_rows(doc: dict) -> np.ndarray:
    """The encoded detections' descriptors as any version stores them, checked finite and of unit norm:
    float32, one row per encoded detection in file order."""
    dim = doc["descriptor_dim"]
    encoded = _encoded(doc["identities"])
    if doc["version"] == 1:
        for where, values in encoded:
            _check_numbers(where, values, dim)
        rows = np.array([values for _, values in encoded], np.float64).reshape(len(encoded), dim)
    else:
        for k, (where, row) in enumerate(encoded):
            if row != k:
                raise DictionaryError(f"{where}: row {row}, expected {k} (the encoded detections take the rows of "
                                      "descriptors in file order)")
        block = doc["descriptors"]
        rows = (_decode_array(block, "descriptors", [len(encoded), dim], DESCRIPTOR_DTYPE,
                              "the encoded detections × descriptor_dim")
                if doc["version"] == 2 else _dequantized(block, len(encoded), dim))
    return _unit_rows(rows, [where for where, _ in encoded])


def _unit_rows(rows: np.ndarray, names: list[str]) -> np.ndarray:
    """`rows` as float32, if finite and of unit norm; `names`: where each row is, for the message."""
    finite = np.isfinite(rows)
    if not finite.all():
        r, c = np.argwhere(~finite)[0]
        raise DictionaryError(f"{names[r]}[{c}]: {rows[r, c]} is not a finite number")
    with np.errstate(over="ignore"):   # a number past float32: norm inf, refused below, with no numpy warning
        rows = rows.astype(np.float32)
        norms = np.linalg.norm(rows, axis=1)
    off = np.flatnonzero(np.abs(norms - 1.0) > NORM_TOLERANCE)
    if off.size:
        raise DictionaryError(f"{names[off[0]]}: norm {norms[off[0]]:.4g}, expected 1 (descriptors are "
                              "L2-normalised)")
    return rows


def _dequantized(block: dict, n: int, dim: int) -> np.ndarray:
    """Version 3's block as n × dim float32 unit rows: the codebook (`read_codebook`), then the codes
    (n × slices, each below the centroids)."""
    quantizer = read_codebook(block["codebook"], dim, "descriptors.codebook", n)
    codes = _decode_array(block["codes"], "descriptors.codes", [n, quantizer.subspaces], CODE_DTYPE,
                          "the encoded detections × codebook slices")
    if codes.size and int(codes.max()) >= quantizer.centroids.shape[1]:
        raise DictionaryError(f"descriptors.codes: a code of {int(codes.max())}, but the codebook has "
                              f"{quantizer.centroids.shape[1]} centroids a slice")
    return quantizer.decode(codes)


def read_codebook(block: dict, dim: int, where: str, views: int = 1) -> ProductQuantizer:
    """A version-3 codebook block (a file's, or a tile folder's, shared by its tiles): slices × centroids
    × numbers a slice, the slices covering descriptor_dim, finite; no centroid only where no view is."""
    shape = block["shape"]
    if len(shape) != 3 or shape[0] * shape[2] != dim or not shape[0] or shape[1] > 256 or (views and not shape[1]):
        raise DictionaryError(f"{where}.shape: {shape}, expected [slices, centroids (1 to 256), numbers a slice] "
                              f"with slices × numbers = {dim} (descriptor_dim)")
    return _codebook(block["data"], block["sha256"], block["dtype"], tuple(shape), where)


@lru_cache(maxsize=4)
def _codebook(data: str, sha256: str, dtype: str, shape: tuple[int, ...], where: str) -> ProductQuantizer:
    """A codebook decoded once (7 ms): every tile of a folder shares its manifest's, read anew each tile."""
    block = {"data": data, "sha256": sha256, "dtype": dtype, "shape": list(shape)}
    codebook = _decode_array(block, where, list(shape), CODEBOOK_DTYPE, "")
    if not np.isfinite(codebook).all():
        raise DictionaryError(f"{where}: holds a number that is not finite")
    return ProductQuantizer(codebook.astype(np.float32))


def _check_numbers(where: str, values: list, dim: int) -> None:
    """Version 1: the schema's `items: number` (done here, fast: bools are ints to Python, not to JSON), then
    the length."""
    if not set(map(type, values)) <= {float, int}:
        bad = next(k for k, v in enumerate(values) if type(v) not in (float, int))
        raise DictionaryError(f"{where}[{bad}]: {_describe(values[bad])}, expected a number")
    if len(values) != dim:
        raise DictionaryError(f"{where}: {len(values)} numbers, expected {dim} (descriptor_dim)")


_DTYPE_NAMES = {DESCRIPTOR_DTYPE: "float16", CODE_DTYPE: "uint8", ENCODER_DTYPE: "float32"}


def _encode_array(array: np.ndarray, dtype: str) -> dict:
    """A `descriptors` array block (version 2's rows, version 3's codebook and codes); `_decode_array` reads
    it back. zlib's default level: level 9 took 7× as long for 1 % less (Flight Path #1's 2689 × 960)."""
    with np.errstate(over="ignore"):   # a number past float16 becomes inf, refused by validate, with no numpy warning
        raw = np.ascontiguousarray(array, dtype).tobytes()
    return {"dtype": dtype, "shape": list(array.shape), "compression": "zlib",
            "sha256": hashlib.sha256(raw).hexdigest(), "data": base64.b64encode(zlib.compress(raw)).decode("ascii")}


def _decode_array(block: dict, where: str, shape: list[int], dtype: str, meaning: str) -> np.ndarray:
    """An array block of `shape` (`meaning`: what its sides count), read as data: dtype, shape, length and
    SHA-256 checked first, and never more inflated than the shape needs (a zlib bomb stops there)."""
    if block["dtype"] != dtype:
        raise DictionaryError(f"{where}.dtype: {block['dtype']!r}, expected {dtype!r}")
    if block["shape"] != shape:
        raise DictionaryError(f"{where}.shape: {block['shape']}, expected {shape}" + (f" ({meaning})" if meaning else ""))
    expected = math.prod(shape) * np.dtype(dtype).itemsize
    try:
        packed = base64.b64decode(block["data"], validate=True)
    except ValueError:   # binascii.Error, or characters outside ASCII
        raise DictionaryError(f"{where}.data: not base64 (a damaged or edited file?)") from None
    inflate = zlib.decompressobj()
    try:
        raw = inflate.decompress(packed, expected + 1)
    except zlib.error:
        raise DictionaryError(f"{where}.data: not a zlib stream (a damaged or edited file?)") from None
    size = f"{' × '.join(map(str, shape))} {_DTYPE_NAMES[dtype]} need {expected} bytes"
    if len(raw) > expected or inflate.unused_data:
        raise DictionaryError(f"{where}.data: holds more than {size}")
    if not inflate.eof:
        raise DictionaryError(f"{where}.data: the zlib stream ends early (truncated)")
    if len(raw) != expected:
        raise DictionaryError(f"{where}.data: holds {len(raw)} bytes, but {size}")
    if hashlib.sha256(raw).hexdigest() != block["sha256"]:
        noun = where.split(".")[-1]
        whose = f"{noun}'" if noun.endswith("s") else f"{noun}'s"
        raise DictionaryError(f"{where}.sha256: not the hash of the {whose} bytes (a damaged or edited file): copy it "
                              "again, or rebuild it with kr-map")
    return np.frombuffer(raw, dtype).reshape(shape)


_TYPES = {"null": "null", "boolean": "a boolean", "integer": "an integer", "number": "a number", "string": "a string",
          "array": "a list", "object": "an object"}


def _schema_problem(error: ValidationError, root: list = ()) -> str:
    """One readable line for a schema error (jsonschema's own messages quote whole values); `root`:
    where the validated value sits in the document."""
    where, kind, limit, value = (_where([*root, *error.absolute_path]), error.validator, error.validator_value,
                                 error.instance)
    if error.context:   # oneOf: the types it allows, or what the alternative that got furthest wanted
        deeper = [e for e in error.context if e.validator != "type" or len(e.absolute_path) > len(error.absolute_path)]
        if not deeper:
            allowed = " or ".join(_TYPES[e.validator_value] for e in error.context)
            return f"{where}: {_describe(value)}, expected {allowed}"
        return _schema_problem(min(deeper, key=lambda e: -len(e.absolute_path)), root)
    if kind == "required":
        missing = next(k for k in limit if k not in value)
        return f"missing key {missing!r}" if where == "(top level)" else f"{where}: missing key {missing!r}"
    if kind == "type":
        wanted = " or ".join(_TYPES[t] for t in ([limit] if isinstance(limit, str) else limit))
        return f"{where}: {_describe(value)}, expected {wanted}"
    if kind == "const":
        return f"{where}: {_describe(value)}, expected {limit!r}"
    if kind == "enum":
        return f"{where}: {_describe(value)}, expected one of {', '.join(map(str, limit))}"
    bounds = {"minimum": "≥", "maximum": "≤", "exclusiveMinimum": ">", "exclusiveMaximum": "<"}
    if kind in bounds:
        return f"{where}: {value} is out of range (must be {bounds[kind]} {limit})"
    if kind in ("minItems", "maxItems"):
        exact = error.schema.get("minItems") == error.schema.get("maxItems")
        need = f"{limit}" if exact else f"{'at least' if kind == 'minItems' else 'at most'} {limit}"
        return f"{where}: {len(value)} items, expected {need}"
    if kind == "minProperties":
        return f"{where}: empty, expected at least {limit} key(s)"
    if kind == "additionalProperties":
        unknown = sorted(set(value) - set(error.schema.get("properties", {})))
        return (f"{where}: unknown key {unknown[0][:40]!r} (this keyregion has no such parameter: a file from "
                "another version, or edited?)")
    if kind == "minLength":
        return f"{where}: empty string"
    if kind == "pattern":
        form = error.schema["examples"][0] if error.schema.get("examples") else limit
        return f"{where}: {_describe(value)} is not in the expected form ({form})"
    return f"{where}: {error.message[:200]}"


def _sort_key(path) -> tuple:
    """Document order for integer steps, key order otherwise: the 'first' problem is well defined."""
    return tuple((0, p, "") if isinstance(p, int) else (1, 0, str(p)) for p in path)


def _where(path) -> str:
    out = ""
    for p in path:
        out += f"[{p}]" if isinstance(p, int) else (f".{p}" if out else str(p))
    return out or "(top level)"


def _describe(value: Any) -> str:
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "a boolean"
    if isinstance(value, (int, float)):
        return f"the number {value}"
    if isinstance(value, str):
        return f"the string {value[:40]!r}" + ("…" if len(value) > 40 else "")
    if isinstance(value, list):
        return f"a list of {len(value)}"
    return "an object" if isinstance(value, dict) else type(value).__name__


# -- JSON helpers -----------------------------------------------------------------------------


def _parse(data: bytes) -> Any:
    """JSON data or a one-line DictionaryError that says what the file is instead."""
    if data[:1] == b"\x80":
        raise DictionaryError("is a Python pickle, not JSON: keyregion never unpickles (it could run code); "
                              "rebuild the dictionary with kr-map")
    if not data.strip():
        raise DictionaryError("is empty (an interrupted copy?)")
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        raise DictionaryError("is not a UTF-8 JSON text file (binary data?)") from None
    try:
        return loads_json(text, parse_constant=_reject_constant)
    except json.JSONDecodeError as exc:
        if exc.pos >= len(text.rstrip()) - 1 or (exc.msg.startswith("Unterminated string")   # cut in a base64 block
                                                 and '"' not in text[exc.pos + 1:]):
            raise DictionaryError(f"ends early at line {exc.lineno} column {exc.colno}: truncated (an "
                                  "interrupted write or copy?)") from None
        raise DictionaryError(f"is not valid JSON (line {exc.lineno} column {exc.colno}: {exc.msg})") from None
    except ValueError as exc:
        raise DictionaryError(f"is not valid JSON ({exc})") from None


def _reject_constant(name: str) -> None:
    raise ValueError(f"{name} is not a JSON number")


def _dumps(value: Any) -> str:
    return json.dumps(value, separators=(",", ":"), allow_nan=False)


def tile_document(doc: dict) -> dict:
    """A validated document without what its tile folder's manifest holds once: the encoder and, in
    version 3, the codebook (`from_bytes` puts them back)."""
    out = {k: v for k, v in doc.items() if k != "encoder"}
    if doc["version"] == 3:
        out["descriptors"] = {k: v for k, v in doc["descriptors"].items() if k != "codebook"}
    return out


def _with_shared(doc: dict, shared: dict) -> dict:
    """A tile's document with its folder's shared parts put back; a tile that has them itself is refused."""
    version = doc.get("version")
    if version != shared["version"]:
        raise DictionaryError(f"version {version if type(version) is int else _describe(version)}, but "
                              f"manifest.json says its tiles are version {shared['version']}")
    if "encoder" in doc:
        raise DictionaryError("has an encoder of its own, but a tile shares its folder's (manifest.json)")
    doc = {**doc, "encoder": shared["encoder"]}
    if shared["version"] == 3 and isinstance(doc.get("descriptors"), dict):
        if "codebook" in doc["descriptors"]:
            raise DictionaryError("has a codebook of its own, but a version-3 tile shares its folder's (manifest.json)")
        doc["descriptors"] = {**doc["descriptors"], "codebook": shared["codebook"]}
    return doc


def document_text(doc: dict) -> str:
    """A document as a file holds it: one line per top-level key and per identity, `descriptors` last."""
    doc = dict(doc)
    identities = doc.pop("identities")
    tail = f',\n"descriptors":{_dumps(doc.pop("descriptors"))}' if "descriptors" in doc else ""
    head = ",\n".join(f"{json.dumps(k)}:{_dumps(v)}" for k, v in doc.items())
    body = ",\n".join(_dumps(i) for i in identities)
    return "{\n" + head + ',\n"identities":[\n' + body + ("\n" if body else "") + "]" + tail + "}\n"


def _plain(value: Any) -> Any:
    """numpy scalars and arrays (easy to pass in from the pipeline) as JSON-ready Python values."""
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, (np.ndarray, np.generic)):
        return value.tolist()
    return value
