"""A backbone's taps through ONNX Runtime: in float32 the same numbers as torch, about twice as fast
on a CPU; in int8 about twice as fast again.

The graph is exported from the very weights the backbone holds, once per (weights, layers, crop
size), into the user's cache (`$XDG_CACHE_HOME/keyregion/onnx`, else `~/.cache/keyregion/onnx`),
and its metadata records the weights' SHA-256, so an export of other weights is never used.
Without `onnx`/`onnxruntime`, with `KEYREGION_RUNTIME=torch`, or for a backbone whose graph does
not export, torch runs as before (tests check both give the same descriptors).

int8 (`KEYREGION_PRECISION`, the default) is ONNX Runtime's static quantization: weights per
channel, activations per tensor over ranges measured once, on the crops an encoder is fitted on
(`activation_ranges`). The ranges travel in the encoder's state, so the flight that made a
dictionary and every later flight encode through the same int8 graph; an encoder without them
(made before, or with torch) runs in float32. The CPUs this targets (AVX2, no VNNI) gain about
1.8x on VGG-11; descriptors move by a cosine of ~0.99 (`docs/BENCHMARKS.md`, speed section).
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import os
import tempfile
import warnings
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch
from torch import nn

from .. import threads
from ..fileio import atomic_path
from ..ort import onnxruntime

if TYPE_CHECKING:
    from .backbones import Backbone

DIGEST_KEY = "weights_sha256"
PRECISIONS = ("int8", "float32")
EXPORT_VERSION = 2        # in the cache's file names: 2 = prepared for quantization
CALIBRATION_CROPS = 128   # crops the activation ranges are measured on (evenly drawn from the fitted ones)


def runtime() -> str:
    """`onnx` (the default) or `torch`, from $KEYREGION_RUNTIME."""
    choice = os.environ.get("KEYREGION_RUNTIME", "onnx").strip().lower()
    return choice if choice in ("onnx", "torch") else "onnx"


def precision() -> str:
    """`int8` (the default) or `float32`, from $KEYREGION_PRECISION (ONNX Runtime only; torch is float32)."""
    choice = os.environ.get("KEYREGION_PRECISION", "int8").strip().lower()
    return choice if choice in PRECISIONS else "int8"


def cache_folder() -> Path:
    root = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(root) / "keyregion" / "onnx"


class _Taps(nn.Module):
    """The backbone's `_run` for fixed layers, as a module with a tuple output (what the exporter traces)."""

    def __init__(self, backbone: Backbone, layers: tuple[str, ...]) -> None:
        super().__init__()
        self.backbone, self.layers = backbone, layers
        # registered, so the exporter sees the weights as parameters, not as constants of the trace
        self.networks = nn.ModuleList([v for v in vars(backbone).values() if isinstance(v, nn.Module)])

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, ...]:
        out = self.backbone._run(x, set(self.layers))
        return tuple(out[name] for name in self.layers)


class OnnxTaps:
    """An ONNX Runtime session computing a backbone's taps for one crop size, any batch size."""

    def __init__(self, path: Path, layers: tuple[str, ...]) -> None:
        ort = onnxruntime()
        options = ort.SessionOptions()
        options.intra_op_num_threads, options.inter_op_num_threads = threads.ENCODER, 1
        options.add_session_config_entry("session.intra_op.allow_spinning", "0")
        self.session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
        self.path, self.layers = path, layers

    @property
    def weights_sha256(self) -> str:
        return self.session.get_modelmeta().custom_metadata_map.get(DIGEST_KEY, "")

    def __call__(self, images: np.ndarray | torch.Tensor) -> dict[str, torch.Tensor]:
        """Taps of N×H×W×3 RGB uint8 crops (converted here, without torch) or of an N×3×H×W float batch."""
        outputs = self.session.run(None, {"x": as_input(images)})
        return {name: torch.from_numpy(value) for name, value in zip(self.layers, outputs)}


def as_input(images: np.ndarray | torch.Tensor) -> np.ndarray:
    """The graph's input, N×3×H×W float32 in [0, 1], from uint8 N×H×W×3 crops or a float tensor."""
    if isinstance(images, torch.Tensor):
        return np.ascontiguousarray(images.numpy(), dtype=np.float32)
    return np.ascontiguousarray(images.transpose(0, 3, 1, 2), dtype=np.float32) / np.float32(255.0)


def export(backbone: Backbone, layers: tuple[str, ...], height: int, width: int, path: Path) -> None:
    """Write the taps' graph for `height` × `width` crops (batch dynamic), its weights' hash in the metadata;
    prepared for quantization (shapes inferred, shared weights folded) once, here."""
    import onnx
    from onnxruntime.quantization.shape_inference import quant_pre_process

    buffer = io.BytesIO()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")   # the TorchScript exporter is deprecated but needs no onnxscript
        torch.onnx.export(_Taps(backbone, layers).eval(), (torch.rand(2, 3, height, width),), buffer, dynamo=False,
                          opset_version=17, input_names=["x"], output_names=list(layers),
                          dynamic_axes={"x": {0: "n"}, **{name: {0: "n"} for name in layers}})
    with tempfile.TemporaryDirectory() as folder:
        raw, prepared = Path(folder) / "raw.onnx", Path(folder) / "prepared.onnx"
        raw.write_bytes(buffer.getvalue())
        quant_pre_process(str(raw), str(prepared))
        proto = onnx.load(str(prepared))
    _save_with_digest(proto, backbone.weights_sha256, path)


def _save_with_digest(proto, digest: str, path: Path) -> None:
    import onnx

    props = {p.key: p.value for p in proto.metadata_props}   # quant_pre_process marks its work there too
    onnx.helper.set_model_props(proto, {**props, DIGEST_KEY: digest})
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        onnx.save(proto, tmp)


def _outward(value: float) -> float:
    """A range end moved away from zero to the next eighth of an octave (at most 9 % of int8 resolution),
    so encoders fitted on alike flights share one quantized graph."""
    if value == 0.0:
        return 0.0
    return math.copysign(float(f"{2.0 ** (math.ceil(8 * math.log2(abs(value))) / 8):.8g}"), value)


def calibrate(taps: OnnxTaps, images: np.ndarray, batch: int = 32) -> dict[str, list[float]]:
    """Each float tensor's lowest and highest value over these crops (uint8 N×H×W×3) in the float32 graph,
    moved outward (`_outward`) and stretched to hold 0: plain JSON numbers."""
    from onnxruntime.quantization import CalibrationDataReader, CalibrationMethod
    from onnxruntime.quantization.calibrate import create_calibrator

    class Crops(CalibrationDataReader):
        def __init__(self) -> None:
            self.batches = iter(range(0, len(images), batch))

        def get_next(self) -> dict | None:
            start = next(self.batches, None)
            return None if start is None else {"x": as_input(images[start:start + batch])}

    onnxruntime()
    with tempfile.TemporaryDirectory() as folder:
        calibrator = create_calibrator(taps.path, augmented_model_path=str(Path(folder) / "augmented.onnx"),
                                       calibrate_method=CalibrationMethod.MinMax)
        calibrator.collect_data(Crops())
        data = calibrator.compute_data().data
        del calibrator
    ends = {name: (float(np.min(d.range_value[0])), float(np.max(d.range_value[1]))) for name, d in data.items()}
    return {name: [_outward(min(lo, 0.0)), _outward(max(hi, 0.0))] for name, (lo, hi) in sorted(ends.items())}


def ranges_digest(ranges: dict[str, list[float]]) -> str:
    return hashlib.sha256(json.dumps(ranges, sort_keys=True).encode()).hexdigest()


def quantize(source: Path, ranges: dict[str, list[float]], path: Path) -> None:
    """The int8 graph of a float32 export over these activation ranges (weights per channel, uint8 as the
    AVX2 kernels want it); refuses ranges measured on another graph (another exporter's tensor names)."""
    import onnx
    from onnxruntime.quantization import QuantFormat, QuantType, quantize_static

    proto = onnx.load(str(source))
    convs = [t for node in proto.graph.node if node.op_type == "Conv" for t in (node.input[0], node.output[0])]
    missing = sorted(set(convs) - set(ranges))
    if missing:
        raise ValueError(f"the activation ranges do not fit this graph (no range for {missing[0]})")
    cache = {"CLS": "TensorsData", "calibration_method": {"CLS": "CalibrationMethod", "value": "CalibrationMethod.MinMax"},
             "data": {name: {"CLS": "TensorData", "lowest": lo, "highest": hi} for name, (lo, hi) in ranges.items()}}
    with tempfile.TemporaryDirectory() as folder:
        cached, out = Path(folder) / "ranges.json", Path(folder) / "int8.onnx"
        cached.write_text(json.dumps(cache))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            quantize_static(str(source), str(out), None, quant_format=QuantFormat.QOperator,
                            activation_type=QuantType.QUInt8, weight_type=QuantType.QUInt8, per_channel=True,
                            calibration_cache_path=str(cached))
        _save_with_digest(onnx.load(str(out)), {p.key: p.value for p in proto.metadata_props}.get(DIGEST_KEY, ""), path)


def onnx_taps(backbone: Backbone, layers: tuple[str, ...], height: int, width: int,
              ranges: dict[str, list[float]] | None = None) -> OnnxTaps | None:
    """The ONNX Runtime taps of this backbone's weights (exported on first use), or None: torch then.
    With activation `ranges` and int8 precision, the int8 graph (quantized on first use)."""
    if runtime() != "onnx":
        return None
    try:
        import onnx  # noqa: F401
        onnxruntime()
    except ImportError:
        return None
    digest = backbone.weights_sha256
    path = cache_folder() / f"{backbone.name}-{digest[:16]}-{'+'.join(layers)}-{width}x{height}-v{EXPORT_VERSION}.onnx"
    try:
        if not path.is_file():
            export(backbone, layers, height, width, path)
        taps = OnnxTaps(path, layers)
        if taps.weights_sha256 != digest:   # a file someone else wrote there: make ours
            export(backbone, layers, height, width, path)
            taps = OnnxTaps(path, layers)
    except Exception as exc:  # noqa: BLE001 (an exporter or runtime limit: torch gives the same numbers, slower)
        warnings.warn(f"{backbone.name} does not run in ONNX Runtime ({type(exc).__name__}: {exc}); using torch",
                      stacklevel=2)
        return None
    if ranges is None or precision() != "int8":
        return taps
    int8 = path.with_name(f"{path.stem}-int8-{ranges_digest(ranges)[:12]}.onnx")
    try:
        if not int8.is_file():
            quantize(path, ranges, int8)
        quantized = OnnxTaps(int8, layers)
        if quantized.weights_sha256 != digest:
            quantize(path, ranges, int8)
            quantized = OnnxTaps(int8, layers)
    except Exception as exc:  # noqa: BLE001 (a quantizer limit: float32 gives the fitted numbers, slower)
        warnings.warn(f"{backbone.name} does not quantize to int8 ({type(exc).__name__}: {exc}); using float32",
                      stacklevel=2)
        return taps
    return quantized
