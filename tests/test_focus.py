"""Less work per frame once locked: detection windows, descriptor memory, re-acquisition."""

import numpy as np
import pytest
from sahi.slicing import get_slice_bboxes

from keyregion.camera import Intrinsics
from keyregion.detection import SliceConfig
from keyregion.detection.sliced import Detection, detect_in_window
from keyregion.flight import TelemetryRow
from keyregion.localization import Fix, FocusConfig, LocateConfig, Prior, predicted_ground
from keyregion.localization.focus import (DescriptorMemory, detection_window, frame_shift, image_points,
                                          slice_grid)
from keyregion.localization.localizers import KeyRegionLocalizer
from keyregion.localization.loop import _locate
from tests.test_detection_sahi import RedBlobModel

CAMERA = Intrinsics.from_fov(1280, 720, 70.0)


@pytest.mark.parametrize("width, height, size, overlap", [(1280, 720, 512, 0.2), (922, 512, 512, 0.2),
                                                          (1920, 1080, 640, 0.25), (400, 300, 512, 0.2)])
def test_the_slice_grid_is_the_one_sahi_cuts(width, height, size, overlap):
    xs, ys = slice_grid(width, height, size, overlap)
    boxes = get_slice_bboxes(height, width, size, size, False, overlap, overlap)
    assert sorted({b[0] for b in boxes}) == xs and sorted({b[1] for b in boxes}) == ys


def test_a_window_is_the_fewest_slices_that_hold_enough_predicted_cars():
    rng = np.random.default_rng(0)
    left_top = rng.uniform([40, 40], [470, 470], (25, 2))     # all inside the first 512-px slice
    assert detection_window(left_top, 1280, 720, 512, 0.2, 20, 24) == (0, 0, 512, 512)
    wide = np.vstack([left_top, rng.uniform([560, 40], [880, 470], (10, 2))])
    assert detection_window(wide, 1280, 720, 512, 0.2, 30, 24) == (0, 0, 922, 512)


def test_among_windows_of_one_cost_the_one_holding_the_last_frames_cars_wins():
    rng = np.random.default_rng(2)
    # 22 identities in each of the left and right slices; the left holds more, the right the cars just described
    left, right = rng.uniform([40, 40], [470, 470], (26, 2)), rng.uniform([810, 40], [1240, 470], (22, 2))
    identities = np.vstack([left, right])
    assert detection_window(identities, 1280, 720, 512, 0.2, 20, 24) == (0, 0, 512, 512)
    assert detection_window(identities, 1280, 720, 512, 0.2, 20, 24, kept_uv=right[:10]) == (768, 0, 1280, 512)
    # never a dearer window for them
    assert detection_window(left, 1280, 720, 512, 0.2, 20, 24, kept_uv=right[:10]) == (0, 0, 512, 512)


def test_no_window_when_only_the_whole_frame_holds_enough_cars():
    rng = np.random.default_rng(1)
    everywhere = rng.uniform([0, 0], [1280, 720], (30, 2))
    assert detection_window(everywhere, 1280, 720, 512, 0.2, 30, 24) is None
    assert detection_window(np.empty((0, 2)), 1280, 720, 512, 0.2, 1, 24) is None


def test_cars_near_a_window_edge_inside_the_frame_do_not_count():
    on_edge = np.array([[500.0, 100.0]] * 5)                 # 12 px from the slice's right edge
    assert detection_window(on_edge, 1280, 720, 512, 0.2, 5, 24) != (0, 0, 512, 512)


def test_image_points_invert_predicted_ground():
    row = TelemetryRow(0, 0.0, alt_m=91.4, roll_deg=1.5, pitch_deg=-2.0)
    uv = np.array([[100.0, 80.0], [640.0, 360.0], [1200.0, 650.0]])
    ground = predicted_ground(CAMERA, uv, row, (12.0, -30.0), 123.0)
    assert image_points(CAMERA, ground, row, (12.0, -30.0), 123.0) == pytest.approx(uv, abs=1e-6)


def parking_lot(rng: np.random.Generator, n: int = 40) -> np.ndarray:
    """Cars in rows: 2.6 m apart along a row, rows 6 m apart, a few spaces empty."""
    grid = np.array([(2.6 * i, 6.0 * j) for i in range(12) for j in range(5)])
    return grid[np.sort(rng.choice(len(grid), n, replace=False))] + rng.normal(0, 0.05, (n, 2))


def test_the_frame_shift_is_measured_from_the_cars_themselves():
    rng = np.random.default_rng(2)
    before = parking_lot(rng)
    now = before[5:] - np.array([1.3, -0.9]) + rng.normal(0, 0.05, (len(before) - 5, 2))  # prediction 1.6 m off
    assert frame_shift(now, before, 6.0, 0.75) == pytest.approx([1.3, -0.9], abs=0.1)


def test_no_frame_shift_from_too_few_cars_or_an_even_row():
    assert frame_shift(np.array([[0.0, 0.0]]), np.array([[0.5, 0.0]]), 5.0, 0.75) is None
    row = np.array([[2.6 * i, 0.0] for i in range(10)])
    # an endless-looking row: shifted by one space it fits as well as unshifted
    assert frame_shift(row[1:-1], row, 6.0, 0.75) is None


def test_an_even_row_is_shifted_as_the_prediction_says_when_only_one_equal_fit_lies_near_it():
    row = np.array([[2.6 * i, 0.0] for i in range(10)])
    seen = row[1:-1] + np.array([0.3, 0.2])   # the prediction 0.36 m off; one space on fits as well
    shift = frame_shift(seen, row, 6.0, 0.75, prior_m=1.5)
    assert shift == pytest.approx([-0.3, -0.2], abs=1e-9)
    # a prediction too loose to tell the spaces apart decides nothing
    assert frame_shift(seen, row, 6.0, 0.75, prior_m=3.0) is None


def test_memory_recalls_each_car_where_it_was_and_nothing_when_unsure():
    rng = np.random.default_rng(3)
    before = parking_lot(rng)
    memory = DescriptorMemory(FocusConfig())
    memory.remember(before, np.eye(len(before), dtype=np.float32))
    order = rng.permutation(len(before))[:20]
    recalled = memory.recall(before[order] + np.array([0.8, 1.1]), sigma_m=1.8)
    assert len(recalled) >= 15 and all(order[q] == j for q, j in recalled.items())
    assert memory.recall(before[order], sigma_m=FocusConfig().reuse_max_sigma_m + 1) == {}
    memory.forget()
    assert memory.recall(before[order], sigma_m=0.5) == {}


def test_a_window_keeps_whole_cars_in_frame_pixels_and_drops_cut_ones():
    image = np.zeros((400, 700, 3), np.uint8)
    image[100:130, 300:360] = (255, 0, 0)    # inside the window
    config = SliceConfig(slice_size=256, overlap=0.1, confidence=0.5)
    dets = detect_in_window(RedBlobModel(), image, (200, 0, 456, 256), config)
    assert [d.bbox for d in dets] == [pytest.approx((300, 100, 360, 130))]
    cut = detect_in_window(RedBlobModel(), image, (0, 0, 330, 256), config)  # the window's edge cuts the car
    assert cut == []


class WindowLocalizer:
    """Asks for a window; fixes only when given the whole frame's detections."""

    frame, needs_prior, warnings = None, False, []

    def __init__(self) -> None:
        self.seen: list[int] = []

    def focus(self, row, prior, slicing):
        return (0, 0, 512, 512)

    def locate(self, image, detections, row, prior=None, times=None) -> Fix:
        self.seen.append(len(detections))
        times["encode"] = 0.25
        return Fix(True, "", 1.0, 2.0, 90.0, 0.0, inliers=12, sigma_m=0.5) if len(detections) > 1 else Fix(False, "few")


class CountingDetections:
    slicing = SliceConfig()

    def __init__(self) -> None:
        self.windows: list = []

    def __call__(self, name, image, window=None):
        self.windows.append(window)
        box = Detection((10.0, 10.0, 40.0, 25.0), 0.9)
        return [box] if window is not None else [box, box]


def test_a_window_without_a_fix_is_followed_by_the_whole_frame():
    localizer, detections = WindowLocalizer(), CountingDetections()
    fix, dets, seconds = _locate(localizer, detections, "000000.jpg", np.zeros((720, 1280, 3), np.uint8),
                           TelemetryRow(0, 0.0, alt_m=90.0), Prior((0.0, 0.0), 1.0, 0.0))
    assert fix.ok and detections.windows == [(0, 0, 512, 512), None] and localizer.seen == [1, 2] and len(dets) == 2
    assert seconds["encode"] == pytest.approx(0.5)      # both passes are counted


def test_memory_recalls_the_cars_of_a_frame_whose_heading_is_a_few_degrees_off_the_fix():
    rng = np.random.default_rng(4)
    before = parking_lot(rng) * np.array([2.2, 1.0])             # 57 m × 24 m of cars
    before -= before.mean(axis=0)
    memory = DescriptorMemory(FocusConfig())
    memory.remember(before, np.eye(len(before), dtype=np.float32))
    order = rng.permutation(len(before))[:20]
    turn = np.radians(2.0)   # a compass turn of 2° more than the fix's: 1 m at the frame's edge
    rotation = np.array([[np.cos(turn), -np.sin(turn)], [np.sin(turn), np.cos(turn)]])
    recalled = memory.recall(before[order] @ rotation.T + np.array([0.8, 1.1]), sigma_m=1.8)
    assert len(recalled) >= 18 and all(order[q] == j for q, j in recalled.items())   # a shift alone: 11–15


class _Encoder:
    """Stands in for the backbone: each car's descriptor at a set cosine to its kept one."""

    def __init__(self, cosines: dict[int, float]) -> None:
        self.cosines, self.calls = cosines, []

    def __call__(self, image, dets, gsd):
        self.calls.append([int(d.bbox[0]) for d in dets])
        out = np.zeros((len(dets), 8), np.float32)
        for i, d in enumerate(dets):
            q = int(d.bbox[0])
            c = self.cosines.get(q, 0.0)
            out[i, q], out[i, 4 + q] = c, np.sqrt(1.0 - c * c)
        return out


@pytest.mark.parametrize("cosines, kept", [((0.7, 0.95), True), ((0.5, 0.6), False)])
def test_kept_descriptors_stand_when_the_re_encoded_checks_agree_on_average(cosines, kept):
    localizer = object.__new__(KeyRegionLocalizer)
    localizer.config, localizer.camera = LocateConfig(), CAMERA
    localizer.memory = DescriptorMemory(FocusConfig())
    localizer.memory.remember(np.zeros((4, 2)), np.eye(4, 8, dtype=np.float32))
    localizer._encode = encoder = _Encoder({0: cosines[0], 1: cosines[1], 2: 0.3, 3: 0.3})
    dets = [Detection((float(q), 0.0, q + 10.0, 5.0), 0.9) for q in range(4)]
    out = localizer._descriptors(np.zeros((8, 8, 3), np.uint8), dets, {q: q for q in range(4)},
                                 TelemetryRow(0, 0.0, alt_m=90.0))
    assert encoder.calls[0] == [0, 1]                              # the two strongest recalled cars checked
    assert (out[2:] @ np.eye(4, 8, dtype=np.float32)[2:].T).diagonal() == pytest.approx([1.0, 1.0] if kept else
                                                                                        [0.3, 0.3], abs=1e-6)
    assert encoder.calls[1:] == ([] if kept else [[2, 3]])
