"""CarNet: a small anchor-free (CenterNet-style) detector of cars in nadir drone images.

A car is one peak on a stride-4 heatmap; at the peak the network also regresses the car
body's axis-aligned box size (log pixels) and the sub-cell offset of its centre. There are
no anchors to tune, so one model covers cars from ~18 px to ~200 px long at any heading.
The backbone is depthwise-separable (a few hundred MMAC per 512² slice), so it runs inside
SAHI sliced inference on a CPU. Weights are trained on simulator renders only, by
`python -m keyregion.bench.training` (see `keyregion/detection/weights/carnet.json`).
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..errors import InputError

WEIGHTS_PATH = Path(__file__).with_name("weights") / "carnet.pt"
TRAIN_COMMAND = "python -m keyregion.bench.training --seed 0 --out keyregion/detection/weights/carnet.pt"
STRIDE = 4          # heatmap cells per input pixel, each way
MULTIPLE = 32       # input sides must be a multiple of the coarsest feature stride
SIZE_PRIOR = 40.0   # initial box side (px) the size head predicts, a typical car length


def _conv_bn(cin: int, cout: int, k: int = 1, stride: int = 1, groups: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, k, stride, k // 2, groups=groups, bias=False),
                         nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


class SepBlock(nn.Module):
    """Depthwise k×k then pointwise 1×1, each with BN+ReLU; residual when the shape is kept."""

    def __init__(self, cin: int, cout: int, stride: int = 1, k: int = 3) -> None:
        super().__init__()
        self.dw = _conv_bn(cin, cin, k, stride, groups=cin)
        self.pw = _conv_bn(cin, cout)
        self.residual = stride == 1 and cin == cout

    def forward(self, x: Tensor) -> Tensor:
        y = self.pw(self.dw(x))
        return x + y if self.residual else y


def _stage(cin: int, cout: int, depth: int, k: int) -> nn.Sequential:
    """One stride-2 block, then `depth - 1` residual blocks at the new resolution."""
    return nn.Sequential(SepBlock(cin, cout, 2, k), *(SepBlock(cout, cout, 1, k) for _ in range(depth - 1)))


class CarNet(nn.Module):
    """Backbone to stride 32, top-down fusion back to stride 4, and three 1×1 heads.

    5×5 depthwise kernels in the two coarse stages give a receptive field of ~400 px, enough
    to see a whole pickup at 0.03 m/px together with its stall or lane.
    """

    def __init__(self, widths: tuple[int, ...] = (16, 24, 48, 88, 136), fpn: int = 48) -> None:
        super().__init__()
        c0, c1, c2, c3, c4 = widths
        self.stem = _conv_bn(3, c0, 3, 2)                                   # stride 2
        self.stages = nn.ModuleList([_stage(c0, c1, 2, 3), _stage(c1, c2, 2, 3),     # 4, 8
                                     _stage(c2, c3, 3, 5), _stage(c3, c4, 3, 5)])     # 16, 32
        self.lateral = nn.ModuleList([_conv_bn(c, fpn) for c in (c1, c2, c3, c4)])
        self.smooth = nn.ModuleList([SepBlock(fpn, fpn) for _ in range(3)])
        self.trunk = SepBlock(fpn, fpn)
        self.heatmap = nn.Conv2d(fpn, 1, 1)
        self.size = nn.Conv2d(fpn, 2, 1)
        self.offset = nn.Conv2d(fpn, 2, 1)
        self.register_buffer("mean", torch.tensor([0.45, 0.45, 0.45]).view(1, 3, 1, 1))
        self.register_buffer("std", torch.tensor([0.25, 0.25, 0.25]).view(1, 3, 1, 1))
        nn.init.constant_(self.heatmap.bias, -4.6)           # start near p = 0.01: most cells are background
        nn.init.constant_(self.size.bias, float(np.log(SIZE_PRIOR)))
        nn.init.constant_(self.offset.bias, 0.5)
        for head in (self.heatmap, self.size, self.offset):
            nn.init.normal_(head.weight, std=0.01)

    def forward(self, x: Tensor) -> dict[str, Tensor]:
        """`x`: (B, 3, H, W) RGB in [0, 1], H and W multiples of 32 → stride-4 maps (raw logits/log sizes)."""
        x = self.stem((x - self.mean) / self.std)
        feats = []
        for stage in self.stages:
            x = stage(x)
            feats.append(x)
        y = self.lateral[3](feats[3])
        for level in (2, 1, 0):
            y = F.interpolate(y, scale_factor=2.0, mode="nearest") + self.lateral[level](feats[level])
            y = self.smooth[level](y)
        y = self.trunk(y)
        return {"heatmap": self.heatmap(y), "size": self.size(y), "offset": self.offset(y)}


def decode(outputs: dict[str, Tensor], score_threshold: float = 0.05, max_detections: int = 300) -> list[np.ndarray]:
    """Heatmap peaks (3×3 max-pool NMS) → one (N, 5) array of x1, y1, x2, y2, score per image, in input pixels."""
    heat = torch.sigmoid(outputs["heatmap"].float())
    peaks = heat * (F.max_pool2d(heat, 3, 1, 1) == heat)
    b, _, h, w = heat.shape
    scores, index = peaks.reshape(b, -1).topk(min(max_detections, h * w))
    results = []
    for i in range(b):
        keep = scores[i] >= score_threshold
        idx, score = index[i][keep], scores[i][keep]
        rows, cols = idx // w, idx % w
        off = outputs["offset"][i].float().reshape(2, -1)[:, idx]
        size = outputs["size"][i].float().reshape(2, -1)[:, idx].clamp(-2.0, 7.0).exp()
        cx, cy = (cols + off[0]) * STRIDE, (rows + off[1]) * STRIDE
        boxes = torch.stack([cx - size[0] / 2, cy - size[1] / 2, cx + size[0] / 2, cy + size[1] / 2, score], 1)
        results.append(boxes.numpy().astype(np.float32))
    return results


def suppress_duplicates(dets: np.ndarray, overlap: float = 0.7) -> np.ndarray:
    """Greedy NMS on intersection over the smaller box, highest score first.

    A long car seen large (a pickup at 0.03 m/px) can raise a second, weaker peak on its front
    or back half; that box lies inside the whole car's box, which IoU alone would not catch.
    Neighbouring parked cars overlap far less than 70 % of the smaller box, even in angled rows.
    """
    d = dets[np.argsort(-dets[:, 4], kind="stable")]
    lo = np.maximum(d[:, None, :2], d[None, :, :2])
    hi = np.minimum(d[:, None, 2:4], d[None, :, 2:4])
    inter = np.prod(np.clip(hi - lo, 0, None), axis=2)
    area = np.prod(d[:, 2:4] - d[:, :2], axis=1)
    inside = inter / np.maximum(np.minimum(area[:, None], area[None]), 1e-9)
    keep = np.ones(len(d), bool)
    for i in range(len(d)):
        if keep[i]:
            keep[i + 1:] &= inside[i, i + 1:] < overlap
    return d[keep]


def load_carnet(path: str | Path | None = None) -> CarNet:
    """The trained model in eval mode; a missing or unreadable weights file is an `InputError`."""
    path = Path(path) if path is not None else WEIGHTS_PATH
    model = CarNet()
    try:
        with warnings.catch_warnings():  # torch's note on a foreign pickle protocol: the file is judged below
            warnings.simplefilter("ignore", UserWarning)
            state = torch.load(path, map_location="cpu", weights_only=True)
        model.load_state_dict(state)
    except FileNotFoundError:
        raise InputError(f"car detector weights {path} are missing; regenerate them with: {TRAIN_COMMAND}") from None
    except Exception as exc:  # torch raises many types for a truncated or foreign file
        raise InputError(f"car detector weights {path} are unreadable ({type(exc).__name__}); "
                         f"regenerate them with: {TRAIN_COMMAND}") from None
    return model.to(memory_format=torch.channels_last).eval()   # ~35 % faster on CPU than NCHW


def predict(model: CarNet, image_rgb: np.ndarray, score_threshold: float = 0.05) -> np.ndarray:
    """Detect cars in one RGB uint8 image of any size → (N, 5) x1, y1, x2, y2, score, clipped to the image.

    Peaks are decoded, then boxes mostly inside a stronger one are dropped (`suppress_duplicates`).
    """
    if image_rgb.ndim != 3 or image_rgb.shape[2] != 3 or image_rgb.dtype != np.uint8:
        raise InputError(f"expected an H×W×3 uint8 RGB image, got shape {image_rgb.shape} and dtype {image_rgb.dtype}")
    h, w = image_rgb.shape[:2]
    ph, pw = -h % MULTIPLE, -w % MULTIPLE
    # edge padding: constant borders make false edges; peaks in the padding are dropped below
    padded = np.pad(image_rgb, ((0, ph), (0, pw), (0, 0)), mode="edge") if ph or pw else image_rgb
    x = torch.from_numpy(np.ascontiguousarray(padded)).permute(2, 0, 1)[None].float().div_(255)
    with torch.inference_mode():
        dets = decode(model(x.contiguous(memory_format=torch.channels_last)), score_threshold)[0]
    centre_x, centre_y = (dets[:, 0] + dets[:, 2]) / 2, (dets[:, 1] + dets[:, 3]) / 2
    dets = suppress_duplicates(dets[(centre_x < w) & (centre_y < h)])
    dets[:, [0, 2]] = dets[:, [0, 2]].clip(0, w)
    dets[:, [1, 3]] = dets[:, [1, 3]].clip(0, h)
    return dets
