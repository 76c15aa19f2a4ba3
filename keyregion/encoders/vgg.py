"""VGG-11 convolutional layers in plain torch, named as torchvision names them.

torchvision's `vgg11().features` is a `Sequential` of convolutions at indices
0, 3, 6, 8, 11, 13, 16, 18, each followed by a ReLU, with max-pools at 2, 5, 10, 15, 20.
Keeping those indices means the official `vgg11-*.pth` file loads unchanged (its
`classifier.*` keys are ignored): no torchvision needed.
"""

from __future__ import annotations

import hashlib
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import torch
from torch import nn

from ..errors import InputError
from ..fileio import file_sha256

CONFIG = (64, "M", 128, "M", 256, 256, "M", 512, 512, "M", 512, 512, "M")
CONVS = (0, 3, 6, 8, 11, 13, 16, 18)
# tap name -> index of the ReLU whose output it is (block N = its last convolution)
TAPS = {"conv1": 1, "conv2": 4, "conv3_1": 7, "conv3": 9, "conv4_1": 12, "conv4": 14, "conv5_1": 17, "conv5": 19}
MEAN = (0.485, 0.456, 0.406)
STD = (0.229, 0.224, 0.225)


def _features() -> nn.Sequential:
    layers: list[nn.Module] = []
    channels = 3
    for v in CONFIG:
        if v == "M":
            layers.append(nn.MaxPool2d(kernel_size=2, stride=2))
        else:
            layers += [nn.Conv2d(channels, v, kernel_size=3, padding=1), nn.ReLU(inplace=False)]
            channels = v
    return nn.Sequential(*layers)


def tensor_sha256(state: Mapping[str, torch.Tensor]) -> str:
    """SHA-256 of a state dict's names and float32 values (the same tensors give the same hash
    whatever file or dtype they came from)."""
    h = hashlib.sha256()
    for key, value in state.items():
        h.update(key.encode())
        h.update(value.detach().contiguous().float().numpy().tobytes())
    return h.hexdigest()


class VGG11(nn.Module):
    """VGG-11 `features` with ImageNet normalisation and named ReLU taps.

    `backbone_id` says where the weights came from (a file's hash, or the random seed);
    `weights_sha256` hashes the tensors themselves, so a dictionary records exactly which
    backbone it was made with even if two sources happen to agree.
    """

    def __init__(self) -> None:
        super().__init__()
        self.features = _features()
        self.register_buffer("mean", torch.tensor(MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(STD).view(1, 3, 1, 1), persistent=False)
        self.backbone_id = "vgg11-uninitialised"

    @property
    def weights_sha256(self) -> str:
        return tensor_sha256(self.features.state_dict())

    def normalise(self, images: np.ndarray | torch.Tensor) -> torch.Tensor:
        """N×H×W×3 RGB uint8 (or N×3×H×W float in [0, 1]) → ImageNet-normalised N×3×H×W."""
        if isinstance(images, np.ndarray):
            images = torch.from_numpy(np.ascontiguousarray(images)).permute(0, 3, 1, 2).float() / 255.0
        return (images - self.mean) / self.std

    @torch.no_grad()
    def tap(self, x: np.ndarray | torch.Tensor, layers: tuple[str, ...] = ("conv3", "conv4", "conv5")
            ) -> dict[str, torch.Tensor]:
        """The ReLU outputs of the named blocks (see `TAPS`), running only as deep as needed."""
        unknown = [name for name in layers if name not in TAPS]
        if unknown:
            raise InputError(f"unknown VGG-11 tap {unknown[0]!r}: choose from {', '.join(TAPS)}")
        want = {TAPS[name]: name for name in layers}
        h = self.normalise(x)
        out: dict[str, torch.Tensor] = {}
        for i, module in enumerate(self.features[: max(want) + 1]):
            h = module(h)
            if i in want:
                out[want[i]] = h
        return out

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.features(self.normalise(x))


def random_vgg11(seed: int = 0) -> VGG11:
    """Seeded Kaiming-normal weights (torchvision's own init), the same on every machine."""
    model = VGG11()
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for i in CONVS:
            conv = model.features[i]
            nn.init.kaiming_normal_(conv.weight, mode="fan_out", nonlinearity="relu", generator=g)
            nn.init.zeros_(conv.bias)
    model.backbone_id = f"vgg11-random:seed{seed}"
    return model.eval()


def hub_weights() -> Path | None:
    """The official VGG-11 file in the torch hub cache, if someone put it there."""
    found = sorted((Path(torch.hub.get_dir()) / "checkpoints").glob("vgg11-*.pth"))
    return found[0] if found else None


def read_state(path: Path, what: str, hint: str = "", key: str | None = None) -> dict:
    """A torch state dict from a local file (`key`: the entry that holds it, where there is one), or an
    InputError that names the file and what is wrong with it."""
    if not path.is_file():
        raise InputError(f"{what} weights file {path} not found{hint}")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises many kinds for a file that is not a checkpoint
        raise InputError(f"{what} weights file {path} is not a torch state dict ({type(e).__name__})") from e
    if key is not None and isinstance(state, dict) and key in state:
        state = state[key]
    if not isinstance(state, dict):
        raise InputError(f"{what} weights file {path} holds a {type(state).__name__}, not a state dict")
    return state


def load_strict(module: nn.Module, state: dict, path: Path, what: str, fits: str) -> None:
    """`module.load_state_dict(state, strict=True)`, a mismatch told in one line naming the file."""
    try:
        module.load_state_dict(state, strict=True)
    except RuntimeError as e:
        lines = str(e).splitlines()  # "Error(s) in loading state_dict for X:" then the first problem
        raise InputError(f"{what} weights file {path} does not fit {fits}: {lines[min(1, len(lines) - 1)].strip()}") from e


def _load_file(path: Path) -> VGG11:
    state = read_state(path, "VGG-11", ": pass the torchvision vgg11 .pth file")
    features = {k: v for k, v in state.items() if isinstance(k, str) and k.startswith("features.")}
    model = VGG11()
    load_strict(model, features, path, "VGG-11", "VGG-11 features")  # the model's own keys are exactly features.*
    model.backbone_id = f"vgg11-pretrained:{file_sha256(path)[:12]}"
    return model.eval()


def load_vgg11(weights: str | Path | None = None, seed: int = 0) -> VGG11:
    """VGG-11 from a weights file, else from the torch hub cache, else seeded random weights."""
    if weights is not None:
        return _load_file(Path(weights))
    cached = hub_weights()
    return _load_file(cached) if cached is not None else random_vgg11(seed)
