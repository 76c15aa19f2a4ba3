"""The built-in CarNet detector behind SAHI's `DetectionModel` interface."""

from __future__ import annotations

from sahi.models.base import DetectionModel
from sahi.prediction import ObjectPrediction

from .carnet import load_carnet, predict


class CarNetDetectionModel(DetectionModel):
    """SAHI adapter: SAHI hands over RGB slices, CarNet returns car boxes in slice pixels."""

    required_packages: list[str] = []  # torch is a core dependency

    def load_model(self) -> None:
        self.set_model(load_carnet(self.model_path))

    def set_model(self, model, **kwargs) -> None:
        self.model = model
        self.category_mapping = {"0": "car"}

    def perform_inference(self, image) -> None:
        self._original_predictions = [predict(self.model, image, score_threshold=self.confidence_threshold)]

    def _create_object_prediction_list_from_original_predictions(self, shift_amount_list=[[0, 0]],  # noqa: B006 (SAHI's signature)
                                                                 full_shape_list=None) -> None:
        # sliced calls pass one [x, y] per image; SAHI's full-frame pass passes a flat pair
        shift, full = _first(shift_amount_list) or [0, 0], _first(full_shape_list)
        boxes = self._original_predictions[0]
        self._object_prediction_list_per_image = [[
            ObjectPrediction(bbox=[float(v) for v in box[:4]], category_id=0, category_name="car",
                             score=float(box[4]), shift_amount=shift, full_shape=full)
            for box in boxes if box[4] >= self.confidence_threshold
        ]]


def _first(pairs):
    """The first image's pair from SAHI's list of pairs, or the pair itself when it comes flat."""
    if not pairs:
        return None
    return list(pairs) if isinstance(pairs[0], int | float) else list(pairs[0])
