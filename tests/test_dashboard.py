"""The dashboard video (`kr-locate --dashboard`): what a fix carries for it, the video it writes
frame by frame (read back with OpenCV), and the command line's refusals and output set."""

from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np
import pytest

from keyregion.camera import image_to_ground
from keyregion.cli.locate import main as kr_locate
from keyregion.dashboard import Dashboard, DashboardConfig, video_codec
from keyregion.detection.sliced import Detection
from keyregion.errors import InputError
from keyregion.flight import Flight, TruthRow
from keyregion.geo import LocalFrame, ReferenceMap
from keyregion.localization import FrameResult, KeypointLocalizer
from keyregion.registration import make_registrar
from keyregion.tracks import TrackPoint
from tests.test_cli_map_locate import locate_args, one_line, run
from tests.test_localization import CAMERA, TRUE_POSE, logged, pose, synthetic_matches

FRAME = LocalFrame(40.0471, -83.1287)


def test_a_ground_fix_says_which_matches_it_kept_and_where_the_frame_lies():
    matches = synthetic_matches(TRUE_POSE, 6)
    wrong = replace(matches[0], ground_en=(matches[0].ground_en[0] + 20.0, matches[0].ground_en[1]))
    fix = pose([wrong, *matches[1:]], logged(TRUE_POSE), 6)
    assert fix.ok and len(fix.pose_matches) == 6
    assert [m.inlier for m in fix.pose_matches] == [False, True, True, True, True, True]
    assert sum(m.inlier for m in fix.pose_matches) == fix.inliers
    assert fix.pose_matches[1].uv == pytest.approx(matches[1].image_uv)
    corners = np.array([[0, 0], [CAMERA.width, 0], [CAMERA.width, CAMERA.height], [0, CAMERA.height]], float)
    assert np.array(fix.footprint_en) == pytest.approx(image_to_ground(CAMERA, TRUE_POSE, corners), abs=0.2)


def test_a_keypoint_fix_carries_the_registered_footprint(pipeline_world, locate_flight_folder):
    flight = Flight.open(locate_flight_folder)
    ref_map = ReferenceMap.open(pipeline_world / "map.tif")
    localizer = KeypointLocalizer(ref_map, make_registrar("sift", ref_map), flight.camera)
    row = flight.telemetry[0]
    fix = localizer.locate(flight.read_frame(row.frame), [], row)
    assert fix.ok and len(fix.footprint_en) == 4
    corners = np.array(fix.footprint_en)
    # a camera a few degrees off nadir sees the ground around itself (5.7° at 35 m: 3.5 m)
    assert np.linalg.norm(corners.mean(axis=0) - (fix.e, fix.n)) < 0.1 * row.alt_m
    width_m = row.alt_m * flight.camera.width / flight.camera.fx
    assert np.linalg.norm(corners[1] - corners[0]) == pytest.approx(width_m, rel=0.1)


def test_a_failed_fix_carries_nothing_to_draw():
    fix = pose(synthetic_matches(TRUE_POSE, 1), logged(TRUE_POSE), 1)
    assert not fix.ok and fix.pose_matches == () and fix.footprint_en == ()


def results(count: int) -> list[FrameResult]:
    """A short run: frames of noise, cars and a fix on every other frame, a track moving east."""
    rng = np.random.default_rng(0)
    fix = pose(synthetic_matches(TRUE_POSE, 6), logged(TRUE_POSE), 6)
    out = []
    for k in range(count):
        lat, lon = FRAME.to_latlon(2.0 * k, 0.0)
        locked = k % 2 == 0
        point = TrackPoint(k, float(k), "lock" if locked else "coast", float(lat), float(lon), 60.0, 40.0,
                           sigma_m=0.5 + 0.1 * k)
        dets = (Detection((10.0, 20.0, 40.0, 35.0), 0.9), Detection((300.0, 200.0, 330.0, 215.0), 0.8))
        out.append(FrameResult(fix if locked else replace(fix, ok=False, pose_matches=(), footprint_en=()), point,
                               detections=dets, image=rng.integers(0, 255, (CAMERA.height, CAMERA.width, 3), np.uint8)))
    return out


@pytest.mark.parametrize("name", ["run.mp4", "run.avi"])
def test_the_dashboard_writes_one_video_frame_per_flight_frame_that_opencv_reads_back(name, tmp_path):
    path = tmp_path / name
    truth = [TruthRow(k, float(k), *map(float, FRAME.to_latlon(2.0 * k, 1.0)), 60.0, 40.0) for k in range(5)]
    identities = np.column_stack(FRAME.to_latlon(np.array([0.0, 10.0, -30.0]), np.array([5.0, -5.0, 20.0])))
    with Dashboard(path, (CAMERA.width, CAMERA.height), FRAME, 1.0, identities_latlon=identities, truth=truth) as dash:
        for result in results(5):
            dash.write(result)
    video = cv2.VideoCapture(str(path))
    assert video.isOpened()
    frames = []
    while True:
        ok, image = video.read()
        if not ok:
            break
        frames.append(image)
    assert len(frames) == 5 == dash.frames
    assert (frames[0].shape[1], frames[0].shape[0]) == dash.size and dash.size[0] == DashboardConfig().width
    assert dash.size[1] == CAMERA.height * 640 // CAMERA.width + DashboardConfig().strip_height
    # the track is drawn as it grows: the map panel of the last frame differs from the first's
    map_panel = (slice(60, dash.panel[1]), slice(dash.panel[0], None))
    assert np.abs(frames[-1][map_panel].astype(int) - frames[0][map_panel]).mean() > 0.5


def test_the_dashboard_refuses_a_frame_without_its_image(tmp_path):
    with Dashboard(tmp_path / "v.mp4", (CAMERA.width, CAMERA.height), FRAME, 1.0) as dash:
        with pytest.raises(ValueError, match="image"):
            dash.write(replace(results(1)[0], image=None))


@pytest.mark.parametrize("name", ["run.gif", "run", "run.MP4.txt"])
def test_a_video_name_no_codec_writes_is_refused_in_one_line(name):
    with pytest.raises(InputError, match=r"\.mp4 or \.avi"):
        video_codec(name)


def test_kr_locate_refuses_a_bad_dashboard_name_before_any_work_with_exit_2(tmp_path):
    code, _, err = run(kr_locate, [tmp_path / "no-flight", "--dictionary", tmp_path / "no.json",
                                   "-o", tmp_path / "t.csv", "--dashboard", tmp_path / "v.gif"])
    assert code == 2 and "v.gif: a dashboard video must end in .mp4 or .avi" in one_line(err)
    assert not list(tmp_path.iterdir())


def test_kr_locate_writes_the_dashboard_with_its_track_as_one_output_set(mapped, locate_flight_folder, tmp_path):
    track, video = tmp_path / "t.csv", tmp_path / "run.mp4"
    blocked = tmp_path / "file"
    blocked.write_text("in the way\n")
    code, _, err = run(kr_locate, locate_args(locate_flight_folder, mapped[1], tmp_path / "u.csv",
                                              "--dashboard", blocked / "run.mp4"))
    assert code == 2 and "cannot write there" in one_line(err) and not (tmp_path / "u.csv").exists()
    # a run that fails after its last frame (truth of other frames) leaves no video, however far it got
    truth = tmp_path / "truth.csv"
    rows = (locate_flight_folder / "truth.csv").read_text().splitlines()
    truth.write_text("\n".join([rows[0], *(f"{int(r.split(',')[0]) + 1000},{r.split(',', 1)[1]}" for r in rows[1:])]))
    code, _, err = run(kr_locate, locate_args(locate_flight_folder, mapped[1], track, "--dashboard", video,
                                              "--truth", truth))
    assert code == 2 and "no frame of it matches" in one_line(err) and not video.exists() and not track.exists()

    code, _, err = run(kr_locate, locate_args(locate_flight_folder, mapped[1], track, "--dashboard", video,
                                              "--truth", locate_flight_folder / "truth.csv"))
    assert code == 0, err
    frames = sum(1 for _ in track.open()) - 1
    capture = cv2.VideoCapture(str(video))
    assert int(capture.get(cv2.CAP_PROP_FRAME_COUNT)) == frames
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith(".")) == []   # no staging left
