"""ALIKED's forward pass without its dense descriptor map: the same keypoints and descriptors.

kornia's `ALIKED.forward` (kornia 0.9.2) upsamples its four feature levels to the full image,
concatenates them into a 128-channel map, L2-normalises every pixel, and runs the score head
on all 128 channels. Then its descriptor head reads the map at 3x3 patches and 16 sample
points around each keypoint, a few percent of the pixels. On a tracked frame (about 425x240,
448 keypoints, 2 threads) that dense work took 160 of ALIKED's 230 ms, against 49 ms for the
backbone. Here the map is never built:

- the score head's first layer is a 1x1 convolution, linear like bilinear upsampling, so it
  runs on each level at that level's resolution (8 channels a level, not 32) and the four
  results are upsampled and summed;
- the descriptor head gets the normalised 128-vector of only the pixels it reads, each level
  sampled at that pixel as `nn.Upsample(align_corners=True)` would have placed it.

Both give kornia's numbers up to float rounding (tests/test_matchers_aliked.py compares them;
rarely a maximum moves by one pixel to a neighbour of nearly the same score). The weights and
kornia's modules are used as they are: only the order of the sums changes. Timed in turns on
the tracked frame above: kornia's forward 0.26-0.30 s, this one 0.12 s; a 640x360 frame with
1024 keypoints 0.58-0.73 s against 0.32 s.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
import torch.nn.functional as F
from kornia.feature.aliked.aliked import ALIKED, SDDH, InputPadder


def describe(net: ALIKED, image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Keypoints (N, 2) in pixels, descriptors (N, dim) and scores (N,) of one (1, C, H, W) image in
    [0, 1], as `net(image)[0]` gives them. Needs the n16 layout (no mask, no 1x1 aggregation)."""
    head = net.desc_head
    if head.mask or head.conv2d or head.kernel_size < 2:
        raise ValueError(f"sparse ALIKED supports the n16 descriptor head, not {net.model_name}")
    if image.shape[1] == 1:
        image = image.expand(-1, 3, -1, -1).contiguous()
    h, w = image.shape[-2:]
    padder = InputPadder(h, w, 32)
    levels = _levels(net, padder.pad(image))
    score_map = padder.unpad(_score_map(net, levels))
    keypoints, scores, _ = net.dkd(score_map)
    if len(keypoints[0]) == 0:   # a blank image
        return keypoints[0], torch.zeros((0, head.sf_conv.out_channels)), scores[0]
    wh = torch.tensor([w - 1, h - 1], dtype=torch.float32)
    full_h, full_w = levels[0].shape[-2:]
    offset = ((full_w - w) // 2, (full_h - h) // 2)   # the padder's left and top: half of each side's padding
    head_px = (keypoints[0] / 2 + 0.5) * wh   # the pixels as SDDH computes them; forward's differ by rounding
    descriptors = _descriptors(head, _SparseMap(levels, offset), head_px, (w, h))
    return wh * (keypoints[0] + 1) / 2.0, descriptors, scores[0]


def _levels(net: ALIKED, image: torch.Tensor) -> list[torch.Tensor]:
    """The four gated feature levels of the padded image (full, 1/2, 1/8, 1/32 resolution)."""
    x1 = net.block1(image)
    x2 = net.block2(net.pool2(x1))
    x3 = net.block3(net.pool4(x2))
    x4 = net.block4(net.pool4(x3))
    return [net.gate(conv(x)) for conv, x in zip((net.conv1, net.conv2, net.conv3, net.conv4), (x1, x2, x3, x4))]


def _score_map(net: ALIKED, levels: list[torch.Tensor]) -> torch.Tensor:
    """sigmoid(score_head(concatenated upsampled levels)), its first (1x1, bias-free) layer run per level."""
    first, rest = net.score_head[0], net.score_head[1:]
    size = levels[0].shape[-2:]
    weights = first.weight.split([x.shape[1] for x in levels], dim=1)
    out = F.conv2d(levels[0], weights[0])
    for x, weight in zip(levels[1:], weights[1:]):
        out = out + F.interpolate(F.conv2d(x, weight), size=size, mode="bilinear", align_corners=True)
    return torch.sigmoid(rest(out))


class _SparseMap:
    """The L2-normalised concatenated feature vector at integer pixels of the unpadded image, each
    level read bilinearly where upsampling it to full size (`align_corners`) would have: the full-size
    pixel i of a level n pixels wide is its pixel i (n - 1) / (full - 1)."""

    def __init__(self, levels: list[torch.Tensor], offset: tuple[int, int]) -> None:
        # channels last, one row a pixel: a gather reads each pixel's channels together
        self.rows = [x[0].flatten(1).t().contiguous() for x in levels]
        self.sizes = [tuple(x.shape[-2:]) for x in levels]
        self.offset = offset

    def __call__(self, px: torch.Tensor) -> torch.Tensor:
        """(M, dim) vectors at pixels `px` (M, 2); each distinct pixel computed once."""
        full_h, full_w = self.sizes[0]
        unique, inverse = torch.unique((px[:, 1] + self.offset[1]) * full_w + px[:, 0] + self.offset[0],
                                       return_inverse=True)
        x, y = unique % full_w, unique // full_w
        parts = [self.rows[0].index_select(0, unique)]
        for rows, (h, w) in zip(self.rows[1:], self.sizes[1:]):
            cx, cy = x * ((w - 1) / (full_w - 1)), y * ((h - 1) / (full_h - 1))
            x0, y0 = cx.floor().long(), cy.floor().long()
            fx, fy = (cx - x0)[:, None], (cy - y0)[:, None]
            x1, y1 = (x0 + 1).clamp(max=w - 1), (y0 + 1).clamp(max=h - 1)

            def at(yy, xx):
                return rows.index_select(0, yy * w + xx)

            parts.append((at(y0, x0) * (1 - fx) + at(y0, x1) * fx) * (1 - fy) +
                         (at(y1, x0) * (1 - fx) + at(y1, x1) * fx) * fy)
        return F.normalize(torch.cat(parts, dim=1), p=2, dim=1)[inverse]


def _descriptors(head: SDDH, features_at: Callable[[torch.Tensor], torch.Tensor], kp: torch.Tensor,
                 size: tuple[int, int]) -> torch.Tensor:
    """kornia's `SDDH.forward` for one image, reading the map through `features_at` (integer pixels
    (M, 2) -> (M, C)): the 3x3 patch that places its 16 sample points, then those points bilinearly
    (zero outside the image, as `grid_sample` pads)."""
    w, h = size
    n, k = len(kp), head.kernel_size
    conv_offset, gate, conv_offset_1x1 = head.offset_conv
    # get_patches: k x k pixels from a corner kept inside the image, in (row, column) order
    corner = (kp.long() - k / 2 + 1).long()
    corner[:, 0] = corner[:, 0].clamp(0, w - 1 - k)
    corner[:, 1] = corner[:, 1].clamp(0, h - 1 - k)
    steps = torch.arange(k)
    grid = torch.stack(torch.meshgrid(steps, steps, indexing="xy"), dim=-1).reshape(-1, 2)   # (k*k, (dx, dy))
    patch = features_at((corner[:, None] + grid[None]).reshape(-1, 2)).reshape(n, k * k, -1)
    patch = patch.permute(0, 2, 1).flatten(1)   # (N, C*k*k), the order of the convolution's weights
    offsets = gate(F.linear(patch, conv_offset.weight.flatten(1), conv_offset.bias)[:, :, None, None]).flatten(1)
    offsets = F.linear(offsets, conv_offset_1x1.weight.flatten(1), conv_offset_1x1.bias)
    offsets = offsets.clamp(-max(h, w) / 4.0, max(h, w) / 4.0).view(n, 2, head.n_pos).permute(0, 2, 1)
    pos = (kp[:, None] + offsets).reshape(-1, 2)
    sampled = _bilinear(features_at, pos, size).reshape(n, head.n_pos, -1)
    sampled = torch.selu_(F.linear(sampled, head.sf_conv.weight.flatten(1), head.sf_conv.bias))
    return F.normalize(sampled.flatten(1) @ head.agg_weights.flatten(0, 1), p=2, dim=1)


def _bilinear(features_at: Callable[[torch.Tensor], torch.Tensor], pos: torch.Tensor,
              size: tuple[int, int]) -> torch.Tensor:
    """The map at sub-pixel points (M, 2), bilinear between its four pixels, zero beyond the image
    (a call per corner: one call on all four, each distinct pixel once, was 15 % slower)."""
    w, h = size
    base = pos.floor()
    frac = pos - base
    base = base.long()
    out = 0.0
    for dx, dy in ((0, 0), (1, 0), (0, 1), (1, 1)):
        px = base + torch.tensor([dx, dy])
        inside = (px[:, 0] >= 0) & (px[:, 0] < w) & (px[:, 1] >= 0) & (px[:, 1] < h)
        weight = (frac[:, 0] if dx else 1 - frac[:, 0]) * (frac[:, 1] if dy else 1 - frac[:, 1])
        values = features_at(torch.stack([px[:, 0].clamp(0, w - 1), px[:, 1].clamp(0, h - 1)], dim=1))
        out = out + values * (weight * inside)[:, None]
    return out
