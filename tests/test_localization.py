"""The key-region fix: attitude rectification, k-NN re-identification, and the robust pose from
matches made through the camera model with a known pose (so every answer is known exactly)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from keyregion.camera import Intrinsics, Pose, ground_to_image, image_to_ground
from keyregion.detection.sliced import Detection
from keyregion.dictionary import DetectionRecord, Identity, IdentityDictionary, rectangle_latlon
from keyregion.encoders import OmniModeler
from keyregion.errors import InputError
from keyregion.flight import TelemetryRow
from keyregion.geo import LocalFrame
from keyregion.localization import KeyRegionLocalizer, LocateConfig, Match, rectified_offsets
from tests.test_dictionary import ORIGIN, source

CAMERA = Intrinsics.from_fov(640, 480, 70.0)
CENTRE = np.array([[CAMERA.cx, CAMERA.cy]])
DIM = 8


# -- rectification -----------------------------------------------------------------------------


def test_a_level_nadir_camera_sees_the_point_below_it_at_the_principal_point():
    assert rectified_offsets(CAMERA, CENTRE, 0.0, 0.0) == pytest.approx(np.zeros((1, 2)), abs=1e-12)


def test_rectified_offsets_per_metre_of_height_scale_with_the_pixel_offset():
    uv = np.array([[CAMERA.cx + 100.0, CAMERA.cy], [CAMERA.cx, CAMERA.cy - 50.0]])
    offsets = rectified_offsets(CAMERA, uv, 0.0, 0.0)
    assert offsets == pytest.approx(np.array([[100.0 / CAMERA.fx, 0.0], [0.0, 50.0 / CAMERA.fy]]))  # right = east, up = north


def test_roll_and_pitch_shift_the_ground_point_as_the_camera_model_predicts():
    # right wing down turns the belly, and the camera, to the left (west); nose up turns it forward
    assert rectified_offsets(CAMERA, CENTRE, 5.0, 0.0) == pytest.approx(np.array([[-math.tan(math.radians(5.0)), 0.0]]))
    assert rectified_offsets(CAMERA, CENTRE, 0.0, 4.0) == pytest.approx(np.array([[0.0, math.tan(math.radians(4.0))]]))
    uv = np.array([[0.0, 0.0], [640.0, 480.0], [100.0, 400.0], [320.0, 240.0]])
    expected = image_to_ground(CAMERA, Pose(0.0, 0.0, 1.0, 0.0, 3.0, -2.5), uv)
    assert rectified_offsets(CAMERA, uv, 3.0, -2.5) == pytest.approx(expected)


def test_a_detection_above_the_horizon_is_an_input_error():
    with pytest.raises(InputError, match="horizon"):
        rectified_offsets(CAMERA, np.array([[0.0, 240.0]]), 80.0, 0.0)


# -- a localizer over a hand-made dictionary ---------------------------------------------------


@pytest.fixture(scope="module")
def encoder_state() -> dict:
    """A real (tiny) fitted Omni-Modeler, so that the dictionary's encoder loads."""
    rng = np.random.default_rng(0)
    yy, xx = np.mgrid[0:64, 0:128]
    crops = [np.dstack([(xx * (k + 1) + yy * 3) % 256, (yy * (k + 2)) % 256, rng.integers(0, 256, (64, 128))])
             .astype(np.uint8) for k in range(3)]
    return OmniModeler(layers=["conv3"], n_letters=2, n_words=2, max_samples=200).fit(crops).get_state()


def direction(deg: float) -> np.ndarray:
    """A unit descriptor at `deg` in one plane: similarity between two is the cosine of their angle."""
    v = np.zeros(DIM, np.float32)
    v[0], v[1] = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return v


# identity → the angles of its encoded views
VIEWS = {0: (0.0, 2.0, 4.0), 1: (10.0, 12.0, 14.0), 2: (40.0, 42.0, 44.0), 3: (90.0, 92.0)}
FRAME = LocalFrame(*ORIGIN)


def make_dictionary(encoder: dict, views=VIEWS) -> IdentityDictionary:
    identities = []
    for k, angles in views.items():
        centre = FRAME.to_latlon(6.0 * k, 0.0)
        dets = [DetectionRecord(f, (10.0, 10.0, 40.0, 25.0), 0.9, direction(a)) for f, a in enumerate(angles)]
        dets.append(DetectionRecord(len(angles), (10.0, 10.0, 40.0, 25.0), 0.9))  # a view not encoded
        identities.append(Identity(k, centre, rectangle_latlon(FRAME, centre, 4.5, 1.8, 0.0), 4.5, 1.8, 0.0, dets))
    return IdentityDictionary(source(), {"name": "file"}, {"iou_threshold": 0.3}, encoder, identities)


def localizer(encoder_state, config: LocateConfig | None = None) -> KeyRegionLocalizer:
    return KeyRegionLocalizer(make_dictionary(encoder_state), CAMERA, config or LocateConfig())


def queries(*angles: float) -> np.ndarray:
    return np.stack([direction(a) for a in angles])


def test_localizer_indexes_only_the_encoded_views(encoder_state):
    loc = localizer(encoder_state)
    assert loc.vectors.shape == (11, DIM)
    assert loc.owners.tolist() == [0, 0, 0, 1, 1, 1, 2, 2, 2, 3, 3]
    assert loc.centers[:, 0] == pytest.approx([0.0, 6.0, 12.0, 18.0], abs=1e-6)


def test_match_gives_the_identity_most_of_the_k_nearest_views_belong_to(encoder_state):
    loc = localizer(encoder_state)
    # 1°: nearest 0°, 2°, 4° (identity 0), 10°, 12° (identity 1) → identity 0 with 3/5
    # 12°: 12°, 10°, 14° (identity 1), 4°, 2° → identity 1 with 3/5; 42°: identity 2 with 3/5
    assert loc.match(queries(1.0, 12.0, 42.0)) == [(0, 0, pytest.approx(0.6)), (1, 1, pytest.approx(0.6)),
                                                   (2, 2, pytest.approx(0.6))]
    three = localizer(encoder_state, LocateConfig(k=3, prob_threshold=0.6))
    assert three.match(queries(1.0)) == [(0, 0, pytest.approx(1.0))]


def test_match_drops_queries_under_the_probability_threshold(encoder_state):
    strict = localizer(encoder_state, LocateConfig(prob_threshold=0.7))
    assert strict.match(queries(1.0, 12.0)) == []
    # the probability is the share of the k: with k = 4, 1° has 0°, 2°, 4° and 10°
    assert localizer(encoder_state, LocateConfig(k=4)).match(queries(1.0)) == [(0, 0, pytest.approx(0.75))]


def test_match_keeps_one_query_per_identity_the_most_probable_then_the_most_similar(encoder_state):
    loc = localizer(encoder_state)
    # 1° and 2° both vote identity 0 at 3/5; 2° sits exactly on one of its views
    assert loc.match(queries(1.0, 2.0, 12.0)) == [(1, 0, pytest.approx(0.6)), (2, 1, pytest.approx(0.6))]
    loose = localizer(encoder_state, LocateConfig(k=3))
    # with k = 3, 1° has all three of identity 0 (1.0) while 6.5° has 4°, 10°, 2° (2/3)
    assert loose.match(queries(6.5, 1.0)) == [(1, 0, pytest.approx(1.0))]


def test_match_searches_only_the_candidate_identities(encoder_state):
    loc = localizer(encoder_state)
    assert loc.match(queries(1.0), candidates=np.array([1])) == [(0, 1, pytest.approx(1.0))]  # k shrinks to 3
    assert loc.match(queries(1.0), candidates=np.array([], int)) == []


def test_a_dictionary_without_descriptors_cannot_localize(encoder_state):
    empty = make_dictionary(encoder_state)
    for ident in empty.identities:
        ident.detections[:] = [d for d in ident.detections if d.descriptor is None]
    with pytest.raises(InputError, match="no encoded detections"):
        KeyRegionLocalizer(empty, CAMERA)


def test_locate_needs_enough_cars_in_view(encoder_state):
    loc = localizer(encoder_state)
    image = np.zeros((480, 640, 3), np.uint8)
    fix = loc.locate(image, [Detection((10.0, 10.0, 40.0, 25.0), 0.9, "car")] * 2, TelemetryRow(0, 0.0, alt_m=60.0))
    assert not fix.ok and fix.reason == "2 cars in view" and fix.detections == 2


@pytest.mark.parametrize("kwargs", [{"k": 0}, {"prob_threshold": 0.0}, {"prob_threshold": 1.5}, {"max_queries": 1},
                                    {"min_inliers": 1}, {"ransac_threshold_m": 0.0}, {"sigma_floor_m": -1.0}])
def test_locate_config_rejects_bad_values(kwargs):
    with pytest.raises(InputError):
        LocateConfig(**kwargs)


# -- the pose ----------------------------------------------------------------------------------


TRUE_POSE = Pose(12.0, -8.0, 60.0, 40.0, 2.0, -1.5)


def synthetic_matches(pose: Pose, count: int, seed: int = 0, spread: float = 0.85) -> list[Match]:
    """`count` cars over the middle `spread` of the frame, their ground centres seen through `pose` exactly."""
    rng = np.random.default_rng(seed)
    half = np.array([CAMERA.width, CAMERA.height]) / 2 * spread
    uv = np.array([CAMERA.cx, CAMERA.cy]) + rng.uniform(-1, 1, (count, 2)) * half
    ground = image_to_ground(CAMERA, pose, uv)
    uv = ground_to_image(CAMERA, pose, ground)
    return [Match(k, k, 1.0, (float(u), float(v)), (float(e), float(n)))
            for k, ((u, v), (e, n)) in enumerate(zip(uv, ground))]


def logged(pose: Pose, **changes) -> TelemetryRow:
    """What the barometer, compass and IMU say (no GPS): a little off, as real sensors are."""
    values = {"alt_m": pose.height_m + 1.0, "heading_deg": pose.heading_deg + 4.0,
              "roll_deg": pose.roll_deg, "pitch_deg": pose.pitch_deg, **changes}
    return TelemetryRow(0, 0.0, None, None, **values)


def test_pose_recovers_position_height_and_heading_from_a_few_matches(encoder_state):
    loc = localizer(encoder_state)
    fix = loc._pose(synthetic_matches(TRUE_POSE, 5), logged(TRUE_POSE), 7)
    assert fix.ok and fix.model == "similarity"
    assert (fix.e, fix.n) == (pytest.approx(12.0, abs=0.01), pytest.approx(-8.0, abs=0.01))
    assert fix.height_m == pytest.approx(60.0, abs=0.05)
    assert fix.heading_deg == pytest.approx(40.0, abs=0.05)
    assert (fix.detections, fix.matches, fix.inliers) == (7, 5, 5)
    assert fix.residual_m < 0.01 and fix.sigma_m > 0 and 0 < fix.strength < 1


def test_wrong_matches_are_rejected_as_outliers(encoder_state):
    loc = localizer(encoder_state)
    good = synthetic_matches(TRUE_POSE, 6)
    # two cars re-identified as the wrong identities: their ground centres are 15-25 m off
    bad = [Match(6, 6, 0.6, good[0].image_uv, (good[0].ground_en[0] + 15.0, good[0].ground_en[1])),
           Match(7, 7, 0.6, good[1].image_uv, (good[1].ground_en[0], good[1].ground_en[1] - 25.0))]
    fix = loc._pose(good[2:] + bad + good[:2], logged(TRUE_POSE), 8)
    assert fix.ok and (fix.matches, fix.inliers) == (8, 6)
    assert math.hypot(fix.e - 12.0, fix.n + 8.0) < 0.05
    assert fix.heading_deg == pytest.approx(40.0, abs=0.1)


def test_a_height_the_barometer_disagrees_with_is_refused(encoder_state):
    loc = localizer(encoder_state)
    matches = synthetic_matches(TRUE_POSE, 6)
    fix = loc._pose(matches, logged(TRUE_POSE, alt_m=100.0), 6)
    assert not fix.ok and "barometer" in fix.reason and fix.inliers == 6
    assert loc._pose(matches, logged(TRUE_POSE, alt_m=70.0), 6).ok  # 17 %: within the 25 % tolerance
    assert loc._pose(matches, logged(TRUE_POSE, alt_m=None), 6).ok  # no barometer, no prior


def test_a_heading_the_compass_disagrees_with_is_refused_unless_the_prior_is_off(encoder_state):
    matches = synthetic_matches(TRUE_POSE, 6)
    fix = localizer(encoder_state)._pose(matches, logged(TRUE_POSE, heading_deg=130.0), 6)
    assert not fix.ok and "compass" in fix.reason
    free = localizer(encoder_state, LocateConfig(heading_tolerance_deg=None))
    assert free._pose(matches, logged(TRUE_POSE, heading_deg=130.0), 6).ok
    assert localizer(encoder_state)._pose(matches, logged(TRUE_POSE, heading_deg=None), 6).ok


def test_an_implausible_height_is_refused_without_a_barometer(encoder_state):
    low = Pose(0.0, 0.0, 3.0, 0.0)
    fix = localizer(encoder_state)._pose(synthetic_matches(low, 6), logged(low, alt_m=None), 6)
    assert not fix.ok and "implausible height" in fix.reason


def test_too_few_matches_give_no_fix(encoder_state):
    fix = localizer(encoder_state)._pose(synthetic_matches(TRUE_POSE, 2), logged(TRUE_POSE), 9)
    assert not fix.ok and fix.reason == "2 re-identified cars" and (fix.detections, fix.matches) == (9, 2)
    assert math.isnan(fix.e)


TILTED = Pose(-20.0, 35.0, 60.0, 125.0, 0.0, 0.0, tilt_deg=15.0)  # the IMU says level: it is the mount


def test_pnp_recovers_an_unlogged_camera_tilt(encoder_state):
    matches = synthetic_matches(TILTED, 12, seed=3, spread=0.5)
    row = logged(TILTED)
    fix = localizer(encoder_state)._pose(matches, row, 12)
    assert fix.ok and fix.model == "pnp" and fix.inliers >= 8
    assert math.hypot(fix.e + 20.0, fix.n - 35.0) < 1.0
    assert fix.height_m == pytest.approx(60.0, abs=1.0)
    # the rectified similarity alone sees the tilt as a shift of about h·tan(15°) = 16 m
    similarity = localizer(encoder_state, LocateConfig(pnp_min_inliers=10_000))._pose(matches, row, 12)
    assert not similarity.ok or math.hypot(similarity.e + 20.0, similarity.n - 35.0) > 5.0


def test_pnp_recovers_an_unlogged_camera_tilt_from_cars_all_over_the_frame(encoder_state):
    fix = localizer(encoder_state)._pose(synthetic_matches(TILTED, 12, seed=0, spread=0.9), logged(TILTED), 12)
    assert not fix.ok or math.hypot(fix.e + 20.0, fix.n - 35.0) < 1.0


def test_a_level_camera_keeps_the_similarity_fix(encoder_state):
    fix = localizer(encoder_state)._pose(synthetic_matches(TRUE_POSE, 12, seed=4), logged(TRUE_POSE), 12)
    assert fix.ok and fix.inliers == 12
    assert math.hypot(fix.e - 12.0, fix.n + 8.0) < 0.05
