"""CarNet: shapes through `predict`, heatmap decoding, weight loading errors, the shipped weights, and its ONNX Runtime path."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from keyregion.detection.builtin import CarNetDetectionModel, OnnxCarNet, export_onnx, load_onnx_carnet
from keyregion.detection.carnet import STRIDE, WEIGHTS_PATH, CarNet, decode, load_carnet, predict
from keyregion.evaluation import box_iou
from keyregion.errors import InputError
from keyregion.sim.fly import car_corners
from keyregion.sim.render import Light, render_day, world_to_pixel
from keyregion.sim.scene import Car, ParkingLot, Scene, Stall

GSD = 0.08


@pytest.fixture(scope="module")
def untrained() -> CarNet:
    torch.manual_seed(0)
    return CarNet().eval()


@pytest.mark.parametrize("height, width", [(37, 53), (64, 64), (101, 250)])
def test_predict_takes_any_image_size_and_keeps_boxes_inside(untrained, height, width):
    image = np.random.default_rng(1).integers(0, 256, (height, width, 3), dtype=np.uint8)
    dets = predict(untrained, image, score_threshold=0.0)
    assert dets.ndim == 2 and dets.shape[1] == 5 and dets.dtype == np.float32
    assert len(dets) > 0
    assert (dets[:, [0, 2]] >= 0).all() and (dets[:, [0, 2]] <= width).all()
    assert (dets[:, [1, 3]] >= 0).all() and (dets[:, [1, 3]] <= height).all()


def test_forward_gives_stride_4_maps(untrained):
    with torch.inference_mode():
        out = untrained(torch.rand(2, 3, 64, 96))
    assert out["heatmap"].shape == (2, 1, 16, 24)
    assert out["size"].shape == out["offset"].shape == (2, 2, 16, 24)


def test_predict_rejects_a_non_rgb_image(untrained):
    with pytest.raises(InputError, match="uint8 RGB"):
        predict(untrained, np.zeros((32, 32), np.uint8))


def test_decode_puts_a_box_of_the_regressed_size_at_the_heatmap_peak():
    heat = torch.full((1, 1, 32, 48), -10.0)
    heat[0, 0, 10, 20] = 3.0
    heat[0, 0, 10, 21] = 1.0                        # a shoulder of the same peak: suppressed
    size = torch.zeros(1, 2, 32, 48)
    size[0, :, 10, 20] = torch.log(torch.tensor([40.0, 16.0]))
    offset = torch.zeros(1, 2, 32, 48)
    offset[0, :, 10, 20] = torch.tensor([0.25, 0.5])
    (dets,) = decode({"heatmap": heat, "size": size, "offset": offset}, score_threshold=0.05)
    assert dets.shape == (1, 5)
    cx, cy = (20 + 0.25) * STRIDE, (10 + 0.5) * STRIDE
    np.testing.assert_allclose(dets[0, :4], [cx - 20, cy - 8, cx + 20, cy + 8], atol=1e-4)
    assert dets[0, 4] == pytest.approx(1 / (1 + math.exp(-3.0)), abs=1e-6)


def test_load_carnet_names_a_missing_file_and_how_to_make_it(tmp_path):
    missing = tmp_path / "nowhere.pt"
    with pytest.raises(InputError, match="nowhere.pt.*keyregion.bench.training"):
        load_carnet(missing)


def test_load_carnet_rejects_a_garbage_file(tmp_path):
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"not a state dict" * 10)
    with pytest.raises(InputError, match="garbage.pt"):
        load_carnet(garbage)


def _tiny_lot() -> tuple[Scene, list[Car]]:
    """A 30 m × 20 m lot: two facing rows of stalls, some of them taken, cars of several kinds and colours."""
    stalls = [Stall(e, n, heading) for n, heading in ((4.25, 0.0), (-4.25, 180.0)) for e in np.arange(-12.15, 12.2, 2.7)]
    lot = ParkingLot((0.0, 0.0), (28.0, 18.0), 0.0, tuple(stalls))
    specs = [(0, "sedan", "white", (232, 233, 230), 4.7, 1.8), (2, "suv", "black", (22, 23, 26), 4.8, 1.9),
             (3, "pickup", "red", (150, 22, 26), 5.6, 2.05), (6, "hatchback", "silver", (170, 173, 176), 4.1, 1.76),
             (10, "van", "blue", (32, 62, 128), 5.1, 1.98), (12, "sedan", "grey", (96, 99, 104), 4.8, 1.82),
             (15, "suv", "white", (232, 233, 230), 4.9, 1.9), (17, "sedan", "beige", (190, 175, 145), 4.6, 1.8)]
    cars = [Car(i, stalls[k].e, stalls[k].n, stalls[k].heading_deg + 3.0 * (i % 3 - 1), kind, length, width, 1.5, color, rgb)
            for i, (k, kind, color, rgb, length, width) in enumerate(specs)]
    return Scene(30.0, 20.0, (), (lot,), (), ()), cars


def test_shipped_weights_find_the_cars_of_a_tiny_rendered_lot():
    scene, cars = _tiny_lot()
    image = render_day(scene, cars, Light(200.0, 50.0, 1.0, (1.02, 1.0, 0.97), 0.55, 0.05), GSD, seed=1234)
    corners = car_corners(cars)
    cols, rows = world_to_pixel(corners[..., 0], corners[..., 1], scene.width_m, scene.height_m, GSD)
    truth = np.stack([cols.min(1), rows.min(1), cols.max(1), rows.max(1)], axis=1)
    dets = predict(load_carnet(), image, score_threshold=0.3)
    iou = box_iou(truth, dets[:, :4]) if len(dets) else np.zeros((len(truth), 0))
    recall = float((iou.max(axis=1, initial=0.0) >= 0.5).mean())
    precision = float((iou.max(axis=0, initial=0.0) >= 0.5).mean()) if len(dets) else 0.0
    assert recall >= 0.8, (recall, dets)
    assert precision >= 0.8, (precision, dets)


def _render_tiny_lot() -> np.ndarray:
    scene, cars = _tiny_lot()
    return render_day(scene, cars, Light(200.0, 50.0, 1.0, (1.02, 1.0, 0.97), 0.55, 0.05), GSD, seed=1234)


def test_the_shipped_onnx_export_gives_the_torch_boxes():
    pytest.importorskip("onnxruntime")
    onnx_model = load_onnx_carnet()
    assert isinstance(onnx_model, OnnxCarNet), "carnet.onnx is missing or stale: python -m keyregion.detection.builtin"
    image = _render_tiny_lot()
    expected, got = predict(load_carnet(), image, score_threshold=0.3), predict(onnx_model, image, score_threshold=0.3)
    assert len(expected) >= 6
    np.testing.assert_allclose(got, expected, atol=1e-3)
    assert isinstance(CarNetDetectionModel(confidence_threshold=0.3).model, OnnxCarNet)


def test_an_export_serves_only_the_weights_it_was_made_from(tmp_path, untrained):
    pytest.importorskip("onnxruntime")
    pytest.importorskip("onnx")
    weights = tmp_path / "mine.pt"
    weights.write_bytes(WEIGHTS_PATH.read_bytes())
    assert export_onnx(weights) == tmp_path / "mine.onnx"
    image = _render_tiny_lot()
    expected = predict(load_carnet(weights), image, score_threshold=0.3)
    np.testing.assert_allclose(predict(load_onnx_carnet(weights), image, score_threshold=0.3), expected, atol=1e-3)

    torch.save(untrained.state_dict(), weights)      # retrained weights, old export: back to torch
    with pytest.warns(UserWarning, match="not exported from"):
        model = CarNetDetectionModel(model_path=str(weights), confidence_threshold=0.3).model
    assert isinstance(model, CarNet)
