"""Pick a detector by name: the built-in CarNet, or any backend SAHI supports.

Other backends (ultralytics, yolov5, huggingface, torchvision, mmdet, …) need their own
packages and weights, installed as extras; without them the user gets one line that says
what to install or which weights file is missing, never a traceback.
"""

from __future__ import annotations

from pathlib import Path

from sahi.auto_model import MODEL_TYPE_TO_MODEL_CLASS_NAME, AutoDetectionModel
from sahi.models.base import DetectionModel

from ..errors import InputError

DETECTORS = ("builtin", *MODEL_TYPE_TO_MODEL_CLASS_NAME)
# the pip extra that brings each backend's framework (see pyproject.toml)
EXTRAS = {"ultralytics": "ultralytics", "rtdetr": "ultralytics", "yolo-world": "ultralytics",
          "yoloe": "ultralytics", "yolov5": "yolov5", "huggingface": "huggingface", "mmdet": "mmdet",
          "detectron2": "detectron2", "torchvision": "torchvision", "roboflow": "roboflow"}


def make_detection_model(name: str = "builtin", model_path: str | Path | None = None,
                         config_path: str | Path | None = None, confidence: float = 0.3,
                         device: str = "cpu") -> DetectionModel:
    """A ready SAHI model; bad names, missing weights and missing packages raise InputError."""
    if name == "builtin":
        from .builtin import CarNetDetectionModel
        return CarNetDetectionModel(model_path=str(model_path) if model_path else None,
                                    confidence_threshold=confidence, device=device)
    if name not in MODEL_TYPE_TO_MODEL_CLASS_NAME:
        raise InputError(f"unknown detector {name!r}; choose one of {', '.join(DETECTORS)}")
    if model_path is None:
        raise InputError(f"--detector {name} needs --model-path: its weights file or model name")
    if name != "huggingface" and not Path(model_path).is_file():
        raise InputError(f"{model_path}: weights file for --detector {name} not found")
    try:
        return AutoDetectionModel.from_pretrained(
            model_type=name, model_path=str(model_path), config_path=str(config_path) if config_path else None,
            confidence_threshold=confidence, device=device)
    except ImportError as exc:
        extra = EXTRAS.get(name, name)
        raise InputError(f"--detector {name} needs its framework: pip install 'keyregion[{extra}]' ({exc})") from None
