"""The re-identification benchmark's row names: a backbone, or a backbone at another crop size."""

import pytest

from keyregion.bench.reid import backbone_params


@pytest.mark.parametrize("name, params", [("disk", {"backbone": "disk"}),
                                          ("vgg11@128x64", {"backbone": "vgg11", "crop_size": (128, 64)})])
def test_a_row_name_gives_the_backbone_and_its_crop_size(name, params):
    assert backbone_params(name) == params


def test_a_malformed_crop_size_names_the_form_to_write():
    with pytest.raises(ValueError, match="BACKBONE@WIDTHxHEIGHT"):
        backbone_params("vgg11@128")
