import numpy as np
import pytest

from keyregion.detection import Detection
from keyregion.evaluation import box_iou, detection_scores, yolo_boxes


def test_box_iou_matches_a_hand_computed_overlap():
    iou = box_iou(np.array([[0, 0, 10, 10]]), np.array([[5, 0, 15, 10], [20, 20, 30, 30]]))
    assert iou[0, 0] == pytest.approx(50 / 150) and iou[0, 1] == 0.0


def test_perfect_detections_score_one():
    truth = {"a": [[0, 0, 10, 10], [20, 20, 30, 30]]}
    dets = {"a": [Detection((0, 0, 10, 10), 0.9), Detection((20, 20, 30, 30), 0.8)]}
    s = detection_scores(dets, truth)
    assert (s.ap, s.precision, s.recall) == (1.0, 1.0, 1.0)


def test_a_low_scored_false_positive_costs_precision_not_ap():
    truth = {"a": [[0, 0, 10, 10]]}
    dets = {"a": [Detection((0, 0, 10, 10), 0.9), Detection((50, 50, 60, 60), 0.4)]}
    s = detection_scores(dets, truth, score_threshold=0.3)
    assert s.ap == 1.0 and s.precision == 0.5 and s.false_positives == 1


def test_a_duplicate_box_is_a_false_positive_and_a_miss_lowers_recall():
    truth = {"a": [[0, 0, 10, 10]], "b": [[0, 0, 10, 10]]}
    dets = {"a": [Detection((0, 0, 10, 10), 0.9), Detection((1, 0, 11, 10), 0.8)]}
    s = detection_scores(dets, truth)
    assert s.true_positives == 1 and s.false_positives == 1 and s.recall == 0.5
    assert s.ap == pytest.approx(0.5)


def test_yolo_labels_become_pixel_boxes(tmp_path):
    (tmp_path / "l.txt").write_text("0 0.5 0.25 0.1 0.2\n")
    assert yolo_boxes(tmp_path / "l.txt", 640, 640) == [pytest.approx([288, 96, 352, 224])]


def test_yolo_boxes_keep_only_the_classes_asked_for(tmp_path):
    (tmp_path / "l.txt").write_text("0 0.5 0.5 0.1 0.2\n2 0.25 0.25 0.1 0.1\n4 0.1 0.1 0.05 0.05\n")
    assert len(yolo_boxes(tmp_path / "l.txt", 640, 640)) == 3
    assert yolo_boxes(tmp_path / "l.txt", 640, 640, {0, 3}) == [pytest.approx([288, 256, 352, 384])]
