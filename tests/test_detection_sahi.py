"""The SAHI wiring: slicing, shifting and merging, with a detector whose answer is known."""

import numpy as np
import pytest
from sahi.models.base import DetectionModel
from sahi.prediction import ObjectPrediction

from keyregion.detection import SliceConfig, detect, make_detection_model
from keyregion.errors import InputError


class RedBlobModel(DetectionModel):
    """Boxes around pure-red pixels: a detector with a known right answer, slice by slice."""

    required_packages = []

    def load_model(self):
        self.model = "red"

    def perform_inference(self, image):
        ys, xs = np.nonzero((image[..., 0] > 200) & (image[..., 1] < 50))
        self._original_predictions = [] if len(xs) == 0 else [(xs.min(), ys.min(), xs.max() + 1, ys.max() + 1)]

    def _create_object_prediction_list_from_original_predictions(self, shift_amount_list=[[0, 0]],  # noqa: B006
                                                                 full_shape_list=None):
        self._object_prediction_list_per_image = [[
            ObjectPrediction(bbox=[float(v) for v in box], category_id=0, category_name="car", score=0.9,
                             shift_amount=shift_amount_list[0], full_shape=full_shape_list[0])
            for box in self._original_predictions
        ]]


def test_a_car_cut_by_a_slice_border_comes_back_as_one_full_box():
    image = np.zeros((300, 600, 3), np.uint8)
    image[100:130, 230:290] = (255, 0, 0)  # straddles the border of 256-px slices
    dets = detect(RedBlobModel(), image, SliceConfig(slice_size=256, overlap=0.1, confidence=0.5))
    assert len(dets) == 1
    assert dets[0].bbox == pytest.approx((230, 100, 290, 130))


def test_detections_below_the_confidence_are_dropped():
    image = np.zeros((128, 128, 3), np.uint8)
    image[10:20, 10:30] = (255, 0, 0)
    assert detect(RedBlobModel(), image, SliceConfig(slice_size=128, confidence=0.95)) == []


@pytest.mark.parametrize("name, path, message", [
    ("yolo9000", None, "unknown detector"),
    ("ultralytics", None, "needs --model-path"),
    ("ultralytics", "missing.pt", "not found"),
])
def test_detector_choice_errors_are_one_clear_line(name, path, message):
    with pytest.raises(InputError, match=message):
        make_detection_model(name, path)


def test_a_backend_whose_framework_is_missing_says_which_extra_to_install(tmp_path):
    weights = tmp_path / "yolov8s-visdrone.pt"
    weights.write_bytes(b"not really weights")
    with pytest.raises(InputError, match=r"pip install 'keyregion\[ultralytics\]'"):
        make_detection_model("ultralytics", weights)


@pytest.mark.parametrize("field, value", [("slice_size", 8), ("overlap", 0.95), ("postprocess", "MAGIC"),
                                          ("confidence", 2.0)])
def test_bad_slicing_options_are_bad_input(field, value):
    with pytest.raises(InputError):
        SliceConfig(**{field: value}).validate()


@pytest.mark.parametrize("standard_pred", [False, True])
def test_the_builtin_detector_runs_sliced_and_with_a_full_frame_pass(standard_pred):
    image = np.full((300, 500, 3), 90, np.uint8)
    dets = detect(make_detection_model("builtin"), image, SliceConfig(slice_size=256, standard_pred=standard_pred))
    assert all(0 <= d.bbox[0] < d.bbox[2] <= 500 and 0 <= d.bbox[1] < d.bbox[3] <= 300 for d in dets)
