"""Where a pipeline's detections come from: a SAHI model run on each frame, or a file.

kr-map and kr-locate take either (`--detector …` or `--detections FILE`), so both are one
callable: frame file name and pixels in, that frame's detections out.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from sahi.models.base import DetectionModel

from ..errors import InputError
from .backends import make_detection_model
from .files import read_detections
from .sliced import Detection, SliceConfig, Window, detect, detect_in_window


class ModelDetections:
    """Sliced SAHI inference on every frame, or on a window of it (`slicing` tells the caller
    how windows line up with slices)."""

    needs_image = True

    def __init__(self, model: DetectionModel, config: SliceConfig, name: str = "builtin") -> None:
        config.validate()
        self.model, self.config, self.name = model, config, name

    @property
    def slicing(self) -> SliceConfig:
        return self.config

    def __call__(self, frame_name: str, image: np.ndarray | None, window: Window | None = None) -> list[Detection]:
        if window is None:
            return detect(self.model, image, self.config)
        return detect_in_window(self.model, image, window, self.config)

    def describe(self) -> dict:
        return {"name": self.name, "slicing": self.config.to_json()}


class FileDetections:
    """Detections someone else's pipeline made, keyed by frame file name (see `files.py`).
    A frame the file does not list has no detections."""

    needs_image = False
    slicing = None   # a file's boxes are what they are: no window to choose

    def __init__(self, path: str | Path, frame_names: Sequence[str]) -> None:
        self.path = Path(path)
        # a folder of per-image files is keyed by stem (`000007.json`): name them as the frames are
        stems = {Path(name).stem: name for name in frame_names}
        self.by_name = {(stems.get(key, key) if not Path(key).suffix else key): dets
                        for key, dets in read_detections(self.path).items()}
        if frame_names and not set(frame_names) & set(self.by_name):
            example = next(iter(self.by_name), "nothing")
            raise InputError(f"{self.path}: lists none of this flight's frames (it has {example!r}, the flight "
                             f"{frame_names[0]!r}…); key detections by frame file name")

    def __call__(self, frame_name: str, image: np.ndarray | None = None, window: Window | None = None) -> list[Detection]:
        return self.by_name.get(frame_name, [])

    def describe(self) -> dict:
        return {"name": "file", "path": self.path.name}  # a dictionary keeps no path of this machine


@dataclass(frozen=True)
class DetectorSpec:
    """Which detector to run and how to slice frames for it (`kr-detect`'s options as a record)."""

    name: str = "builtin"
    model_path: str | None = None
    config_path: str | None = None
    slicing: SliceConfig = field(default_factory=SliceConfig)

    def build(self) -> ModelDetections:
        """The ready model behind the sliced-inference callable (weights are loaded here)."""
        model = make_detection_model(self.name, self.model_path, self.config_path, self.slicing.confidence)
        return ModelDetections(model, self.slicing, self.name)


def detection_source(frame_names: Sequence[str], detector: DetectorSpec | None = None,
                     detections_path: str | Path | None = None) -> ModelDetections | FileDetections:
    """A pipeline's detections: read from `detections_path` when given, else `detector` (the
    built-in one by default) run on each frame."""
    if detections_path is not None:
        return FileDetections(detections_path, frame_names)
    return (detector or DetectorSpec()).build()
