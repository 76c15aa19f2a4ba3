import json

import pytest

from keyregion.detection import Detection, FileDetections, read_detections, write_detections
from keyregion.errors import InputError


def test_detections_round_trip_through_the_written_form(tmp_path):
    dets = {"000000.jpg": [Detection((1.0, 2.0, 30.5, 12.25), 0.91)], "000001.jpg": []}
    write_detections(tmp_path / "d.json", dets)
    assert read_detections(tmp_path / "d.json") == dets
    assert [p.name for p in tmp_path.iterdir()] == ["d.json"]  # no temporary left behind


def test_coco_boxes_are_converted_from_xywh(tmp_path):
    (tmp_path / "d.json").write_text(json.dumps({"a.jpg": [{"bbox": [10, 20, 30, 40], "score": 0.5,
                                                            "category_name": "van"}]}))
    (det,) = read_detections(tmp_path / "d.json")["a.jpg"]
    assert det.bbox == (10, 20, 40, 60) and det.label == "van"


def test_coco_results_list_maps_frame_numbers_to_frame_files(tmp_path):
    (tmp_path / "r.json").write_text(json.dumps([
        {"image_id": 3, "bbox": [0, 0, 5, 5], "score": 0.9, "category_id": 1},
        {"image_id": 3, "bbox": [10, 10, 5, 5], "score": 0.8, "category_id": 1},
        {"image_id": "x.png", "bbox": [1, 1, 2, 2], "score": 0.7, "category_id": 1},
    ]))
    dets = read_detections(tmp_path / "r.json")
    assert len(dets["000003.jpg"]) == 2 and len(dets["x.png"]) == 1


def test_a_folder_of_per_image_files_is_read_by_stem(tmp_path):
    (tmp_path / "000007.json").write_text(json.dumps([{"bbox_xyxy": [0, 0, 4, 4], "score": 1.0}]))
    assert list(read_detections(tmp_path)) == ["000007"]


def test_a_pipeline_finds_a_frames_detections_in_its_per_image_file(tmp_path):
    (tmp_path / "000007.json").write_text(json.dumps([{"bbox_xyxy": [0, 0, 4, 4], "score": 1.0}]))
    source = FileDetections(tmp_path, ["000006.jpg", "000007.jpg"])
    assert [d.bbox for d in source("000007.jpg")] == [(0.0, 0.0, 4.0, 4.0)] and source("000006.jpg") == []


@pytest.mark.parametrize("doc, message", [
    ({"a.jpg": [{"bbox_xyxy": [5, 5, 1, 1], "score": 0.5}]}, "detection 0: box"),
    ({"a.jpg": [{"bbox_xyxy": [0, 0, 1, 1], "score": 1.5}]}, "score 1.5"),
    ({"a.jpg": [{"score": 0.5}]}, "neither bbox_xyxy"),
    ({"a.jpg": {"bbox_xyxy": [0, 0, 1, 1]}}, "must be a list"),
    ([{"bbox": [0, 0, 1, 1]}], "image_id"),
])
def test_bad_detections_name_the_file_and_the_entry(doc, message, tmp_path):
    (tmp_path / "d.json").write_text(json.dumps(doc))
    with pytest.raises(InputError, match=message) as info:
        read_detections(tmp_path / "d.json")
    assert "d.json" in str(info.value)


def test_a_file_that_is_not_json_is_bad_input(tmp_path):
    (tmp_path / "d.json").write_text("{not json")
    with pytest.raises(InputError, match="not valid JSON"):
        read_detections(tmp_path / "d.json")
