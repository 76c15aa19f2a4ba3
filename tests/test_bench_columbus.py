"""The pure pieces of the uas-columbus localization benchmark, on a tiny fabricated folder
(the real run is a benchmark: `kr-eval real OUT --only uas-columbus`)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from PIL import Image

from keyregion.bench.columbus import Split, frame_files, splits, tracks_detections
from keyregion.detection import read_detections
from keyregion.fileio import write_json
from keyregion.flight import Flight
from keyregion.importers import import_params


def _columbus_like(root: Path) -> Path:
    """Images 001000-001002 and 002000, params for all, tracks for all but 001001 (as in the data set's form)."""
    for sub in ("images", "params", "tracks"):
        (root / sub).mkdir(parents=True)
    for i, stem in enumerate(("001000", "001001", "001002", "002000")):
        Image.fromarray(np.full((16, 32, 3), 40 * i, np.uint8)).save(root / "images" / f"{stem}.jpg")
        (root / "params" / f"{stem}.txt").write_text(f"GPS = 40.0,-83.00{i}\nheight = 92\nrotation = 75\n")
        if stem != "001001":
            boxes = [{"track_id": i + 1, "bbox_xyxy": [1.0 + i, 2.0, 9.0, 8.5], "score": 0.8, "class": "car"}]
            (root / "tracks" / f"{stem}.json").write_text(json.dumps(boxes))
    return root


def test_tracks_become_detections_keyed_by_frame_name(tmp_path):
    src = _columbus_like(tmp_path / "src")
    import_params(src, tmp_path / "flight")
    flight = Flight.open(tmp_path / "flight")
    assert frame_files(flight) == {0: "001000", 1: "001001", 2: "001002", 3: "002000"}
    dets = tracks_detections(flight, src / "tracks")
    assert list(dets) == ["000000.jpg", "000001.jpg", "000002.jpg", "000003.jpg"]
    assert dets["000001.jpg"] == []  # no tracks file: no boxes, not an error
    assert dets["000003.jpg"] == [{"bbox_xyxy": [4.0, 2.0, 9.0, 8.5], "score": 0.8, "class": "car"}]  # id dropped
    read = read_detections(write_json(tmp_path / "dets.json", dets))  # what kr-map/kr-locate --detections read
    assert read["000000.jpg"][0].bbox == (1.0, 2.0, 9.0, 8.5) and read["000001.jpg"] == []
    assert splits(flight) == [Split("001", [0, 2], [1]), Split("002", [3], [])]
