"""Train CarNet on domain-randomized simulator renders (a developer script, not a user command).

    python -m keyregion.bench.training --seed 0 --out keyregion/detection/weights/carnet.pt
    python -m keyregion.bench.training --seed 0 --init carnet.pt --real DATA/aerial-cars/train \
        --iterations 1000 --scenes 500 --out keyregion/detection/weights/carnet.pt     # + real cars

Why the data look the way they do:
- many small random scenes (a lot with stall rows, scattered cars, roads with traffic and
  curbside parking, buildings with car-sized rooftop units, trees, lawn) rendered at a random
  ground resolution in [0.03, 0.14] m/px, so one model covers drone frames from 0.03 to 0.14 m/px;
- random sun, exposure, tint, haze and shadow strength, then rotated crops (cars at any heading)
  and heavy photometric damage (blur, resampling, noise, JPEG, colour, gamma, greyscale), because
  the simulator is cleaner than any camera and the model must not learn its exact look;
- crops without cars (roofs, roads, lawns, empty lots) are part of the mix, as negatives;
- with `--real FOLDER` (KIT AIS aerial images, `aerial-cars/train`, CC-BY 3.0) a share of every
  batch is real crops (`real_crops.py`), fine-tuning from `--init` weights: real paint, shadows
  and street clutter the simulator does not draw. One image in five is held out and scored.
Scene seeds start at 1000: world seeds 0–99 belong to the benchmark and are never trained on.
The same command gives the same weights on the same machine (fixed seeds, deterministic ops,
two threads). Held-out scenes (their own seeds) are scored by AP at IoU 0.5.
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from ..detection.carnet import STRIDE, CarNet, decode, suppress_duplicates
from ..detection.sliced import Detection
from ..evaluation import detection_scores
from ..fileio import file_sha256
from ..sim.fly import car_corners
from ..sim.render import Light, render_day, world_to_pixel
from ..sim.scene import (Building, Car, ParkingLot, Road, Scene, Tree, axes, park_cars, rect_corners, road_cars,
                         scattered_cars, stall_rows)
from .real_crops import read_yolo_folder, real_crops, split_held_out

TRAIN_SEED_BASE = 1000          # scene seeds below 1000 are reserved (benchmark worlds use 0–99)
VAL_SEED_BASE = 900_000         # held-out scenes, the same for every training seed
SEEDS_PER_RUN = 1_000_000       # training seed k uses scene seeds 1000 + k·10⁶ + i
VAL_GSDS = (0.067, 0.10)        # the paper's flights at 200 ft and 300 ft
MIN_VISIBLE = 0.4               # as the flight labels: a box cut by the crop edge counts while 40 % is inside


@dataclass(frozen=True)
class Recipe:
    """Everything that decides the data and the optimisation (written to carnet.json)."""

    scenes: int = 1000
    crops_per_scene: int = 4
    crop_px: int = 256
    scene_px: int = 640
    gsd_range: tuple[float, float] = (0.03, 0.14)
    val_scenes_per_gsd: int = 100
    val_crops_per_scene: int = 2
    iterations: int = 2800
    batch: int = 32
    lr: float = 2e-3
    weight_decay: float = 1e-4
    warmup: int = 100
    real_fraction: float = 0.0            # share of each batch cut from real images (with --real)
    real_crops: int = 4000
    real_scale: tuple[float, float] = (1.0, 2.9)   # upsampling of the 0.13 m/px KIT images: 0.045–0.13 m/px
    real_held_out_scales: tuple[float, ...] = (1.0, 2.0)
    real_held_out_crops: int = 100        # per scale


# ---------------------------------------------------------------- scenes

class _Blocked:
    """Rectangles already used (lot, road, building), so trees and buildings do not land on them."""

    def __init__(self) -> None:
        self.rects: list[tuple[np.ndarray, np.ndarray, np.ndarray, float, float]] = []

    def add(self, centre: np.ndarray, u: np.ndarray, v: np.ndarray, half_u: float, half_v: float) -> None:
        self.rects.append((centre, u, v, half_u, half_v))

    def hits(self, point: np.ndarray, pad: float) -> bool:
        return any(abs((point - c) @ u) < hu + pad and abs((point - c) @ v) < hv + pad for c, u, v, hu, hv in self.rects)


def random_scene(rng: np.random.Generator, size_m: float) -> tuple[Scene, list[Car]]:
    """A square patch of suburb `size_m` wide: some of a lot, a road, a building, trees, cars.

    Parts are laid out across one block axis (road, lot, building), as commercial parcels are;
    each part is optional, so some scenes have no cars at all.
    """
    half = size_m / 2
    theta = rng.uniform(0, 180)
    u, v = axes(theta)
    blocked = _Blocked()
    roads, lots, buildings, trees, cars = [], [], [], [], []
    along = rng.uniform(-0.3, 0.3) * size_m
    v_at = rng.uniform(-0.35, 0.35) * size_m                    # where the lot's near edge sits across the block
    kind = rng.choice(["rows", "open", "none"], p=[0.7, 0.12, 0.18])
    lot_depth = 0.0
    if kind != "none":
        pairs = int(rng.integers(1, 4))
        lot_len = rng.uniform(0.4, 1.6) * size_m
        lot_depth = pairs * 18.5 + 4 if kind == "rows" else rng.uniform(12, 40)
        centre = along * u + (v_at + lot_depth / 2) * v
        stalls = stall_rows(rng, centre, theta, lot_len - 4, pairs, half) if kind == "rows" else ()
        lots.append(ParkingLot((float(centre[0]), float(centre[1])), (lot_len, lot_depth), theta, stalls))
        blocked.add(centre, u, v, lot_len / 2, lot_depth / 2)
        occupancy = 0.0 if rng.random() < 0.1 else rng.uniform(0.25, 1.0)
        if stalls:
            cars += park_cars(rng, tuple(lots), occupancy)
        elif kind == "open":
            area = lot_len * lot_depth / 30
            cars += scattered_cars(rng, centre, u, v, lot_len / 2 - 2.5, lot_depth / 2 - 2.5, int(area * occupancy))
    if rng.random() < 0.65:
        width, lanes = (rng.uniform(7, 9), 2) if rng.random() < 0.6 else (rng.uniform(13, 16), 4)
        offset = v_at - rng.uniform(3, 12) - width / 2 if kind != "none" else rng.uniform(-0.4, 0.4) * size_m
        centre = offset * v
        ends = (centre - 2 * size_m * u, centre + 2 * size_m * u)
        roads.append(Road(tuple((float(p[0]), float(p[1])) for p in ends), width, lanes))
        blocked.add(centre, u, v, 2 * size_m, width / 2 + 4.5)
        if rng.random() < 0.75:
            cars += road_cars(rng, centre, u, v, width, lanes, half)
    if rng.random() < 0.5:
        b_depth, b_len = rng.uniform(12, 45), rng.uniform(15, 80)
        gap = rng.uniform(3, 12)
        v_b = v_at + lot_depth + gap + b_depth / 2 if kind != "none" else rng.uniform(-0.3, 0.3) * size_m
        centre = rng.uniform(-0.4, 0.4) * size_m * u + v_b * v
        if not blocked.hits(centre, 0.0):
            hvac = [centre + rng.uniform(-0.4, 0.4) * b_len * u + rng.uniform(-0.4, 0.4) * b_depth * v
                    for _ in range(int(rng.integers(0, 10)))]
            footprint = rect_corners(centre, (b_len, b_depth), theta)
            buildings.append(Building(tuple((float(x), float(y)) for x, y in footprint), float(rng.uniform(4, 14)),
                                      str(rng.choice(["gravel", "membrane", "metal"])),
                                      tuple((float(x), float(y)) for x, y in hvac)))
            blocked.add(centre, u, v, b_len / 2 + 1, b_depth / 2 + 1)
    for _ in range(int(rng.integers(0, 10))):
        p, radius = rng.uniform(-half, half, 2), float(rng.uniform(1.8, 5.0))
        if not blocked.hits(p, radius + 0.5):
            trees.append(Tree(round(float(p[0]), 2), round(float(p[1]), 2), round(radius, 2), round(radius * 1.6 + 3, 2)))
    # car ids seed each car's look (glass tint, options): make them unique across scenes
    first = int(rng.integers(0, 2 ** 31))
    cars = [replace(c, id=first + i) for i, c in enumerate(cars)]
    return Scene(size_m, size_m, tuple(roads), tuple(lots), tuple(buildings), tuple(trees)), cars


def random_light(rng: np.random.Generator) -> Light:
    return Light(float(rng.uniform(0, 360)), float(rng.uniform(25, 75)), float(rng.uniform(0.7, 1.3)),
                 tuple(float(t) for t in rng.uniform(0.9, 1.1, 3)), float(rng.uniform(0.3, 0.7)),
                 float(rng.uniform(0, 0.3)))


# ---------------------------------------------------------------- crops and photometric damage

def _rotated_crop(image: np.ndarray, boxes_src: np.ndarray, centre: np.ndarray, angle_deg: float,
                  size: int) -> tuple[np.ndarray, np.ndarray]:
    """A `size`² crop rotated by `angle_deg` about `centre`, and (N, 4, 2) car corners moved with it.

    Corner convention (pixel (0, 0) spans [0, 1)²) on both sides; OpenCV's integer centres are
    converted at the matrix.
    """
    a = math.radians(angle_deg)
    rot = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
    t = centre - rot @ np.array([size / 2, size / 2])            # source = rot · crop + t
    to_source = np.hstack([rot, (rot @ [0.5, 0.5] + t - 0.5)[:, None]])
    crop = cv2.warpAffine(image, to_source, (size, size), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                          borderMode=cv2.BORDER_REFLECT)
    return crop, (boxes_src - t) @ rot       # rotᵀ · (p − t), row-vector form


def _labels(corners: np.ndarray, size: int) -> np.ndarray:
    """(N, 5) x1, y1, x2, y2, keep: clipped axis-aligned body boxes; keep = 0 marks boxes to ignore."""
    if len(corners) == 0:
        return np.zeros((0, 5), np.float32)
    lo, hi = corners.min(axis=1), corners.max(axis=1)
    clo, chi = np.clip(lo, 0, size), np.clip(hi, 0, size)
    visible = np.prod(np.clip(chi - clo, 0, None), axis=1) / np.prod(hi - lo, axis=1)
    out = np.hstack([clo, chi, (visible >= MIN_VISIBLE)[:, None]]).astype(np.float32)
    return out[visible > 0]


def clutter(rng: np.random.Generator, image: np.ndarray) -> np.ndarray:
    """Thin lines the simulator never draws: bare branches, wires, poles and their shadows.

    They cross cars too (labels are unchanged), so a car partly behind a branch is still a car
    and a tangle of twigs on a sidewalk is not one.
    """
    size = image.shape[0]
    layer = np.zeros(image.shape[:2], np.float32)
    for _ in range(int(rng.integers(1, 4))):
        if rng.random() < 0.6:                      # a branch: a wandering stroke with forks
            for _fork in range(int(rng.integers(1, 6))):
                p = rng.uniform(0, size, 2)
                heading = rng.uniform(0, 2 * np.pi)
                steps = int(rng.integers(4, 12))
                step = rng.uniform(0.03, 0.08) * size
                turns = np.cumsum(rng.normal(0, 0.4, steps)) + heading
                pts = p + np.cumsum(np.stack([np.cos(turns), np.sin(turns)], 1) * step, 0)
                cv2.polylines(layer, [np.vstack([p, pts]).astype(np.int32)], False, 1.0, int(rng.integers(1, 4)),
                              cv2.LINE_AA)
        else:                                       # a pole, wire or their shadow: one straight line
            a, b = rng.uniform(-0.2, 1.2, 2) * size, rng.uniform(-0.2, 1.2, 2) * size
            cv2.line(layer, a.astype(np.int32), b.astype(np.int32), 1.0, int(rng.integers(1, 5)), cv2.LINE_AA)
    tone = np.float32(rng.uniform(20, 90) if rng.random() < 0.8 else rng.uniform(170, 230))
    alpha = np.clip(layer, 0, 1)[..., None] * np.float32(rng.uniform(0.4, 0.9))
    return image * (1 - alpha) + tone * alpha


def damage(rng: np.random.Generator, image: np.ndarray) -> np.ndarray:
    """Camera and compression damage plus colour drift, so the simulator's clean look is not learned."""
    img = image.astype(np.float32)
    if rng.random() < 0.25:
        img = clutter(rng, img)
    if rng.random() < 0.25:                                     # a softer, resampled sensor
        f = rng.uniform(1.2, 2.0)
        small = cv2.resize(img, None, fx=1 / f, fy=1 / f, interpolation=cv2.INTER_AREA)
        img = cv2.resize(small, image.shape[1::-1], interpolation=cv2.INTER_LINEAR)
    k = int(rng.choice([0, 3, 5, 7], p=[0.4, 0.2, 0.2, 0.2]))
    if k:
        img = cv2.GaussianBlur(img, (k, k), 0)
    img *= rng.uniform(0.85, 1.15, 3).astype(np.float32) * np.float32(rng.uniform(0.75, 1.25))
    mean = img.mean()
    img = (img - mean) * np.float32(rng.uniform(0.6, 1.4)) + mean
    img = 255 * np.clip(img / 255, 0, 1) ** np.float32(rng.uniform(0.7, 1.5))
    img = np.clip(img, 0, 255).astype(np.uint8)
    if rng.random() < 0.7:
        hsv = cv2.cvtColor(img, cv2.COLOR_RGB2HSV).astype(np.float32)
        hsv[..., 0] = (hsv[..., 0] + rng.uniform(-12, 12)) % 180
        hsv[..., 1] *= rng.uniform(0.3, 1.3)
        img = cv2.cvtColor(np.clip(hsv, 0, 255).astype(np.uint8), cv2.COLOR_HSV2RGB)
    if rng.random() < 0.1:
        img = np.repeat(cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)[..., None], 3, axis=2)
    sigma = rng.uniform(0, 7)
    img = np.clip(img + rng.normal(0, sigma, img.shape), 0, 255).astype(np.uint8)
    if rng.random() < 0.85:
        ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, int(rng.integers(40, 96))])
        img = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)
    return img


def scene_crops(scene_seed: int, gsd: float | None, n_crops: int, recipe: Recipe) -> list[tuple[np.ndarray, np.ndarray]]:
    """Render one random scene and cut `n_crops` damaged, rotated crops with their labels.

    `gsd` None draws it from the recipe's range; held-out scenes pass a fixed one.
    """
    rng = np.random.default_rng(scene_seed)
    gsd = float(rng.uniform(*recipe.gsd_range)) if gsd is None else gsd
    scene, cars = random_scene(rng, recipe.scene_px * gsd)
    image = render_day(scene, cars, random_light(rng), gsd, seed=scene_seed)
    corners = car_corners(cars) if cars else np.zeros((0, 4, 2))
    cols, rows = world_to_pixel(corners[..., 0], corners[..., 1], scene.width_m, scene.height_m, gsd)
    corners_px = np.stack([cols, rows], axis=-1)
    out = []
    for _ in range(n_crops):
        angle = rng.uniform(0, 360)
        reach = recipe.crop_px / 2 * (abs(math.cos(math.radians(angle))) + abs(math.sin(math.radians(angle)))) + 1
        centre = rng.uniform(reach, image.shape[0] - reach, 2)
        if len(cars) and rng.random() < 0.6:       # most crops near a car, so empty crops stay a minority
            near = corners_px[rng.integers(len(cars))].mean(axis=0) + rng.normal(0, recipe.crop_px / 4, 2)
            centre = np.clip(near, reach, image.shape[0] - reach)
        crop, moved = _rotated_crop(image, corners_px.reshape(-1, 2), centre, angle, recipe.crop_px)
        out.append((damage(rng, crop), _labels(moved.reshape(-1, 4, 2), recipe.crop_px)))
    return out


def _worker_init() -> None:
    cv2.setNumThreads(1)


def make_dataset(seeds: list[int], gsds: list[float | None], n_crops: int, recipe: Recipe,
                 workers: int = 2) -> tuple[np.ndarray, list[np.ndarray]]:
    """Render scenes in worker processes (results in seed order, so the data set is reproducible)."""
    context = multiprocessing.get_context("spawn")
    images, labels = [], []
    with ProcessPoolExecutor(workers, mp_context=context, initializer=_worker_init) as pool:
        for crops in pool.map(scene_crops, seeds, gsds, [n_crops] * len(seeds), [recipe] * len(seeds), chunksize=4):
            for image, label in crops:
                images.append(image)
                labels.append(label)
    return np.stack(images), labels


# ---------------------------------------------------------------- targets and losses

def dihedral(image: np.ndarray, labels: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """One of the 8 rotations/flips of a square crop, with its boxes (exact, unlike a resampled rotation)."""
    size = image.shape[0]
    boxes = labels.copy()
    for _ in range(k % 4):                   # np.rot90: (x, y) → (y, size − x)
        image = np.rot90(image)
        x1, y1, x2, y2 = boxes[:, 0].copy(), boxes[:, 1].copy(), boxes[:, 2].copy(), boxes[:, 3].copy()
        boxes[:, 0], boxes[:, 1], boxes[:, 2], boxes[:, 3] = y1, size - x2, y2, size - x1
    if k >= 4:
        image = image[:, ::-1]
        boxes[:, [0, 2]] = size - boxes[:, [2, 0]]
    return np.ascontiguousarray(image), boxes


def targets(labels: list[np.ndarray], size: int, max_objects: int = 128) -> dict[str, torch.Tensor]:
    """CenterNet targets on the stride-4 grid: elliptical Gaussian heatmap, loss weights, centre cells.

    Gaussian widths follow the box (TTFNet's α = 0.54), so a thin car gets a thin peak. Boxes
    mostly outside the crop are neither car nor background: their cells get weight 0.
    """
    b, g = len(labels), size // STRIDE
    heat = np.zeros((b, 1, g, g), np.float32)
    weight = np.ones((b, 1, g, g), np.float32)
    index = np.zeros((b, max_objects), np.int64)
    mask = np.zeros((b, max_objects), np.float32)
    box_size = np.zeros((b, max_objects, 2), np.float32)
    offset = np.zeros((b, max_objects, 2), np.float32)
    for i, lab in enumerate(labels):
        for x1, y1, x2, y2, _ in lab[lab[:, 4] == 0]:
            weight[i, 0, int(y1 // STRIDE):int(math.ceil(y2 / STRIDE)), int(x1 // STRIDE):int(math.ceil(x2 / STRIDE))] = 0
        for j, (x1, y1, x2, y2, _) in enumerate(lab[lab[:, 4] == 1][:max_objects]):
            w, h = max(x2 - x1, 1.0), max(y2 - y1, 1.0)
            cx, cy = (x1 + x2) / 2 / STRIDE, (y1 + y2) / 2 / STRIDE
            ix, iy = min(int(cx), g - 1), min(int(cy), g - 1)
            sx, sy = max(0.54 * w / STRIDE / 6, 0.35), max(0.54 * h / STRIDE / 6, 0.35)
            rx, ry = int(3 * sx) + 1, int(3 * sy) + 1
            xs, ys = np.arange(max(ix - rx, 0), min(ix + rx + 1, g)), np.arange(max(iy - ry, 0), min(iy + ry + 1, g))
            gauss = np.exp(-((xs[None] - ix) ** 2) / (2 * sx * sx) - ((ys[:, None] - iy) ** 2) / (2 * sy * sy))
            window = heat[i, 0, ys[0]:ys[-1] + 1, xs[0]:xs[-1] + 1]
            np.maximum(window, gauss, out=window)
            heat[i, 0, iy, ix] = 1.0
            weight[i, 0, ys[0]:ys[-1] + 1, xs[0]:xs[-1] + 1] = 1.0
            index[i, j], mask[i, j] = iy * g + ix, 1.0
            box_size[i, j] = np.log([w, h])
            offset[i, j] = cx - ix, cy - iy
    return {k: torch.from_numpy(v) for k, v in
            dict(heat=heat, weight=weight, index=index, mask=mask, size=box_size, offset=offset).items()}


def losses(outputs: dict[str, torch.Tensor], target: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Penalty-reduced focal loss on the heatmap; L1 on log size and offset at the true centres."""
    logits, heat, weight = outputs["heatmap"], target["heat"], target["weight"]
    p = torch.sigmoid(logits).clamp(1e-4, 1 - 1e-4)
    pos = (heat == 1).float()
    pos_loss = -F.logsigmoid(logits) * (1 - p) ** 2 * pos
    neg_loss = -F.logsigmoid(-logits) * p ** 2 * (1 - heat) ** 4 * (1 - pos) * weight
    n_pos = pos.sum().clamp(min=1.0)
    mask = target["mask"][..., None]
    n_obj = mask.sum().clamp(min=1.0)

    def gathered(name: str) -> torch.Tensor:
        b, c = outputs[name].shape[:2]
        flat = outputs[name].view(b, c, -1)
        return flat.gather(2, target["index"][:, None].expand(b, c, -1)).transpose(1, 2)

    out = {"heatmap": (pos_loss.sum() + neg_loss.sum()) / n_pos,
           "size": (torch.abs(gathered("size") - target["size"]) * mask).sum() / n_obj,
           "offset": (torch.abs(gathered("offset") - target["offset"]) * mask).sum() / n_obj}
    out["total"] = out["heatmap"] + out["size"] + out["offset"]
    return out


# ---------------------------------------------------------------- evaluation

def average_precision(detections: list[np.ndarray], truths: list[np.ndarray], iou: float = 0.5) -> float:
    """AP of per-crop (N, 5) detections against (M, ≥4) truths, through the project's one metric."""
    dets = {str(i): [Detection(tuple(float(v) for v in d[:4]), float(d[4])) for d in det]
            for i, det in enumerate(detections)}
    return detection_scores(dets, {str(i): t[:, :4] for i, t in enumerate(truths)}, iou).ap


def detect_batch(model: CarNet, images: np.ndarray, batch: int = 32, score_threshold: float = 0.01) -> list[np.ndarray]:
    """Detections for a stack of crops whose sides are multiples of 32, post-processed as `predict` does."""
    model.eval()
    out = []
    with torch.inference_mode():
        for start in range(0, len(images), batch):
            x = torch.from_numpy(images[start:start + batch]).permute(0, 3, 1, 2).float().div_(255)
            out += [suppress_duplicates(d) for d in decode(model(x), score_threshold)]
    return out


# ---------------------------------------------------------------- training

def _schedule(step: int, recipe: Recipe) -> float:
    """Linear warm-up, then cosine decay to zero."""
    if step < recipe.warmup:
        return (step + 1) / recipe.warmup
    return 0.5 * (1 + math.cos(math.pi * (step - recipe.warmup) / max(1, recipe.iterations - recipe.warmup)))


KIT_CREDIT = ("KIT AIS Data Set (Karlsruhe Institute of Technology, IPF), CC-BY 3.0, "
              "via jekhor/aerial-cars-dataset train/")


def real_data(folder: Path, seed: int, recipe: Recipe) -> tuple[tuple[np.ndarray, list[np.ndarray]],
                                                               tuple[np.ndarray, list[np.ndarray]], dict]:
    """Damaged training crops from four images in five, clean held-out crops from the fifth, and their record."""
    train_images, held_images = split_held_out(read_yolo_folder(folder))
    images, labels = real_crops(train_images, recipe.real_crops, recipe.crop_px, recipe.real_scale, seed)
    rng = np.random.default_rng([seed, 13])
    images = np.stack([damage(rng, im) if rng.random() < 0.5 else im for im in images])
    held = [real_crops(held_images, recipe.real_held_out_crops, recipe.crop_px, (s, s), seed + 1)
            for s in recipe.real_held_out_scales]
    record = {"folder": "/".join(folder.resolve().parts[-2:]), "credit": KIT_CREDIT,
              "training_images": [im.name for im in train_images], "held_out_images": [im.name for im in held_images],
              "training_crops": len(images), "training_cars": sum(int(lab[:, 4].sum()) for lab in labels)}
    return (images, labels), (np.concatenate([h[0] for h in held]), [lab for h in held for lab in h[1]]), record


def _batch_indices(rng: np.random.Generator, recipe: Recipe, n_synthetic: int, n_real: int) -> list[tuple[bool, int]]:
    """(is_real, index) for one batch: a fixed share real when real crops are given."""
    k = round(recipe.batch * recipe.real_fraction) if n_real else 0
    return ([(False, int(i)) for i in rng.integers(0, n_synthetic, recipe.batch - k)]
            + [(True, int(i)) for i in rng.integers(0, n_real, k)])


def held_out_ap(model: CarNet, groups: dict[str, tuple[np.ndarray, list[np.ndarray]]]) -> dict[str, float]:
    """AP50 per named group of held-out crops, and over the synthetic ones together ("all")."""
    found = {name: detect_batch(model, images) for name, (images, _) in groups.items()}
    truth = {name: [lab[lab[:, 4] == 1, :4] for lab in labels] for name, (_, labels) in groups.items()}
    ap = {name: round(average_precision(found[name], truth[name]), 4) for name in groups}
    synthetic = [f"{g:g}" for g in VAL_GSDS]
    ap["all"] = round(average_precision([d for n in synthetic for d in found[n]], [t for n in synthetic for t in truth[n]]), 4)
    return ap


def _record_of(weights: Path) -> dict | None:
    """The training record beside `weights` (how they were made), so a fine-tuning chain stays reproducible."""
    path = weights.with_suffix(".json")
    return json.loads(path.read_text()) if path.is_file() else None


def train(seed: int, out: Path, recipe: Recipe, command: str, init: Path | None = None,
          real: Path | None = None) -> dict:
    """Generate data, train (from `init` weights if given), score the held-out crops, write weights and record."""
    start = time.perf_counter()
    torch.manual_seed(seed)
    torch.set_num_threads(2)
    torch.use_deterministic_algorithms(True)
    rng = np.random.default_rng([seed, 7])

    base = TRAIN_SEED_BASE + seed * SEEDS_PER_RUN
    train_seeds = list(range(base, base + recipe.scenes))
    images, labels = make_dataset(train_seeds, [None] * recipe.scenes, recipe.crops_per_scene, recipe)
    val_seeds = [VAL_SEED_BASE + 10_000 * k + i for k in range(len(VAL_GSDS)) for i in range(recipe.val_scenes_per_gsd)]
    val_gsds = [g for g in VAL_GSDS for _ in range(recipe.val_scenes_per_gsd)]
    val_images, val_labels = make_dataset(val_seeds, val_gsds, recipe.val_crops_per_scene, recipe)
    per_gsd = len(val_images) // len(VAL_GSDS)
    held_out = {f"{g:g}": (val_images[k * per_gsd:(k + 1) * per_gsd], val_labels[k * per_gsd:(k + 1) * per_gsd])
                for k, g in enumerate(VAL_GSDS)}
    real_train: tuple[np.ndarray, list[np.ndarray]] = (np.zeros((0,)), [])
    real_record = None
    if real is not None:
        real_train, real_held, real_record = real_data(real, seed, recipe)
        held_out["real"] = real_held
    generated = time.perf_counter()
    n_cars = sum(int(lab[:, 4].sum()) for lab in labels)
    print(f"data: {len(images)} synthetic training crops ({n_cars} cars, {sum(len(lab) == 0 for lab in labels)} "
          f"empty), {len(real_train[1])} real, {len(val_images)} + {len(held_out.get('real', ((), []))[1])} "
          f"held-out crops, {generated - start:.0f} s", flush=True)

    model = CarNet()
    if init is not None:
        model.load_state_dict(torch.load(init, map_location="cpu", weights_only=True))
        print(f"from {init}: held-out AP50 {held_out_ap(model, held_out)}", flush=True)
        model.train()
    optimiser = torch.optim.AdamW(model.parameters(), lr=recipe.lr, weight_decay=recipe.weight_decay)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimiser, lambda step: _schedule(step, recipe))
    curve, window = [], []
    model.train()
    for step in range(recipe.iterations):
        picks = _batch_indices(rng, recipe, len(images), len(real_train[1]))
        flips = rng.integers(0, 8, len(picks))
        batch = [dihedral(real_train[0][i], real_train[1][i], k) if is_real else dihedral(images[i], labels[i], k)
                 for (is_real, i), k in zip(picks, flips)]
        x = torch.from_numpy(np.stack([im for im, _ in batch])).permute(0, 3, 1, 2).float().div_(255)
        loss = losses(model(x), targets([lab for _, lab in batch], recipe.crop_px))
        optimiser.zero_grad(set_to_none=True)
        loss["total"].backward()
        optimiser.step()
        scheduler.step()
        window.append([loss[k].item() for k in ("total", "heatmap", "size", "offset")])
        if (step + 1) % 100 == 0 or step + 1 == recipe.iterations:
            mean = np.mean(window, axis=0)
            curve.append({"iteration": step + 1, **{k: round(float(v), 4) for k, v in
                                                    zip(("total", "heatmap", "size", "offset"), mean)}})
            window = []
            elapsed = time.perf_counter() - generated
            print(f"iter {step + 1}/{recipe.iterations}  loss {mean[0]:.3f} (heatmap {mean[1]:.3f}, size {mean[2]:.3f}, "
                  f"offset {mean[3]:.3f})  lr {scheduler.get_last_lr()[0]:.2e}  {elapsed:.0f} s", flush=True)
    trained = time.perf_counter()

    model.eval()
    ap = held_out_ap(model, held_out)
    print(f"held-out AP50: {ap}", flush=True)

    out.parent.mkdir(parents=True, exist_ok=True)
    torch.save(model.state_dict(), out)
    record = {
        "command": command, "seed": seed, "iterations": recipe.iterations, "recipe": asdict(recipe),
        "init": None if init is None else {"file": init.name, "sha256": file_sha256(init), "record": _record_of(init)},
        "data": {"training_crops": len(images), "training_cars": n_cars,
                 "empty_crops": sum(len(lab) == 0 for lab in labels),
                 "scene_seeds": [train_seeds[0], train_seeds[-1]],
                 "held_out_scene_seeds": [val_seeds[0], val_seeds[-1]], "held_out_crops": len(val_images),
                 "held_out_cars": sum(int(lab[:, 4].sum()) for lab in val_labels), "held_out_gsd_m": list(VAL_GSDS),
                 "real": real_record},
        "held_out_ap50": ap, "loss_curve": curve,
        "parameters": sum(p.numel() for p in model.parameters()),
        "seconds": {"data": round(generated - start, 1), "training": round(trained - generated, 1),
                    "total": round(time.perf_counter() - start, 1)},
        "torch": torch.__version__, "threads": torch.get_num_threads(),
    }
    out.with_suffix(".json").write_text(json.dumps(record, indent=1) + "\n")
    return record


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description="Train the built-in CarNet car detector on simulator renders "
                                                 "(and real KIT AIS crops with --real).")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path("keyregion/detection/weights/carnet.pt"))
    parser.add_argument("--iterations", type=int, default=Recipe.iterations)
    parser.add_argument("--scenes", type=int, default=Recipe.scenes)
    parser.add_argument("--init", type=Path, help="start from these weights (fine-tuning)")
    parser.add_argument("--real", type=Path, help="aerial-cars/train: real KIT AIS crops in every batch (CC-BY 3.0)")
    parser.add_argument("--real-fraction", type=float, default=0.5)
    parser.add_argument("--lr", type=float, default=Recipe.lr)
    parser.add_argument("--warmup", type=int, default=Recipe.warmup)
    args = parser.parse_args(argv)
    recipe = replace(Recipe(), iterations=args.iterations, scenes=args.scenes, lr=args.lr, warmup=args.warmup,
                     real_fraction=args.real_fraction if args.real else 0.0)
    command = "python -m keyregion.bench.training " + " ".join(sys.argv[1:] if argv is None else argv)
    record = train(args.seed, args.out, recipe, command, init=args.init, real=args.real)
    print(f"wrote {args.out} and {args.out.with_suffix('.json')} in {record['seconds']['total']:.0f} s")


if __name__ == "__main__":
    main()
