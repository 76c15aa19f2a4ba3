"""Telemetry self-calibration: an unlogged forward tilt and heading error recovered from
matches between overlapping frames, with the GPS positions held fixed."""

from __future__ import annotations

import csv
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest

from keyregion.calibration import (
    CalibrationConfig,
    Consistency,
    Figures,
    PairMatches,
    calibrate_matches,
    flight_lines,
    footprint_overlap,
    level_from_overlaps,
    match_pair,
    overlapping_pairs,
)
from keyregion.camera import Intrinsics, Pose, ground_to_image, image_to_ground
from keyregion.errors import InputError
from keyregion.flight import (
    TELEMETRY_COLUMNS,
    Flight,
    TelemetryRow,
    frame_name,
    write_metadata,
    write_rows,
)
from keyregion.geo import LocalFrame
from keyregion.cli.map import calibration_line
from keyregion.georeference import Georeferencer, flight_georeferencer
from tests.test_registration import _texture

CAMERA = Intrinsics.from_fov(800, 450, 70.0)
ORIGIN = LocalFrame(52.95, -1.327)
ILKESTON = Path(__file__).resolve().parents[2] / "shared" / "data" / "real" / "ilkeston"


def _truth_and_log() -> tuple[list[Pose], list[Pose]]:
    """Two adjacent lines flown opposite ways at 100 m logged height (the ground really 8 m
    higher); the camera looks forward by 12° on the northbound line and 4° on the southbound
    one, and its heading is off the log by up to 8°."""
    rng = np.random.default_rng(0)
    north = [(0.0, n, 0.0, 12.0) for n in (0.0, 25.0, 50.0, 75.0)]
    south = [(45.0, n, 180.0, 4.0) for n in (100.0, 75.0, 50.0, 25.0)]
    truth, log = [], []
    for e, n, heading, tilt in north + south:
        err = rng.uniform(-8.0, 8.0)
        truth.append(Pose(e, n, 92.0, heading + err, rng.uniform(-2.0, 2.0), tilt))
        log.append(Pose(e, n, 100.0, heading))
    return truth, log


def _matches(truth: list[Pose], log: list[Pose], seed: int = 1, camera: Intrinsics = CAMERA,
             ground_box: tuple[list[float], list[float]] = ([-80.0, -80.0], [130.0, 180.0]),
             per_pair: int = 200) -> list[PairMatches]:
    """Ground points seen by both true cameras of each overlapping pair, at their true pixels
    plus 0.3 px of noise."""
    rng = np.random.default_rng(seed)
    ground = rng.uniform(*ground_box, (6000, 2))
    out = []
    for a, b in overlapping_pairs(camera, log, 0.1):
        uv = [ground_to_image(camera, truth[k], ground) for k in (a, b)]
        inside = np.all([(p[:, 0] > 0) & (p[:, 0] < camera.width) & (p[:, 1] > 0) & (p[:, 1] < camera.height)
                         for p in uv], axis=0)
        if inside.sum() >= 30:
            noisy = [p[inside][:per_pair] + rng.normal(0.0, 0.3, p[inside][:per_pair].shape) for p in uv]
            out.append(PairMatches(a, b, *noisy))
    return out


def _rows(log: list[Pose]) -> list[TelemetryRow]:
    return [TelemetryRow(k, float(k), *ORIGIN.to_latlon(p.e, p.n), p.height_m, p.heading_deg, 0.0, 0.0)
            for k, p in enumerate(log)]


@pytest.fixture(scope="module")
def synthetic():
    truth, log = _truth_and_log()
    matches = _matches(truth, log)
    return truth, log, matches, calibrate_matches(CAMERA, _rows(log), log, matches)


def test_flight_lines_split_where_the_heading_turns_round():
    assert flight_lines([176.0, 179.0, -0.2, 172.0, 178.0, 0.1, 359.0]).tolist() == [0, 0, 1, 2, 2, 3, 3]


def test_footprints_overlap_by_their_shared_share():
    a = Pose(0.0, 0.0, 100.0, 0.0)
    assert footprint_overlap(CAMERA, a, a) == pytest.approx(1.0)
    assert footprint_overlap(CAMERA, a, replace(a, e=1000.0)) == 0.0


def test_photos_are_matched_by_a_keypoint_engine_chosen_by_name():
    config = CalibrationConfig(engine="sift", seed=3)
    matcher = config.matcher()
    assert matcher.name == "sift" and matcher.config.seed == 3  # its FLANN draws follow the config's seed
    texture = _texture(320, seed=9)
    fa, fb = (matcher.extract(image, config.max_features) for image in (texture[:200, :240], texture[30:230, 50:290]))
    pair = match_pair(matcher, fa, fb, 0, 1, 2.0, config)
    assert pair is not None and np.allclose(pair.uv_a - pair.uv_b, (50.0, 30.0), atol=2.0)  # the RANSAC threshold
    for engine in ("loftr", "orb"):  # a pair engine has no features to match frame by frame
        with pytest.raises(InputError, match="keypoint engine"):
            CalibrationConfig(engine=engine)


def test_self_calibration_brings_the_two_projections_of_a_point_together(synthetic):
    _, _, matches, cal = synthetic
    assert cal.opposite_pairs > 0 and cal.pairs == len(matches)
    assert cal.before.opposite.median_m > 10.0
    assert cal.after.opposite.median_m < cal.before.opposite.median_m / 50
    assert cal.after.opposite.p90_m < 0.5 and cal.after.within.median_m < 0.3
    assert all(f.opposite.median_m < 0.5 for f in [cal.held_out[cal.model]])


def test_self_calibration_recovers_the_unlogged_tilt_heading_and_ground_height(synthetic):
    truth, _, _, cal = synthetic
    assert cal.ground_offset_m == pytest.approx(8.0, abs=0.5) and cal.ground_offset_sigma_m < 0.5
    assert cal.focal_scale == pytest.approx(0.92, abs=0.01)
    for f in cal.frames:
        t = truth[f.frame]
        assert f.pitch_deg == pytest.approx(t.pitch_deg, abs=1.5)
        assert (f.heading_deg - t.heading_deg + 180) % 360 - 180 == pytest.approx(0.0, abs=1.0)


def test_a_ground_far_from_the_logged_height_is_warned_about(synthetic):
    cal = synthetic[3]
    assert cal.warnings == [] and cal.used  # 8 m of 100 m
    far = replace(cal, ground_offset_m=26.0, focal_scale=0.717)
    assert "disagree by more than 20%" in far.warnings[0] and "--no-self-calibrate" in far.warnings[0]


CREEP_CAMERA = Intrinsics.from_fov(960, 540, 73.7)


def _creeping_line(attitude_error_deg: float = 2.0) -> tuple[list[TelemetryRow], list[Pose], list[PairMatches]]:
    """Video-like frames (uas-columbus): one line at 92 m whose camera really moves 0.7 m per frame
    while the (interpolated) GPS log says 0.5 m; pitch, roll and heading off the log by about
    `attitude_error_deg`."""
    rng = np.random.default_rng(5)
    off = lambda: rng.normal(0.0, attitude_error_deg)
    truth = [Pose(0.3 * k, 0.7 * k, 92.0, 75.0 - 0.5 * k + off(), off(), off()) for k in range(5)]
    log = [Pose(0.3 * k * 0.5 / 0.7, 0.5 * k, 92.0, 75.0 - 0.5 * k) for k in range(5)]
    matches = _matches(truth, log, 6, CREEP_CAMERA, ([-70.0, -50.0], [70.0, 55.0]), per_pair=120)
    return _rows(log), log, matches


def test_the_ground_prior_holds_a_ground_the_overlaps_barely_see():
    """Frames a few pixels apart cannot tell a ground 40 m nearer from a pitch of a fraction of a
    degree: unconstrained the fit drifts there (kr-locate would then refuse every fix), while the
    prior toward the logged height keeps it within a few metres and the fit is still used."""
    rows, log, matches = _creeping_line()
    free = calibrate_matches(CREEP_CAMERA, rows, log, matches, CalibrationConfig(models=("frame",), ground_sigma=1e9))
    assert free.ground_offset_m > 25.0 and not free.used and "focal scale" in free.reason
    held = calibrate_matches(CREEP_CAMERA, rows, log, matches, CalibrationConfig(models=("frame",)))
    assert abs(held.ground_offset_m) < 5.0 and held.used and held.warnings == []
    assert held.ground_prior_sigma_m == pytest.approx(0.02 * 92.0)
    assert held.held_out["frame"].within.median_m < held.logged_held_out.within.median_m / 3


def test_logged_poses_that_agree_within_the_gps_noise_are_left_alone():
    rows, log, matches = _creeping_line(attitude_error_deg=0.1)
    cal = calibrate_matches(CREEP_CAMERA, rows, log, matches, CalibrationConfig(models=("frame",)))
    assert cal.logged_held_out.within.median_m < 1.0 and cal.held_out["frame"].within.median_m < 0.2
    assert not cal.used and "within the GPS's own noise" in cal.reason and cal.apply(rows[1]) == rows[1]


def test_an_implausible_fit_falls_back_to_the_logged_poses_and_says_so():
    rows, log, matches = _creeping_line()
    cal = calibrate_matches(CREEP_CAMERA, rows, log, matches, CalibrationConfig(models=("line",)))
    assert cal.ground_offset_m > 0.2 * 92.0 and not cal.used  # one tilt per line can only explain it by scale
    assert cal.apply(rows[2]) == rows[2]  # the logged pose stands
    summary = cal.summary()
    assert summary["used"] is False and "outside 0.80-1.20" in summary["reason"]
    assert cal.warnings == ["self-calibration not used, the logged poses are (as with --no-self-calibrate): "
                            + cal.reason]
    georef = Georeferencer("telemetry", CREEP_CAMERA, ORIGIN, calibration=cal)(rows[2])
    logged = Georeferencer("telemetry", CREEP_CAMERA, ORIGIN)(rows[2])
    np.testing.assert_allclose(georef.image_to_ground, logged.image_to_ground)
    assert "not used, poses as logged" in calibration_line(cal)


def test_a_fit_no_better_than_the_log_on_held_out_matches_is_not_used(synthetic):
    cal = synthetic[3]
    assert cal.used and "held-out" not in cal.reason
    fit, log = (Figures(Consistency(500, m, 2 * m), Consistency(500, m, 2 * m)) for m in (3.0, 2.5))
    worse = replace(cal, held_out={cal.model: fit}, logged_held_out=log)  # the log did better than the fit
    assert not worse.used and worse.reason == "its held-out median 3.00 m is no better than the logged poses' 2.50 m"
    assert worse.apply(_rows(synthetic[1])[2]) == _rows(synthetic[1])[2]


def test_a_line_logged_half_a_turn_off_its_photos_is_turned_round(synthetic):
    """brighton-beach line 2: the drone flew the return line backwards, its camera facing the way
    the outbound line's did, while the log says it faced the way it flew."""
    truth, log = _truth_and_log()
    truth = [replace(t, heading_deg=t.heading_deg - 180.0) if k >= 4 else t for k, t in enumerate(truth)]
    cal = calibrate_matches(CAMERA, _rows(log), log, _matches(truth, log))
    assert cal.turned_frames == (4, 5, 6, 7) and cal.used
    assert cal.before.within.median_m > 20.0 and cal.after.within.median_m < 0.3
    assert "frames 4-7: the logged heading is half a turn off" in cal.warnings[0]
    assert cal.summary()["turned_frames"] == [4, 5, 6, 7]
    for f in cal.frames:
        assert (f.heading_deg - truth[f.frame].heading_deg + 180) % 360 - 180 == pytest.approx(0.0, abs=1.0)
    assert synthetic[3].turned_frames == () and synthetic[3].warnings == []  # lines flown as logged stay


def test_self_calibration_is_deterministic(synthetic):
    _, log, matches, cal = synthetic
    again = calibrate_matches(CAMERA, _rows(log), log, matches)
    assert again.summary() == cal.summary() and again.frames == cal.frames


def test_the_tilt_is_measured_without_gps_from_the_ground_plane_homographies(synthetic):
    truth, _, matches, _ = synthetic
    level = level_from_overlaps(CAMERA, matches)
    assert len(level) == len(truth)
    for k, (pitch, roll) in level.items():
        assert pitch == pytest.approx(truth[k].pitch_deg, abs=1.0)
        assert roll == pytest.approx(truth[k].roll_deg, abs=1.0)


def test_the_line_model_is_fitted_alone_when_asked(synthetic):
    _, log, matches, _ = synthetic
    cal = calibrate_matches(CAMERA, _rows(log), log, matches, CalibrationConfig(models=("line",)))
    assert cal.model == "line" and set(cal.held_out) == {"line"}
    assert all(f.roll_deg == 0.0 for f in cal.frames)  # the line model keeps the logged roll


def test_a_calibrated_georeferencer_projects_with_the_refined_pose(synthetic):
    truth, log, _, cal = synthetic
    rows = _rows(log)
    georef = Georeferencer("telemetry", CAMERA, ORIGIN, calibration=cal)(rows[2])
    refined = cal.apply(rows[2])
    assert refined.alt_m == pytest.approx(100.0 - cal.ground_offset_m)
    e, n = ORIGIN.to_enu(rows[2].lat, rows[2].lon)
    pose = Pose(float(e), float(n), refined.alt_m, refined.heading_deg, refined.roll_deg, refined.pitch_deg)
    uv = np.array([[100.0, 50.0], [700.0, 400.0]])
    assert georef.project(uv) == pytest.approx(image_to_ground(CAMERA, pose, uv), abs=1e-6)
    true_ground = image_to_ground(CAMERA, truth[2], uv)
    assert np.linalg.norm(georef.project(uv) - true_ground, axis=1).max() < 1.0


@pytest.mark.skipif(not (ILKESTON / "metadata.csv").is_file(), reason="ilkeston photos not present")
def test_ilkeston_photos_at_800_px_agree_to_a_metre_after_self_calibration(tmp_path):
    """The real DJI Mini 2 photos: nadir poses from GPS, rel_alt and flight_yaw put one ground
    point tens of metres apart between opposite lines; self-calibration brings it under 1 m."""
    rows = sorted(csv.DictReader((ILKESTON / "metadata.csv").open()), key=lambda r: r["file"])
    (tmp_path / "frames").mkdir()
    tel = []
    for k, r in enumerate(rows):
        image = cv2.imread(str(ILKESTON / "images" / r["file"]))
        cv2.imwrite(str(tmp_path / "frames" / frame_name(k)), cv2.resize(image, (800, 450), interpolation=cv2.INTER_AREA))
        tel.append(TelemetryRow(k, float(k), float(r["lat"]), float(r["lon"]), float(r["rel_alt"]),
                                float(r["flight_yaw"]), 0.0, 0.0))
    write_rows(tmp_path / "telemetry.csv", tel, TELEMETRY_COLUMNS)
    write_metadata(tmp_path, Intrinsics(800, 450, 554.0, 554.0, 400.0, 225.0), 0.2, "ilkeston", "")
    cal = flight_georeferencer("telemetry", Flight.open(tmp_path), calibrate=CalibrationConfig()).calibration
    assert cal is not None and cal.opposite_pairs >= 10 and cal.used
    assert cal.before.opposite.median_m > 20.0
    held = cal.held_out[cal.model].opposite
    assert held.median_m <= 1.0 and held.p90_m <= 2.0
    line4 = [f.pitch_deg for f in cal.frames if f.frame >= 12]  # the northbound line looks ~17° forward
    assert np.median(line4) == pytest.approx(17.0, abs=3.0)
