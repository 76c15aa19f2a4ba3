"""The re-identification encoder: backbones and their weights, the Omni-Modeler estimator, canonical crops."""

from __future__ import annotations

import json
import threading
import time

import cv2
import numpy as np
import pytest
import torch
from sklearn.base import clone

from keyregion.dictionary import MATRICES, encoder_matrix
from keyregion.encoders import BACKBONES, Crop, OmniModeler, load_backbone, load_vgg11, prepare_crop, random_vgg11
from keyregion.encoders.backbones import backbone_class
from keyregion.encoders.crops import FOOTPRINT_M
from keyregion.encoders.vgg import TAPS
from keyregion.errors import InputError

SMALL = dict(layers=("conv2", "conv3"), n_letters=8, n_words=8, crop_size=(64, 32), target_gsd_m=0.1,
             max_samples=3000, colour_weight=1.0)


def car_scene(angle_deg: float, colour=(200, 40, 40), scale: float = 1.0, seed: int = 0):
    """A 4.5 × 1.8 m car-like box with a dark windscreen on textured asphalt at 0.1 m/px / `scale`."""
    rng = np.random.default_rng(seed)
    side = int(160 * scale)
    img = np.clip(rng.normal(95, 6, (side, side, 1)) + np.zeros(3), 0, 255).astype(np.uint8)
    img = cv2.GaussianBlur(img, (0, 0), 1.0 * scale)
    c, a = np.array([side / 2, side / 2]), np.radians(angle_deg)
    u = np.array([np.cos(a), np.sin(a)])

    def rect(centre, size, fill):
        pts = cv2.boxPoints(((float(centre[0]), float(centre[1])), (size[0] * scale, size[1] * scale), angle_deg))
        cv2.fillPoly(img, [np.round(pts * 16).astype(np.int32)], fill, cv2.LINE_AA, shift=4)
        return pts

    body = rect(c, (45, 18), colour)
    rect(c + 10 * scale * u, (6, 15), (25, 25, 35))
    rect(c - 14 * scale * u, (4, 14), (60, 20, 20))
    x, y, w, h = cv2.boundingRect(np.round(body).astype(np.int32))
    return img, (x, y, x + w, y + h)


@pytest.fixture(scope="module")
def fitted() -> tuple[OmniModeler, list]:
    crops = [prepare_crop(*car_scene(a, col, seed=i), gsd_m=0.1, target_gsd_m=0.1, size=(64, 32))
             for i, (a, col) in enumerate([(0, (200, 40, 40)), (30, (40, 60, 190)), (75, (230, 230, 225)),
                                           (120, (30, 30, 30)), (160, (40, 150, 60)), (200, (150, 150, 150))])]
    return OmniModeler(**SMALL).fit(crops), crops


def torchvision_style_file(path, seed: int = 7) -> dict:
    state = {f"features.{k}": v for k, v in random_vgg11(seed).features.state_dict().items()}
    state |= {"classifier.0.weight": torch.zeros(4, 4), "classifier.0.bias": torch.zeros(4)}
    torch.save(state, path)
    return state


def test_torchvision_state_dict_loads_strictly_and_changes_the_output(tmp_path):
    path = tmp_path / "vgg11-0000.pth"
    state = torchvision_style_file(path)
    loaded = load_vgg11(path)
    assert torch.equal(loaded.features[18].weight, state["features.18.weight"])
    x = np.random.default_rng(0).integers(0, 255, (1, 32, 32, 3), dtype=np.uint8)
    assert not torch.allclose(loaded.tap(x, ("conv3",))["conv3"], random_vgg11(0).tap(x, ("conv3",))["conv3"])
    assert loaded.backbone_id.startswith("vgg11-pretrained:")


@pytest.mark.parametrize("content", ["garbage", "wrong-shape", "not-a-dict", "missing"])
def test_bad_weights_file_raises_input_error_naming_it(tmp_path, content):
    path = tmp_path / f"{content}.pth"
    if content == "garbage":
        path.write_bytes(b"this is not a checkpoint")
    elif content == "wrong-shape":
        state = {f"features.{k}": v for k, v in random_vgg11(0).features.state_dict().items()}
        state["features.3.weight"] = torch.zeros(128, 32, 3, 3)
        torch.save(state, path)
    elif content == "not-a-dict":
        torch.save([torch.zeros(3)], path)
    with pytest.raises(InputError, match=str(path).replace(".", r"\.")):
        load_vgg11(path)


def test_backbone_id_and_hash_differ_between_seeds_and_between_files(tmp_path):
    a, b = random_vgg11(0), random_vgg11(1)
    assert a.backbone_id == "vgg11-random:seed0" and a.backbone_id != b.backbone_id
    assert a.weights_sha256 != b.weights_sha256 and a.weights_sha256 == random_vgg11(0).weights_sha256
    torchvision_style_file(tmp_path / "a.pth", seed=1)
    torchvision_style_file(tmp_path / "b.pth", seed=2)
    assert load_vgg11(tmp_path / "a.pth").backbone_id != load_vgg11(tmp_path / "b.pth").backbone_id


def test_layers_sit_at_torchvision_indices():
    features = random_vgg11(0).features
    kinds = {i: type(m).__name__ for i, m in enumerate(features)}
    assert [i for i, k in kinds.items() if k == "Conv2d"] == [0, 3, 6, 8, 11, 13, 16, 18]
    assert [i for i, k in kinds.items() if k == "MaxPool2d"] == [2, 5, 10, 15, 20]
    assert all(kinds[i + 1] == "ReLU" for i in (0, 3, 6, 8, 11, 13, 16, 18))


def test_taps_are_the_named_relu_outputs():
    x = np.zeros((2, 64, 128, 3), np.uint8)
    out = random_vgg11(0).tap(x, ("conv3", "conv5"))
    assert out["conv3"].shape == (2, 256, 16, 32) and out["conv5"].shape == (2, 512, 4, 8)
    assert TAPS["conv3"] == 9 and all(float(t.min()) >= 0 for t in out.values())
    with pytest.raises(InputError, match="conv9"):
        random_vgg11(0).tap(x, ("conv9",))


def test_fit_transform_gives_l2_normalised_float32_sentences(fitted):
    model, crops = fitted
    x = model.transform(crops)
    assert x.shape == (len(crops), 2 * 8 + 12 * 4 * 4) and x.dtype == np.float32
    assert np.allclose(np.linalg.norm(x, axis=1), 1.0, atol=1e-5)
    plain = model.transform([c.image for c in crops[:2]])  # plain arrays are canonicalised too
    assert plain.shape == (2, x.shape[1])


def test_fixed_random_state_fits_the_same_encoder(fitted):
    model, crops = fitted
    again = OmniModeler(**SMALL).fit(crops)
    assert np.array_equal(again.transform(crops), model.transform(crops))


def test_is_a_scikit_learn_estimator(fitted):
    copy = clone(fitted[0])
    assert copy.get_params() == fitted[0].get_params() and not hasattr(copy, "layer_models_")
    assert copy.set_params(n_words=5).n_words == 5


def test_state_through_json_reproduces_transform_exactly(fitted):
    """The fitted matrices are float32 and stored as float32: a dictionary's descriptors are what its encoder gives."""
    model, crops = fitted
    state = json.loads(json.dumps(model.get_state()))
    assert {block["dtype"] for layer in state["layers"].values() for block in layer.values()
            if isinstance(block, dict)} == {"<f4"}
    assert np.array_equal(OmniModeler.from_state(state).transform(crops), model.transform(crops))


def test_an_encoder_state_of_version_1_still_encodes_alike(fitted):
    """Version 1 kept the matrices as lists of numbers to 8 significant digits."""
    model, crops = fitted
    state = json.loads(json.dumps(model.get_state()))
    for layer in state["layers"].values():
        for key, ndim in MATRICES.items():
            layer[key] = np.vectorize(lambda v: float(f"{v:.8g}"))(encoder_matrix(key, layer[key], ndim)).tolist()
    state["version"] = 1
    assert np.allclose(OmniModeler.from_state(state).transform(crops), model.transform(crops), atol=1e-6)


def test_state_refuses_another_backbone(fitted):
    state = json.loads(json.dumps(fitted[0].get_state()))
    state["params"]["backbone_seed"] = 1
    with pytest.raises(InputError, match="fitted on backbone vgg11-random:seed0"):
        OmniModeler.from_state(state)


def test_unfitted_transform_says_what_to_do():
    with pytest.raises(InputError, match="not fitted"):
        OmniModeler(**SMALL).transform([np.zeros((32, 64, 3), np.uint8)])


def test_rotated_car_is_canonicalised_to_the_same_descriptor(fitted):
    model = fitted[0]
    level, turned = (prepare_crop(*car_scene(a, seed=9), gsd_m=0.1, target_gsd_m=0.1, size=(64, 32))
                     for a in (0, 37))
    assert abs(turned.angle_deg - 37) < 5 or abs(abs(turned.angle_deg - 37) - 180) < 5
    a, b = model.transform([level, turned])
    assert float(a @ b) > 0.9


def test_finer_crop_is_resampled_to_the_target_ground_resolution():
    coarse = prepare_crop(*car_scene(37), gsd_m=0.1)
    fine = prepare_crop(*car_scene(37, scale=2.0), gsd_m=0.05)
    assert coarse.image.shape == fine.image.shape == (64, 128, 3)
    diff = np.abs(coarse.image.astype(float) - fine.image.astype(float)).mean()
    assert diff < 12 and abs(coarse.angle_deg - fine.angle_deg) < 5


# -- backbones ------------------------------------------------------------------------------

TINY = dict(n_letters=6, n_words=6, crop_size=(64, 32), target_gsd_m=0.1, max_samples=2000, colour_weight=1.0)


def loaded(name: str):
    """The backbone, or a skip where its weights package is not installed here."""
    try:
        return load_backbone(name)
    except InputError as e:
        if "pip install" in str(e):
            pytest.skip(str(e))
        raise


@pytest.fixture(scope="module")
def tiny_crops(fitted) -> list:
    crops = fitted[1]
    return crops + [Crop(np.ascontiguousarray(c.image[::-1]), c.gsd_m) for c in crops]  # 12 crops, still tiny


@pytest.mark.parametrize("name", list(BACKBONES))
def test_every_tap_has_its_declared_shape(name):
    backbone = loaded(name)
    x = np.random.default_rng(0).integers(0, 255, (2, 32, 64, 3), dtype=np.uint8)
    out = backbone.tap(x, tuple(backbone.TAPS))
    assert list(out) == list(backbone.TAPS)
    for layer, maps in out.items():
        assert tuple(maps.shape) == (2, *backbone.map_shape(layer, 32, 64)), layer
        assert maps.dtype == torch.float32 and torch.isfinite(maps).all()
    assert set(backbone.DEFAULT_LAYERS) <= set(backbone.TAPS) and len(backbone.weights_sha256) == 64


@pytest.fixture(scope="module")
def fitted_on(tiny_crops):
    """name → a tiny Omni-Modeler fitted on that backbone's default taps (vgg11: conv2, conv3, to stay fast)."""
    cache: dict[str, OmniModeler] = {}

    def fit(name: str) -> OmniModeler:
        if name not in cache:
            loaded(name)
            layers = ("conv2", "conv3") if name == "vgg11" else None
            cache[name] = OmniModeler(backbone=name, layers=layers, **TINY).fit(tiny_crops)
        return cache[name]
    return fit


@pytest.mark.parametrize("name", list(BACKBONES))
def test_state_round_trip_rebuilds_the_same_backbone(name, fitted_on, tiny_crops):
    model = fitted_on(name)
    state = json.loads(json.dumps(model.get_state()))
    assert state["params"]["backbone"] == state["backbone"]["name"] == name
    assert state["params"]["layers"] == list(model.layers or backbone_class(name).DEFAULT_LAYERS)
    assert set(state["backbone"]["taps"]) == set(state["layers"])
    restored = OmniModeler.from_state(state)
    assert restored.network.weights_sha256 == model.network.weights_sha256
    assert np.allclose(restored.transform(tiny_crops), model.transform(tiny_crops), atol=1e-5)


@pytest.mark.parametrize("name", list(BACKBONES))
def test_a_wrong_weights_hash_is_refused(name, fitted_on):
    state = json.loads(json.dumps(fitted_on(name).get_state()))
    state["backbone"]["weights_sha256"] = "0" * 64
    with pytest.raises(InputError, match=f"fitted on backbone {name}") as e:
        OmniModeler.from_state(state)
    assert "\n" not in str(e.value)


def test_a_dictionary_from_before_named_backbones_still_loads(fitted):
    model, crops = fitted
    state = json.loads(json.dumps(model.get_state()))
    del state["params"]["backbone"], state["backbone"]["config"], state["backbone"]["taps"]
    assert np.allclose(OmniModeler.from_state(state).transform(crops), model.transform(crops), atol=1e-5)


def test_an_unknown_backbone_is_refused_with_the_choices(fitted):
    with pytest.raises(InputError, match="unknown backbone 'resnet50': choose one of vgg11, xfeat"):
        OmniModeler(backbone="resnet50", **TINY).fit(fitted[1])
    with pytest.raises(InputError, match="unknown backbone"):
        load_backbone("resnet50")
    state = json.loads(json.dumps(fitted[0].get_state()))
    state["params"]["backbone"] = state["backbone"]["name"] = "resnet50"
    with pytest.raises(InputError, match="unknown backbone 'resnet50'"):
        OmniModeler.from_state(state)


@pytest.mark.parametrize("name", list(BACKBONES))
def test_the_default_crop_is_the_backbones_own_over_the_same_ground_and_is_stored_as_numbers(name):
    model = OmniModeler(backbone=name)
    width, height = model.crop_px
    backbone_class(name).check_size(width, height)
    assert (width * model.crop_gsd_m, height * model.crop_gsd_m) == pytest.approx(FOOTPRINT_M)
    stored = model._stored_params()
    assert (stored["crop_size"], stored["target_gsd_m"]) == ([width, height], model.crop_gsd_m)


def test_a_state_without_a_crop_size_is_read_as_the_crop_it_was_made_with(fitted):
    """Before each backbone had its own crop, every encoder cut 128 × 64 at 0.05 m/px."""
    state = json.loads(json.dumps(fitted[0].get_state()))
    del state["params"]["crop_size"], state["params"]["target_gsd_m"]
    model = OmniModeler.from_state(state)
    assert (model.crop_px, model.crop_gsd_m) == ((128, 64), 0.05)


def test_layers_and_crop_size_are_checked_against_the_backbone(fitted):
    with pytest.raises(InputError, match="xfeat layers \\['conv3'\\]: choose from block1"):
        OmniModeler(backbone="xfeat", **{**TINY, "layers": ("conv3",)}).fit(fitted[1])
    with pytest.raises(InputError, match="crop size 60×32: the xfeat backbone takes sides that are multiples of 32"):
        OmniModeler(backbone="xfeat", **{**TINY, "crop_size": (60, 32)}).fit(fitted[1])


def test_a_weights_file_that_does_not_fit_names_the_file(tmp_path):
    loaded("xfeat")
    path = tmp_path / "vgg.pth"
    torchvision_style_file(path)
    with pytest.raises(InputError, match="xfeat weights file .*vgg.pth does not fit xfeat"):
        load_backbone("xfeat", path)


def test_kr_map_offers_every_backbone():
    from click.testing import CliRunner

    from keyregion.cli.map import map_command
    result = CliRunner().invoke(map_command, ["FLIGHT", "-o", "x.json", "--backbone", "resnet50"])
    assert result.exit_code == 2 and all(name in result.output for name in BACKBONES)


@pytest.mark.parametrize("name", list(BACKBONES))
def test_onnx_runtime_gives_the_torch_descriptors(name, fitted_on, tiny_crops, monkeypatch):
    model = fitted_on(name)
    monkeypatch.setenv("KEYREGION_PRECISION", "float32")
    monkeypatch.setenv("KEYREGION_RUNTIME", "torch")
    with_torch = model.transform(tiny_crops)
    monkeypatch.setenv("KEYREGION_RUNTIME", "onnx")
    with_onnx = model.transform(tiny_crops)
    assert any(type(s).__name__ == "OnnxTaps" for s in model.network._sessions.values()), "ONNX Runtime was not used"
    assert np.allclose(with_onnx, with_torch, atol=1e-5)


def test_an_onnx_export_of_other_weights_is_replaced(tmp_path, monkeypatch):
    from keyregion.encoders.runtime import cache_folder, export, onnx_taps

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    backbone, other = load_backbone("vgg11", seed=0), load_backbone("vgg11", seed=1)
    onnx_taps(backbone, ("conv2",), 32, 64)
    (path,) = cache_folder().glob("*.onnx")
    export(other, ("conv2",), 32, 64, path)       # the file of seed 0 now holds seed 1's graph
    taps = onnx_taps(backbone, ("conv2",), 32, 64)
    assert taps.weights_sha256 == backbone.weights_sha256 != other.weights_sha256


def test_threads_that_first_use_a_backbone_together_share_one_runtime(monkeypatch):
    """Dask's in-process workers are threads: two exporting one cache file at once once fell back to torch."""
    from keyregion.encoders import backbones

    built, started = [], threading.Barrier(2)

    def slow_build(*args, **kwargs):
        built.append(threading.get_ident())
        time.sleep(0.2)   # long enough for the other thread to arrive
        return object()

    monkeypatch.setattr(backbones, "onnx_taps", slow_build)
    backbone, got = load_backbone("vgg11", seed=3), []

    def first_use():
        started.wait()
        got.append(backbone._compiled(("conv2",), 32, 64, None))

    workers = [threading.Thread(target=first_use) for _ in range(2)]
    for w in workers:
        w.start()
    for w in workers:
        w.join()
    assert len(built) == 1 and got[0] is got[1]


def _int8_sessions(model) -> list:
    return [s for s in model.network._sessions.values() if s is not None and "-int8-" in s.path.name]


def test_int8_encoding_stays_close_to_float32_and_travels_in_the_state(fitted, monkeypatch):
    model, crops = fitted
    assert model.activation_ranges_, "fitting measured no activation ranges"
    monkeypatch.setenv("KEYREGION_PRECISION", "float32")
    exact = model.transform(crops)
    monkeypatch.setenv("KEYREGION_PRECISION", "int8")
    int8 = model.transform(crops)
    assert _int8_sessions(model), "the int8 graph was not used"
    cosines = (exact * int8).sum(axis=1)
    assert cosines.min() > 0.97 and not np.allclose(exact, int8, atol=1e-5)
    again = OmniModeler.from_state(json.loads(json.dumps(model.get_state())))
    assert np.allclose(again.transform(crops), int8, atol=1e-6)   # the state rounds to float32 precision


def test_an_encoder_without_activation_ranges_encodes_in_float32(fitted, monkeypatch):
    model, crops = fitted
    state = json.loads(json.dumps(model.get_state()))
    del state["backbone"]["activation_ranges"]
    old = OmniModeler.from_state(state)
    monkeypatch.setenv("KEYREGION_PRECISION", "float32")
    assert np.allclose(old.transform(crops), model.transform(crops), atol=1e-6)
    monkeypatch.setenv("KEYREGION_PRECISION", "int8")
    old.transform(crops)
    assert not _int8_sessions(old)


@pytest.mark.parametrize("ranges", [{"x": [0.0]}, {"x": [1.0, 2.0]}, {"x": ["a", 1.0]}, [[0.0, 1.0]]])
def test_damaged_activation_ranges_are_refused_in_one_line(fitted, ranges):
    state = json.loads(json.dumps(fitted[0].get_state()))
    state["backbone"]["activation_ranges"] = ranges
    with pytest.raises(InputError, match="activation_ranges"):
        OmniModeler.from_state(state)


def test_ranges_measured_on_another_graph_fall_back_to_float32_with_a_warning(fitted, monkeypatch):
    model, crops = fitted
    state = json.loads(json.dumps(model.get_state()))
    state["backbone"]["activation_ranges"] = {f"other/{k}": v for k, v in state["backbone"]["activation_ranges"].items()}
    foreign = OmniModeler.from_state(state)
    monkeypatch.setenv("KEYREGION_PRECISION", "float32")
    exact = foreign.transform(crops)
    monkeypatch.setenv("KEYREGION_PRECISION", "int8")
    with pytest.warns(UserWarning, match="does not quantize to int8"):
        assert np.array_equal(foreign.transform(crops), exact)
