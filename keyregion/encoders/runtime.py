"""A backbone's taps through ONNX Runtime: the same numbers as torch, about twice as fast on a CPU.

The graph is exported from the very weights the backbone holds, once per (weights, layers, crop
size), into the user's cache (`$XDG_CACHE_HOME/keyregion/onnx`, else `~/.cache/keyregion/onnx`),
and its metadata records the weights' SHA-256, so an export of other weights is never used.
Without `onnx`/`onnxruntime`, with `KEYREGION_RUNTIME=torch`, or for a backbone whose graph does
not export, torch runs as before (tests check both give the same descriptors).
"""

from __future__ import annotations

import io
import os
import warnings
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch
from torch import nn

from ..fileio import atomic_path
from ..ort import onnxruntime

if TYPE_CHECKING:
    from .backbones import Backbone

DIGEST_KEY = "weights_sha256"
THREADS = 2   # the encoder is the heaviest stage per frame; ORT does not spin, so a busy core costs only its share


def runtime() -> str:
    """`onnx` (the default) or `torch`, from $KEYREGION_RUNTIME."""
    choice = os.environ.get("KEYREGION_RUNTIME", "onnx").strip().lower()
    return choice if choice in ("onnx", "torch") else "onnx"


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
        options.intra_op_num_threads, options.inter_op_num_threads = THREADS, 1
        options.add_session_config_entry("session.intra_op.allow_spinning", "0")
        self.session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
        self.layers = layers

    @property
    def weights_sha256(self) -> str:
        return self.session.get_modelmeta().custom_metadata_map.get(DIGEST_KEY, "")

    def __call__(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        outputs = self.session.run(None, {"x": np.ascontiguousarray(x.numpy(), dtype=np.float32)})
        return {name: torch.from_numpy(value) for name, value in zip(self.layers, outputs)}


def export(backbone: Backbone, layers: tuple[str, ...], height: int, width: int, path: Path) -> None:
    """Write the taps' graph for `height` × `width` crops (batch dynamic), its weights' hash in the metadata."""
    import onnx

    buffer = io.BytesIO()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")   # the TorchScript exporter is deprecated but needs no onnxscript
        torch.onnx.export(_Taps(backbone, layers).eval(), (torch.rand(2, 3, height, width),), buffer, dynamo=False,
                          opset_version=17, input_names=["x"], output_names=list(layers),
                          dynamic_axes={"x": {0: "n"}, **{name: {0: "n"} for name in layers}})
    proto = onnx.load_from_string(buffer.getvalue())
    onnx.helper.set_model_props(proto, {DIGEST_KEY: backbone.weights_sha256})
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        onnx.save(proto, tmp)


def onnx_taps(backbone: Backbone, layers: tuple[str, ...], height: int, width: int) -> OnnxTaps | None:
    """The ONNX Runtime taps of this backbone's weights (exported on first use), or None: torch then."""
    if runtime() != "onnx":
        return None
    try:
        import onnx  # noqa: F401
        onnxruntime()
    except ImportError:
        return None
    digest = backbone.weights_sha256
    path = cache_folder() / f"{backbone.name}-{digest[:16]}-{'+'.join(layers)}-{width}x{height}.onnx"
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
    return taps
