"""Detections on the ground → identities: IoU of ground quads, one frame per identity, determinism."""

from __future__ import annotations

import math

import numpy as np
import pytest

from keyregion.association import GroundDetection, associate, box_shape, candidate_pairs, ground_iou
from keyregion.errors import InputError


def rect(e: float, n: float, length: float = 4.5, width: float = 1.8, heading_deg: float = 0.0) -> np.ndarray:
    """A car-sized ground rectangle (4, 2), its long axis at `heading_deg` clockwise from north."""
    h = math.radians(heading_deg)
    along = np.array([math.sin(h), math.cos(h)]) * length / 2
    across = np.array([math.cos(h), -math.sin(h)]) * width / 2
    c = np.array([e, n])
    return np.array([c + along - across, c + along + across, c - along + across, c - along - across])


def det(frame: int, quad: np.ndarray, score: float = 0.9) -> GroundDetection:
    # the image box only identifies the detection here; make it unique per (frame, place)
    x, y = (float(v) for v in quad.mean(axis=0))
    return GroundDetection(frame, (x, y, x + 10.0, y + 5.0), score, quad, 0.1)


def groups(detections, identities) -> set[frozenset]:
    """Identities as sets of (frame, image box): comparable whatever the input order."""
    return {frozenset((detections[m].frame, detections[m].bbox_xyxy) for m in ident.members) for ident in identities}


# -- IoU ---------------------------------------------------------------------------------------


def test_iou_of_identical_shifted_and_disjoint_quads():
    square = np.array([[0.0, 0.0], [2.0, 0.0], [2.0, 2.0], [0.0, 2.0]])
    assert ground_iou(square, square) == pytest.approx(1.0)
    assert ground_iou(square, square + [1.0, 0.0]) == pytest.approx(2.0 / 6.0)  # overlap 2, union 6
    assert ground_iou(square, square + [5.0, 0.0]) == 0.0
    assert ground_iou(square, square * 0.5) == pytest.approx(0.25)  # one inside the other


def test_iou_of_rotated_quads_does_not_depend_on_corner_order():
    a, b = rect(0, 0, heading_deg=30.0), rect(0.3, 0.2, heading_deg=35.0)
    assert ground_iou(a, b) == pytest.approx(ground_iou(b, a))
    assert ground_iou(a, b) == pytest.approx(ground_iou(np.roll(a, 2, axis=0), b[::-1]))
    assert 0.5 < ground_iou(a, b) < 1.0


def test_candidate_pairs_skip_same_frame_and_far_boxes():
    quads = np.stack([rect(0, 0), rect(0.1, 0), rect(0.2, 0), rect(50, 50)])
    frames = np.array([0, 0, 1, 1])
    i, j, iou = candidate_pairs(quads, frames)
    assert sorted(zip(i.tolist(), j.tolist())) == [(0, 2), (1, 2)]
    assert np.all(iou >= 0.8 - 1e-9)


# -- association -------------------------------------------------------------------------------


def test_two_sightings_of_one_car_in_different_frames_join():
    dets = [det(0, rect(10, 5, heading_deg=20)), det(1, rect(10.2, 5.1, heading_deg=21))]
    assert ground_iou(dets[0].quad_en, dets[1].quad_en) > 0.6
    (ident,) = associate(dets, 0.6)
    assert ident.members == (0, 1)
    assert ident.center_en == pytest.approx([10.1, 5.05])
    assert ident.length_m == pytest.approx(4.5) and ident.width_m == pytest.approx(1.8)


def test_two_detections_of_one_frame_never_join_even_at_iou_1():
    quad = rect(0, 0)
    identities = associate([det(3, quad), det(3, quad.copy(), score=0.5)], 0.3)
    assert [i.members for i in identities] == [(0,), (1,)]


def test_a_group_never_takes_a_second_detection_of_a_frame_it_has():
    # frame 0 saw the car twice (a duplicate box); frame 1 once: only one of frame 0's joins frame 1's
    dets = [det(0, rect(0, 0)), det(1, rect(0.05, 0)), det(0, rect(0.3, 0))]
    identities = associate(dets, 0.5)
    assert sorted(i.members for i in identities) == [(0, 1), (2,)]  # the strongest pair wins
    for ident in identities:
        frames = [dets[m].frame for m in ident.members]
        assert len(frames) == len(set(frames))


def test_neighbouring_parked_cars_stay_apart():
    # a row of cars 2.7 m apart (a parking row), each seen in 3 frames with a little jitter
    rng = np.random.default_rng(0)
    dets = [det(f, rect(2.7 * k + rng.normal(0, 0.1), rng.normal(0, 0.1))) for f in range(3) for k in range(6)]
    identities = associate(dets, 0.3)
    assert len(identities) == 6
    for ident in identities:
        assert len(ident.members) == 3
        assert np.ptp([dets[m].center_en[0] for m in ident.members]) < 1.0  # one car's sightings


def test_identities_list_members_in_frame_order_and_come_by_first_sighting():
    dets = [det(5, rect(20, 0)), det(2, rect(0, 0)), det(4, rect(20.1, 0)), det(1, rect(0.1, 0))]
    identities = associate(dets, 0.5)
    assert [i.members for i in identities] == [(3, 1), (2, 0)]


def test_shuffled_input_gives_the_same_identities():
    rng = np.random.default_rng(1)
    cars = [(3.0 * k, 6.0 * (k % 3), float(rng.uniform(0, 180))) for k in range(12)]
    dets = [det(f, rect(e + rng.normal(0, 0.15), n + rng.normal(0, 0.15), heading_deg=h + rng.normal(0, 2)))
            for f in range(5) for e, n, h in cars if rng.random() < 0.8]
    expected = groups(dets, associate(dets, 0.5))
    for seed in range(3):
        order = np.random.default_rng(seed).permutation(len(dets))
        shuffled = [dets[i] for i in order]
        assert groups(shuffled, associate(shuffled, 0.5)) == expected


def test_identity_box_is_a_real_sighting_near_the_median():
    quads = [rect(0, 0), rect(0.1, 0), rect(0.2, 0), rect(0, 1.5)]  # one sighting 1.5 m off along the car
    dets = [det(f, q) for f, q in enumerate(quads)]
    (ident,) = associate(dets, 0.3)
    assert ident.center_en == pytest.approx([0.05, 0.0])  # the median, which the outlier does not drag
    assert any(np.array_equal(ident.quad_en, q) for q in quads[:3])


@pytest.mark.parametrize("threshold", [0.0, -0.1, 1.01, 5.0])
def test_iou_threshold_outside_0_1_is_an_input_error(threshold):
    with pytest.raises(InputError, match="IoU threshold"):
        associate([det(0, rect(0, 0))], threshold)


def test_threshold_1_and_no_detections_are_fine():
    assert associate([], 0.8) == []
    assert len(associate([det(0, rect(0, 0)), det(1, rect(0, 0))], 1.0)) == 1


def test_twenty_thousand_detections_associate_into_their_cars():
    rng = np.random.default_rng(7)
    n_cars, n_frames = 2000, 10
    grid = np.array([(3.0 * (k % 50), 7.0 * (k // 50)) for k in range(n_cars)])
    headings = rng.uniform(-3, 3, n_cars)
    dets, car_of = [], []
    for f in range(n_frames):
        jitter = rng.normal(0, 0.12, (n_cars, 2))
        for k in range(n_cars):
            e, n = grid[k] + jitter[k]
            dets.append(det(f, rect(e, n, heading_deg=headings[k])))
            car_of.append(k)
    identities = associate(dets, 0.3)
    assert len(identities) == n_cars
    for ident in identities:
        assert len(ident.members) == n_frames
        assert len({car_of[m] for m in ident.members}) == 1


# -- box shape ---------------------------------------------------------------------------------


@pytest.mark.parametrize("heading, expected", [(0.0, 0.0), (30.0, 30.0), (100.0, 100.0), (210.0, 30.0),
                                               (179.0, 179.0), (-45.0, 135.0)])
def test_box_shape_gives_length_width_and_long_axis_heading(heading, expected):
    length, width, got = box_shape(rect(5, -3, 4.6, 1.9, heading))
    assert (length, width) == (pytest.approx(4.6), pytest.approx(1.9))
    assert min(abs(got - expected), 180 - abs(got - expected)) < 1e-6
    assert 0.0 <= got < 180.0


def test_box_shape_does_not_depend_on_which_corner_comes_first():
    quad = rect(0, 0, 4.5, 1.8, 60.0)
    for shift in range(4):
        length, width, heading = box_shape(np.roll(quad, shift, axis=0))
        assert (length, width, heading) == (pytest.approx(4.5), pytest.approx(1.8), pytest.approx(60.0))
