"""ALIKED without its dense map gives kornia's keypoints, scores and descriptors."""

from __future__ import annotations

import numpy as np
import pytest

from keyregion.matchers import lightglue as lightglue_module
from tests.test_registration import _texture

torch = pytest.importorskip("torch")
pytest.importorskip("kornia")
from keyregion.matchers.aliked import describe  # noqa: E402


@pytest.fixture(scope="module", params=["aliked-rot", "aliked"])
def net(request):
    kind = lightglue_module.KINDS[request.param]
    path = lightglue_module.package_weights(kind, kind.extractor)
    if path is None:
        pytest.skip(f"no ALIKED weights: {lightglue_module.LIGHTGLUE_HINT}")
    return lightglue_module._load_extractor(request.param, path, lightglue_module._sha256(path))


def _image(height: int, width: int, channels: int) -> torch.Tensor:
    """A textured (1, C, H, W) image of odd size (padded inside ALIKED to multiples of 32), in [0, 1]."""
    rgb = _texture(max(height, width), seed=height + width)[:height, :width, :channels].astype(np.float32) / 255.0
    return torch.from_numpy(np.ascontiguousarray(np.moveaxis(rgb, 2, 0)))[None]


@pytest.mark.parametrize("size, channels, top_k", [((241, 425), 3, 448), ((200, 130), 1, 300), ((97, 64), 3, 40)])
def test_sparse_aliked_equals_kornias_forward(net, size, channels, top_k):
    image = _image(*size, channels)
    net.dkd.top_k = top_k
    with torch.inference_mode():
        ref = net(image)[0]
        keypoints, descriptors, scores = describe(net, image)
    assert len(keypoints) == len(ref.keypoints) > 0.5 * top_k
    # float rounding may move a maximum between two pixels of (nearly) equal score: rarely, by one pixel
    shift = (keypoints - ref.keypoints).abs().max(dim=1).values.numpy()
    same = shift < 1e-3
    assert same.mean() > 0.99 and shift.max() < 1.5
    np.testing.assert_allclose(scores.numpy(), ref.keypoint_scores.numpy(), atol=1e-3)
    np.testing.assert_allclose(descriptors.numpy()[same], ref.descriptors.numpy()[same], atol=1e-4)


def test_sparse_aliked_of_a_blank_image_has_no_features(net):
    net.dkd.top_k = 50
    with torch.inference_mode():
        keypoints, descriptors, scores = describe(net, torch.full((1, 1, 16, 16), 0.5))
    assert keypoints.shape == (0, 2) and descriptors.shape == (0, 128) and scores.shape == (0,)
