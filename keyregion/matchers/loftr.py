"""LoFTR (Sun et al., CVPR 2021) through kornia: detector-free dense matching of two images.

There is nothing to index: LoFTR matches a frame against a map window (`WindowRegistrar`
renders it around the filter's prior, at the frame's ground scale and heading). Its weights
cannot be downloaded at run time: they come from `weights` (kornia's `loftr_outdoor.ckpt`, a
dict whose `state_dict` loads strictly into `kornia.feature.LoFTR(pretrained=None)`) or from
the torch hub cache where `LoFTR("outdoor")` would have saved them.
"""

from __future__ import annotations

import pickle
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ..errors import InputError
from .base import PairMatcher, Preprocess

CHECKPOINT = "loftr_outdoor.ckpt"
CHECKPOINT_URL = "https://huggingface.co/kornia/loftr/resolve/main/loftr_outdoor.ckpt"
_models: dict[tuple[str, int, int], object] = {}


@dataclass(frozen=True)
class LoFTRConfig:
    """LoFTR knobs. `max_side` is the working resolution: both images are shrunk by the one
    factor that brings the frame's longer side to it (their ground scales stay equal). Cost
    grows with pixels: a tracked 1280x720 frame (640x360 against its 865x585 window) took 9.9 s
    on one thread (the keypoint-modes benchmark setup, random weights: timing only).
    `min_confidence` drops coarse matches at or below it (kornia already drops those under
    0.2). `weights` is the path of a checkpoint (default: the torch hub cache)."""

    max_side: int = 640
    min_confidence: float = 0.2
    weights: str | None = None

    def __post_init__(self) -> None:
        if self.max_side < 64:
            raise InputError(f"loftr max_side must be at least 64 px, got {self.max_side}")
        if self.weights is not None:
            object.__setattr__(self, "weights", str(self.weights))


def hub_checkpoint() -> Path:
    """Where kornia's `LoFTR("outdoor")` caches its checkpoint (`$TORCH_HOME/hub/checkpoints`)."""
    import torch

    return Path(torch.hub.get_dir()) / "checkpoints" / CHECKPOINT


def _load_model(path: Path):
    """kornia's LoFTR with the checkpoint at `path`, in eval mode; one model per file version."""
    stat = path.stat()
    key = (str(path.resolve()), stat.st_size, stat.st_mtime_ns)
    if key not in _models:
        import torch
        from kornia.feature import LoFTR

        try:
            state = torch.load(path, map_location="cpu", weights_only=True)
            model = LoFTR(pretrained=None)
            model.load_state_dict(state["state_dict"], strict=True)
        except (OSError, EOFError, RuntimeError, ValueError, KeyError, TypeError, pickle.UnpicklingError) as exc:
            # truncated or corrupt, not plain tensors, not in kornia's layout, another network's weights
            raise InputError(f"{path}: not a LoFTR checkpoint with a state_dict "
                             f"({type(exc).__name__}: {str(exc).splitlines()[0][:200]})") from None
        _models[key] = model.eval()
    return _models[key]


class LoFTRMatcher(PairMatcher):
    """kornia LoFTR on raw grey images: no CLAHE, as the VNS report measured (it lowered
    LoFTR's lock rate, section 4.4); not re-measured here, where no LoFTR weights exist. Not
    rotation invariant: a frame of unknown heading is tried at quarter turns."""

    name = "loftr"
    config_class = LoFTRConfig
    default_preprocess = Preprocess(clahe=False)
    rotation_invariant = False
    config: LoFTRConfig

    def __init__(self, config: LoFTRConfig | None = None, preprocess: Preprocess | None = None) -> None:
        super().__init__(config, preprocess)
        try:
            import kornia.feature  # noqa: F401
            import torch  # noqa: F401
        except ImportError as exc:
            raise InputError(f"the loftr engine needs kornia>=0.9 ({exc}): pip install -c constraints.txt kornia") \
                from None
        given = self.config.weights is not None
        self.weights_path = Path(self.config.weights).expanduser() if given else hub_checkpoint()
        if not self.weights_path.is_file():
            where = f"{self.weights_path} does not exist" if given else f"none at {self.weights_path}"
            raise InputError(f"the loftr engine needs LoFTR weights ({where}): get {CHECKPOINT} from "
                             f"{CHECKPOINT_URL} and put it at {hub_checkpoint()} or pass --weights PATH")
        self.model = _load_model(self.weights_path)

    @property
    def frame_rotations_deg(self) -> tuple[int, ...]:
        return (0, 90, 180, 270)

    def _tensor(self, gray: np.ndarray, factor: float):
        import torch

        if factor != 1.0:
            size = (max(8, round(gray.shape[1] * factor)), max(8, round(gray.shape[0] * factor)))
            gray = cv2.resize(gray, size, interpolation=cv2.INTER_AREA)
        return torch.from_numpy(np.ascontiguousarray(gray)).float().div_(255.0)[None, None], gray.shape[1::-1]

    def match_pair(self, a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        import torch

        gray_a, gray_b = self.preprocess(a), self.preprocess(b)
        factor = min(1.0, self.config.max_side / max(gray_a.shape))
        ta, size_a = self._tensor(gray_a, factor)
        tb, size_b = self._tensor(gray_b, factor)
        with torch.inference_mode():
            out = self.model({"image0": ta, "image1": tb})
        conf = out["confidence"].float().numpy()
        keep = conf > self.config.min_confidence
        # kornia's LoFTR keypoints already put pixel centres at +0.5, as keyregion does; undo the resize
        scale_a = np.array([gray_a.shape[1] / size_a[0], gray_a.shape[0] / size_a[1]], np.float32)
        scale_b = np.array([gray_b.shape[1] / size_b[0], gray_b.shape[0] / size_b[1]], np.float32)
        kp_a = out["keypoints0"].float().numpy()[keep] * scale_a
        kp_b = out["keypoints1"].float().numpy()[keep] * scale_b
        return kp_a.astype(np.float32), kp_b.astype(np.float32), conf[keep].astype(np.float32)

    def __repr__(self) -> str:
        return f"LoFTRMatcher({self.config}, weights={self.weights_path})"
