"""The detections file: what `kr-detect` writes and what `--detections FILE` reads.

Written form: one JSON object keyed by image file name, each a list of
`{"bbox_xyxy": [x1, y1, x2, y2], "score": s, "class": "car"}` in that image's own pixels.

Read forms, so detections from another pipeline can be used as they are:
- that object, where an entry may instead carry a COCO `"bbox": [x, y, w, h]`;
- a COCO results list `[{"image_id", "bbox": [x, y, w, h], "score", "category_id"}]`, whose
  `image_id` is the image file name or the frame number of a flight folder;
- a folder of per-image files `NAME.json` (the image's stem), each a list of entries.
"""

from __future__ import annotations

import math
from pathlib import Path

from ..errors import InputError
from ..fileio import read_json, write_json
from ..flight import frame_name
from .sliced import Detection


def write_detections(path: str | Path, detections: dict[str, list[Detection]]) -> None:
    """Write atomically: a reader never sees half a file, an old file survives a failure."""
    write_json(path, {name: [d.to_json() for d in dets] for name, dets in detections.items()})


def read_detections(path: str | Path) -> dict[str, list[Detection]]:
    """Detections keyed by image file name, from any of the accepted forms."""
    path = Path(path)
    if path.is_dir():
        files = sorted(path.glob("*.json"))
        if not files:
            raise InputError(f"{path}: no per-image .json detection files in this folder")
        return {f.stem: _entries(_load(f), f, f.stem) for f in files}
    doc = _load(path)
    if isinstance(doc, list):
        grouped: dict[str, list] = {}
        for i, entry in enumerate(doc):
            if not isinstance(entry, dict) or "image_id" not in entry:
                raise InputError(f"{path}: entry {i} is not a COCO result with an image_id")
            image_id = entry["image_id"]
            name = frame_name(image_id) if isinstance(image_id, int) else str(image_id)
            grouped.setdefault(name, []).append(entry)
        return {name: _entries(entries, path, name) for name, entries in grouped.items()}
    if isinstance(doc, dict):
        return {str(name): _entries(entries, path, str(name)) for name, entries in doc.items()}
    raise InputError(f"{path}: expected a JSON object keyed by image file name, or a COCO results list")


def _load(path: Path):
    if not path.exists():
        raise InputError(f"{path}: detections file not found")
    return read_json(path)


def _entries(entries, path: Path, name: str) -> list[Detection]:
    if not isinstance(entries, list):
        raise InputError(f"{path}: detections of {name!r} must be a list")
    return [_entry(e, path, name, i) for i, e in enumerate(entries)]


def _entry(entry, path: Path, name: str, index: int) -> Detection:
    where = f"{path}: {name!r} detection {index}"
    if not isinstance(entry, dict):
        raise InputError(f"{where}: expected an object with bbox_xyxy (or a COCO bbox) and score")
    if "bbox_xyxy" in entry:
        box = entry["bbox_xyxy"]
    elif "bbox" in entry:
        box = entry["bbox"]
        if _is_box(box):
            box = [box[0], box[1], box[0] + box[2], box[1] + box[3]]
    else:
        raise InputError(f"{where}: has neither bbox_xyxy nor a COCO bbox")
    if not _is_box(box) or not (box[2] > box[0] and box[3] > box[1]):
        raise InputError(f"{where}: box {box!r} is not four finite numbers with x2 > x1 and y2 > y1")
    score = entry.get("score", 1.0)
    if not _is_number(score) or not 0.0 <= score <= 1.0:
        raise InputError(f"{where}: score {score!r} must be a number in [0, 1]")
    label = entry.get("class", entry.get("category_name", "car"))
    return Detection(tuple(float(v) for v in box), float(score), str(label))


def _is_box(box) -> bool:
    return isinstance(box, list) and len(box) == 4 and all(_is_number(v) and math.isfinite(v) for v in box)


def _is_number(value) -> bool:
    return type(value) in (int, float)  # not a bool: JSON's true is no score or coordinate
