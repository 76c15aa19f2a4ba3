"""The built-in CarNet detector behind SAHI's `DetectionModel` interface.

With ONNX Runtime installed (`pip install 'keyregion[onnx]'`) and an ONNX export beside the
weights (`carnet.onnx` beside `carnet.pt`, made from those very weights), the network runs in
ONNX Runtime, one thread: on a 2-core CPU ~3× faster per 512² slice than torch in one thread
(2× faster than torch's default two), same boxes to 1e-4 px. Otherwise it runs in torch.
Regenerate the export after retraining: `python -m keyregion.detection.builtin [weights.pt]`.
"""

from __future__ import annotations

import io
import warnings
from pathlib import Path

import numpy as np
import torch
from sahi.models.base import DetectionModel
from sahi.prediction import ObjectPrediction
from torch import Tensor

from ..fileio import file_sha256
from ..ort import onnxruntime
from ..threads import DETECTOR
from .carnet import WEIGHTS_PATH, load_carnet, predict

OUTPUTS = ("heatmap", "size", "offset")
DIGEST_KEY = "carnet_pt_sha256"  # ONNX metadata: the weights file the export was made from


class CarNetDetectionModel(DetectionModel):
    """SAHI adapter: SAHI hands over RGB slices, CarNet returns car boxes in slice pixels."""

    required_packages: list[str] = []  # torch is a core dependency; onnxruntime is optional

    def load_model(self) -> None:
        self.set_model(load_onnx_carnet(self.model_path) or load_carnet(self.model_path))

    def set_model(self, model, **kwargs) -> None:
        self.model = model
        self.category_mapping = {"0": "car"}

    def perform_inference(self, image) -> None:
        self._original_predictions = [predict(self.model, image, score_threshold=self.confidence_threshold)]

    def _create_object_prediction_list_from_original_predictions(self, shift_amount_list=[[0, 0]],  # noqa: B006 (SAHI's signature)
                                                                 full_shape_list=None) -> None:
        # sliced calls pass one [x, y] per image; SAHI's full-frame pass passes a flat pair
        shift, full = _first(shift_amount_list) or [0, 0], _first(full_shape_list)
        boxes = self._original_predictions[0]
        self._object_prediction_list_per_image = [[
            ObjectPrediction(bbox=[float(v) for v in box[:4]], category_id=0, category_name="car",
                             score=float(box[4]), shift_amount=shift, full_shape=full)
            for box in boxes if box[4] >= self.confidence_threshold
        ]]


def _first(pairs):
    """The first image's pair from SAHI's list of pairs, or the pair itself when it comes flat."""
    if not pairs:
        return None
    return list(pairs) if isinstance(pairs[0], int | float) else list(pairs[0])


class OnnxCarNet:
    """CarNet's ONNX export in ONNX Runtime, called like the torch model (so `predict` takes either)."""

    def __init__(self, path: str | Path, threads: int = DETECTOR) -> None:
        ort = onnxruntime()
        options = ort.SessionOptions()
        options.intra_op_num_threads, options.inter_op_num_threads = threads, 1
        self.session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])

    def __call__(self, x: Tensor) -> dict[str, Tensor]:
        outputs = self.session.run(None, {"image": np.ascontiguousarray(x.numpy(), dtype=np.float32)})
        return {name: torch.from_numpy(value) for name, value in zip(OUTPUTS, outputs)}


def load_onnx_carnet(weights: str | Path | None = None) -> OnnxCarNet | None:
    """The ONNX Runtime model for these weights, or None (torch then): no onnxruntime, no export, or a stale one."""
    weights = Path(weights) if weights is not None else WEIGHTS_PATH
    path = weights.with_suffix(".onnx")
    try:
        onnxruntime()
    except ImportError:
        return None
    if not path.is_file() or not weights.is_file():
        return None
    try:
        model = OnnxCarNet(path)
        fresh = model.session.get_modelmeta().custom_metadata_map.get(DIGEST_KEY) == file_sha256(weights)
    except Exception:  # noqa: BLE001 (a truncated or foreign file, whatever ONNX Runtime raises: torch still works)
        fresh = False
    if not fresh:
        warnings.warn(f"{path} is unreadable or not exported from {weights}; running CarNet in torch "
                      f"(re-export: python -m keyregion.detection.builtin {weights})", stacklevel=2)
        return None
    return model


def export_onnx(weights: str | Path | None = None) -> Path:
    """Export the CarNet weights to `<weights>.onnx` (any input size, batch of any size); needs `onnx`."""
    import onnx

    weights = Path(weights) if weights is not None else WEIGHTS_PATH
    model = load_carnet(weights).to(memory_format=torch.contiguous_format)

    class Outputs(torch.nn.Module):  # ONNX wants a tuple out, not a dict
        def __init__(self) -> None:
            super().__init__()
            self.net = model

        def forward(self, x: Tensor) -> tuple[Tensor, ...]:
            out = self.net(x)
            return tuple(out[name] for name in OUTPUTS)

    buffer = io.BytesIO()
    maps = {0: "batch", 2: "height_4", 3: "width_4"}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")   # the TorchScript exporter is deprecated but needs no onnxscript
        torch.onnx.export(Outputs().eval(), (torch.rand(1, 3, 512, 512),), buffer, dynamo=False, opset_version=17,
                          input_names=["image"], output_names=list(OUTPUTS),
                          dynamic_axes={"image": {0: "batch", 2: "height", 3: "width"}, **dict.fromkeys(OUTPUTS, maps)})
    proto = onnx.load_from_string(buffer.getvalue())
    onnx.helper.set_model_props(proto, {DIGEST_KEY: file_sha256(weights)})
    onnx.checker.check_model(proto)
    out = weights.with_suffix(".onnx")
    onnx.save(proto, out)
    return out


if __name__ == "__main__":
    import sys

    print(export_onnx(sys.argv[1] if len(sys.argv) > 1 else None))
