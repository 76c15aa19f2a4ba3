"""kr-detect through its command line, with the shipped built-in detector."""

import json

import pytest

from keyregion.cli.detect import main
from keyregion.detection import read_detections
from keyregion.evaluation import detection_scores


def run(argv, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return exit_info.value.code, out, err


def test_kr_detect_finds_the_simulated_cars_and_writes_an_overlay(detect_flight, tmp_path, capsys):
    code, out, err = run([detect_flight, "-o", tmp_path / "dets.json", "-q", "--json"], capsys)
    assert code == 0, err
    summary = json.loads(out.strip().splitlines()[-1])
    detections = read_detections(tmp_path / "dets.json")
    assert set(detections) == {p.name for p in (detect_flight / "frames").iterdir()}
    assert summary["detections"] == sum(len(d) for d in detections.values()) > 0
    assert (tmp_path / "dets_overlay.png").stat().st_size > 1000
    labels = json.loads((detect_flight / "labels.json").read_text())
    truth = {name: [box["bbox_xyxy"] for box in boxes] for name, boxes in labels.items()}
    assert detection_scores(detections, truth).ap > 0.8


def test_kr_detect_reads_a_plain_folder_of_images(detect_flight, tmp_path, capsys):
    code, _, err = run([detect_flight / "frames", "-o", tmp_path / "d.json", "-q", "--slice-size", "384"], capsys)
    assert code == 0, err
    assert len(read_detections(tmp_path / "d.json")) == len(list((detect_flight / "frames").iterdir()))


@pytest.mark.parametrize("args, message", [
    (["{missing}", "-o", "{out}"], "no such file or folder"),
    (["{flight}", "-o", "{out}", "--detector", "ultralytics"], "needs --model-path"),
    (["{flight}", "-o", "{out}", "--slice-size", "8"], "slice size"),
    (["{flight}", "-o", "{out}", "--model-path", "{missing}"], "weights"),
])
def test_kr_detect_bad_input_exits_2_with_one_line(args, message, detect_flight, tmp_path, capsys):
    fill = {"flight": detect_flight, "out": tmp_path / "d.json", "missing": tmp_path / "nope"}
    code, _, err = run([a.format(**fill) for a in args], capsys)
    lines = [line for line in err.splitlines() if line.strip()]
    assert code == 2 and len(lines) == 1 and message in lines[0], err
    assert not (tmp_path / "d.json").exists()
