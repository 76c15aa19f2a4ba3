"""The key-region fix: attitude rectification, k-NN re-identification, and the robust pose from
matches made through the camera model with a known pose (so every answer is known exactly)."""

from __future__ import annotations

import math
from dataclasses import replace
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from keyregion.camera import Intrinsics, Pose, ground_to_image, image_to_ground
from keyregion.detection.sliced import Detection
from keyregion.dictionary import DetectionRecord, Identity, IdentityDictionary, rectangle_latlon
from keyregion.encoders import OmniModeler
from keyregion.errors import InputError
from keyregion.flight import Flight, TelemetryRow, read_truth
from keyregion.geo import LocalFrame, ReferenceMap, angle_between_deg
from keyregion.localization import (INIT_SIGMA_M, ChainConfig, FallbackLocalizer, Fix, IdentityIndex, KeypointLocalizer,
                                    KeyRegionLocalizer, LocateConfig, Match, Prior, build_localizer, choose_pose,
                                    locate_flight, predicted_ground, rectified_offsets, solve_ground_pose,
                                    stage_seconds)
from keyregion.localization import localizers as localizers_module
from keyregion.registration import RegistrarConfig, make_registrar
from tests.test_dictionary import ORIGIN, fake_encoder, source

CAMERA = Intrinsics.from_fov(640, 480, 70.0)
CENTRE = np.array([[CAMERA.cx, CAMERA.cy]])
DIM = 2 + 12 * 4 * 4  # the tiny encoder below: 2 words of one layer, and the HSV colour bins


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


def make_dictionary(encoder: dict, views=VIEWS, centres_en: dict | None = None) -> IdentityDictionary:
    """Identity k at (6k, 0) m unless `centres_en` places it."""
    identities = []
    for k, angles in views.items():
        centre = FRAME.to_latlon(*(centres_en[k] if centres_en else (6.0 * k, 0.0)))
        dets = [DetectionRecord(f, (10.0, 10.0, 40.0, 25.0), 0.9, direction(a)) for f, a in enumerate(angles)]
        dets.append(DetectionRecord(len(angles), (10.0, 10.0, 40.0, 25.0), 0.9))  # a view not encoded
        identities.append(Identity(k, centre, rectangle_latlon(FRAME, centre, 4.5, 1.8, 0.0), 4.5, 1.8, 0.0, dets))
    return IdentityDictionary(source(), {"name": "file"}, {"iou_threshold": 0.3}, encoder, identities)


def index(config: LocateConfig | None = None) -> IdentityIndex:
    return IdentityIndex(make_dictionary(fake_encoder()), config or LocateConfig())


def queries(*angles: float) -> np.ndarray:
    return np.stack([direction(a) for a in angles])


def test_the_identity_index_holds_only_the_encoded_views():
    loc = index()
    assert loc.vectors.shape == (11, DIM)
    assert loc.owners.tolist() == [0, 0, 0, 1, 1, 1, 2, 2, 2, 3, 3]
    assert loc.centers[:, 0] == pytest.approx([0.0, 6.0, 12.0, 18.0], abs=1e-6)


def test_match_gives_the_identity_most_of_the_k_nearest_views_belong_to():
    loc = index()
    # 1°: nearest 0°, 2°, 4° (identity 0), 10°, 12° (identity 1) → identity 0 with 3/5
    # 12°: 12°, 10°, 14° (identity 1), 4°, 2° → identity 1 with 3/5; 42°: identity 2 with 3/5
    assert loc.match(queries(1.0, 12.0, 42.0)) == [(0, 0, pytest.approx(0.6)), (1, 1, pytest.approx(0.6)),
                                                   (2, 2, pytest.approx(0.6))]
    three = index(LocateConfig(k=3, prob_threshold=0.6))
    assert three.match(queries(1.0)) == [(0, 0, pytest.approx(1.0))]


def test_match_drops_queries_under_the_probability_threshold():
    strict = index(LocateConfig(prob_threshold=0.7))
    assert strict.match(queries(1.0, 12.0)) == []
    # the probability is the share of the k: with k = 4, 1° has 0°, 2°, 4° and 10°
    assert index(LocateConfig(k=4)).match(queries(1.0)) == [(0, 0, pytest.approx(0.75))]


def test_match_keeps_one_query_per_identity_the_most_probable_then_the_most_similar():
    loc = index()
    # 1° and 2° both vote identity 0 at 3/5; 2° sits exactly on one of its views
    assert loc.match(queries(1.0, 2.0, 12.0)) == [(1, 0, pytest.approx(0.6)), (2, 1, pytest.approx(0.6))]
    loose = index(LocateConfig(k=3))
    # with k = 3, 1° has all three of identity 0 (1.0) while 6.5° has 4°, 10°, 2° (2/3)
    assert loose.match(queries(6.5, 1.0)) == [(1, 0, pytest.approx(1.0))]


def test_match_searches_only_the_candidate_identities():
    loc = index()
    assert loc.match(queries(1.0), candidates=np.array([1])) == [(0, 1, pytest.approx(1.0))]  # k shrinks to 3
    assert loc.match(queries(1.0), candidates=np.array([], int)) == []


def test_a_threshold_most_identities_cannot_reach_is_warned_about(encoder_state):
    # identities have at most 3 encoded views: 4 of 5 neighbours on one identity are impossible
    assert "only 0% of the identities" in index(LocateConfig(prob_threshold=0.8)).warnings[0]
    assert index(LocateConfig(prob_threshold=0.6)).warnings == []
    # the localizer says so too, before a flight runs for nothing
    strict = KeyRegionLocalizer(make_dictionary(encoder_state), CAMERA, LocateConfig(prob_threshold=0.8))
    assert strict.warnings == index(LocateConfig(prob_threshold=0.8)).warnings


def test_a_dictionary_without_descriptors_cannot_localize():
    empty = make_dictionary(fake_encoder())
    for ident in empty.identities:
        ident.detections[:] = [d for d in ident.detections if d.descriptor is None]
    with pytest.raises(InputError, match="no encoded detections"):
        IdentityIndex(empty)


def test_locate_needs_enough_cars_in_view(encoder_state):
    loc = KeyRegionLocalizer(make_dictionary(encoder_state), CAMERA)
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


def pose(matches: list[Match], row: TelemetryRow, detections: int, config: LocateConfig = LocateConfig()) -> Fix:
    return solve_ground_pose(matches, CAMERA, row, config, detections)


def test_pose_recovers_position_height_and_heading_from_a_few_matches():
    fix = pose(synthetic_matches(TRUE_POSE, 5), logged(TRUE_POSE), 7)
    assert fix.ok and fix.model == "similarity"
    assert (fix.e, fix.n) == (pytest.approx(12.0, abs=0.01), pytest.approx(-8.0, abs=0.01))
    assert fix.height_m == pytest.approx(60.0, abs=0.05)
    assert fix.heading_deg == pytest.approx(40.0, abs=0.05)
    assert (fix.detections, fix.matches, fix.inliers) == (7, 5, 5)
    assert fix.residual_m < 0.01 and fix.sigma_m > 0 and 0 < fix.strength < 1


def test_wrong_matches_are_rejected_as_outliers():
    good = synthetic_matches(TRUE_POSE, 6)
    # two cars re-identified as the wrong identities: their ground centres are 15-25 m off
    bad = [Match(6, 6, 0.6, good[0].image_uv, (good[0].ground_en[0] + 15.0, good[0].ground_en[1])),
           Match(7, 7, 0.6, good[1].image_uv, (good[1].ground_en[0], good[1].ground_en[1] - 25.0))]
    fix = pose(good[2:] + bad + good[:2], logged(TRUE_POSE), 8)
    assert fix.ok and (fix.matches, fix.inliers) == (8, 6)
    assert math.hypot(fix.e - 12.0, fix.n + 8.0) < 0.05
    assert fix.heading_deg == pytest.approx(40.0, abs=0.1)


def test_a_height_the_barometer_disagrees_with_is_refused():
    matches = synthetic_matches(TRUE_POSE, 6)
    fix = pose(matches, logged(TRUE_POSE, alt_m=100.0), 6)
    assert not fix.ok and "barometer" in fix.reason and fix.inliers == 6
    assert pose(matches, logged(TRUE_POSE, alt_m=70.0), 6).ok  # 17 %: within the 25 % tolerance
    assert pose(matches, logged(TRUE_POSE, alt_m=None), 6).ok  # no barometer, no prior


def test_a_heading_the_compass_disagrees_with_is_refused_unless_the_prior_is_off():
    matches = synthetic_matches(TRUE_POSE, 6)
    fix = pose(matches, logged(TRUE_POSE, heading_deg=130.0), 6)
    assert not fix.ok and "compass" in fix.reason
    assert fix.compass_off_deg == pytest.approx(angle_between_deg(130.0, TRUE_POSE.heading_deg), abs=1.0)
    barometer = pose(matches, logged(TRUE_POSE, heading_deg=130.0, alt_m=200.0), 6)
    assert "barometer" in barometer.reason and math.isnan(barometer.compass_off_deg)  # not the compass alone
    assert pose(matches, logged(TRUE_POSE, heading_deg=130.0), 6, LocateConfig(heading_tolerance_deg=None)).ok
    assert pose(matches, logged(TRUE_POSE, heading_deg=None), 6).ok


def test_an_implausible_height_is_refused_without_a_barometer():
    low = Pose(0.0, 0.0, 3.0, 0.0)
    fix = pose(synthetic_matches(low, 6), logged(low, alt_m=None), 6)
    assert not fix.ok and "implausible height" in fix.reason


def test_too_few_matches_give_no_fix():
    fix = pose(synthetic_matches(TRUE_POSE, 2), logged(TRUE_POSE), 9)
    assert not fix.ok and fix.reason == "2 re-identified cars" and (fix.detections, fix.matches) == (9, 2)
    assert math.isnan(fix.e)


TILTED = Pose(-20.0, 35.0, 60.0, 125.0, 0.0, 0.0, tilt_deg=15.0)  # the IMU says level: it is the mount


def test_pnp_recovers_an_unlogged_camera_tilt():
    matches = synthetic_matches(TILTED, 12, seed=3, spread=0.5)
    row = logged(TILTED)
    fix = pose(matches, row, 12)
    assert fix.ok and fix.model == "pnp" and fix.inliers >= 8
    assert math.hypot(fix.e + 20.0, fix.n - 35.0) < 1.0
    assert fix.height_m == pytest.approx(60.0, abs=1.0)
    # the rectified similarity alone sees the tilt as a shift of about h·tan(15°) = 16 m
    similarity = pose(matches, row, 12, LocateConfig(pnp_min_inliers=10_000))
    assert not similarity.ok or math.hypot(similarity.e + 20.0, similarity.n - 35.0) > 5.0


def test_pnp_recovers_an_unlogged_camera_tilt_from_cars_all_over_the_frame():
    fix = pose(synthetic_matches(TILTED, 12, seed=0, spread=0.9), logged(TILTED), 12)
    assert not fix.ok or math.hypot(fix.e + 20.0, fix.n - 35.0) < 1.0


def test_a_level_camera_keeps_the_similarity_fix():
    fix = pose(synthetic_matches(TRUE_POSE, 12, seed=4), logged(TRUE_POSE), 12)
    assert fix.ok and fix.inliers == 12
    assert math.hypot(fix.e - 12.0, fix.n + 8.0) < 0.05


def test_the_pnp_pose_needs_half_the_residual_of_the_similarity_when_both_explain_every_car():
    level = Fix(True, "", 1.0, 2.0, 60.0, 40.0, inliers=12, residual_m=0.4, model="similarity")

    def chosen(**tilted) -> str:
        return choose_pose(level, Fix(True, "", 3.0, 4.0, 60.0, 40.0, model="pnp", **{"inliers": 12, **tilted})).model

    assert chosen(residual_m=0.2) == "pnp"
    assert chosen(residual_m=0.25) == "similarity"  # better, but not clearly better
    assert chosen(residual_m=0.2, inliers=11) == "similarity"  # explains fewer cars
    assert chosen(residual_m=0.4, inliers=16) == "pnp"  # clearly more cars: 1.25 * 12 + 1
    assert chosen(residual_m=0.4, inliers=15) == "similarity"
    assert choose_pose(None, level) is level and choose_pose(level, None) is level and choose_pose(None, None) is None
    assert choose_pose(replace(level, ok=False), replace(level, model="pnp")).model == "pnp"


@pytest.mark.parametrize("seed", range(4))
def test_a_level_camera_with_noisy_ground_points_keeps_the_similarity_even_when_pnp_is_offered(seed):
    nadir = Pose(12.0, -8.0, 60.0, 40.0)
    rng = np.random.default_rng(100 + seed)
    matches = [replace(m, ground_en=tuple(np.add(m.ground_en, rng.normal(0.0, 0.3, 2))))
               for m in synthetic_matches(nadir, 12, seed=seed)]
    for config in (LocateConfig(), LocateConfig(pnp_min_tilt_deg=0.0)):  # the second always offers a PnP pose
        fix = pose(matches, logged(nadir), 12, config)
        assert fix.ok and fix.model == "similarity"
        assert math.hypot(fix.e - 12.0, fix.n + 8.0) < 0.5


# -- guided matching from the filter's prediction ----------------------------------------------


GUIDE_TRUTH = Pose(9.0, 2.0, 60.0, 40.0, 2.0, -1.5)


def seen(pose: Pose, *ground_en: tuple[float, float]) -> np.ndarray:
    """Where the camera at `pose` sees these ground points."""
    return ground_to_image(CAMERA, pose, np.array(ground_en, float))


def guide(loc: IdentityIndex, angles, ground_en, sigma_m: float = 0.3, exact: bool = False):
    """Guided matches of cars at `ground_en` with descriptors at `angles`, from a prediction a
    little off the truth (half a metre, 2°, a barometer half a metre high) unless `exact`."""
    near, heading = ((9.0, 2.0), 40.0) if exact else ((9.4, 1.7), 42.0)
    row = logged(GUIDE_TRUTH, alt_m=60.0 if exact else 60.5)
    predicted = predicted_ground(CAMERA, seen(GUIDE_TRUTH, *ground_en), row, near, heading)
    return loc.guided(queries(*angles), predicted, sigma_m)


def test_predicted_ground_points_are_where_the_predicted_camera_sees_the_cars():
    cars = np.array([(0.3, 0.2), (6.0, -0.4), (17.8, 0.3)])
    row = logged(GUIDE_TRUTH, alt_m=GUIDE_TRUTH.height_m)
    predicted = predicted_ground(CAMERA, seen(GUIDE_TRUTH, *cars), row, (9.0, 2.0), GUIDE_TRUTH.heading_deg)
    assert predicted == pytest.approx(cars, abs=1e-6)


def test_guided_matching_gives_each_car_the_identity_at_its_predicted_ground_point():
    # looks do not matter when one identity is within reach: 150° is like no identity's views
    cars = [(0.3, 0.2), (6.0, -0.4), (12.2, 0.0), (17.8, 0.3)]
    assert guide(index(), [150.0] * 4, cars) == [(q, q, pytest.approx(1.0)) for q in range(4)]


def test_guided_matching_takes_the_most_similar_of_the_identities_within_reach():
    loc = index()
    # a 2 m sigma reaches 2 + 6 = 8 m: identities 0, 1 and 2 around (6, 0), each with probability 1/3
    assert guide(loc, [41.0], [(6.0, 0.0)], sigma_m=2.0) == [(0, 2, pytest.approx(1 / 3))]
    assert guide(loc, [11.0], [(6.0, 0.0)], sigma_m=2.0) == [(0, 1, pytest.approx(1 / 3))]
    assert guide(loc, [41.0], [(6.0, 0.0)], sigma_m=0.3) == [(0, 1, pytest.approx(1.0))]  # only 1 is in reach


def test_guided_matching_gives_an_identity_to_one_car_the_most_similar():
    loc = index()
    twins = [(6.0, 0.0), (6.5, 0.8)]  # both within reach of identity 1 alone
    assert guide(loc, [30.0, 12.0], twins) == [(1, 1, pytest.approx(1.0))]  # 12° is one of its views
    assert guide(loc, [12.0, 30.0], twins) == [(0, 1, pytest.approx(1.0))]


def test_guided_matching_reaches_the_guide_margin_plus_three_sigma():
    loc = index()
    car = [(0.0, 4.0)]  # 4 m from identity 0, 7.2 m from identity 1
    assert guide(loc, [150.0], car, sigma_m=0.3, exact=True) == []  # 2 + 0.9 m
    assert guide(loc, [150.0], car, sigma_m=0.6, exact=True) == []  # 2 + 1.8 m
    assert guide(loc, [150.0], car, sigma_m=0.7, exact=True) == [(0, 0, pytest.approx(1.0))]  # 2 + 2.1 m
    wide = index(LocateConfig(guide_margin_m=4.5))
    assert guide(wide, [150.0], car, sigma_m=0.0, exact=True) == [(0, 0, pytest.approx(1.0))]


# -- locate: k-NN first, then guided matches for what it left --------------------------------


# a lot of ten cars: three that look like no other, seven near-identical ones the k-NN vote
# cannot tell apart (two views each, all at 150°: at most 2 of 5 neighbours agree)
LOT_VIEWS = {0: (0.0, 2.0, 4.0), 1: (40.0, 42.0, 44.0), 2: (80.0, 82.0, 84.0),
             **{k: (150.0, 150.0) for k in range(3, 10)}}
LOT_CENTRES = {k: (8.0 * (k % 5) - 16.0, 7.0 if k < 5 else -7.0) for k in range(10)}
LOT_TRUTH = Pose(1.5, -0.5, 60.0, 20.0, 1.0, -1.0)


def lot_localizer(encoder_state, descriptors: np.ndarray, **config) -> KeyRegionLocalizer:
    """A localizer whose encoder describes the frame's cars as `descriptors` (in detection order)."""
    loc = KeyRegionLocalizer(make_dictionary(encoder_state, LOT_VIEWS, LOT_CENTRES), CAMERA, LocateConfig(**config))
    loc.encoder = SimpleNamespace(prepare=lambda image, bbox, gsd: bbox, transform=lambda crops: descriptors)
    return loc


def locate_lot(loc: KeyRegionLocalizer, monkeypatch, guided: bool = True, **row_changes) -> tuple[Fix, list[Match]]:
    """One car seen at each identity of the lot; the fix and the matches the pose was fitted to."""
    uv = seen(LOT_TRUTH, *LOT_CENTRES.values())
    dets = [Detection((u - 12.0, v - 6.0, u + 12.0, v + 6.0), 0.9) for u, v in uv]
    fitted: list[list[Match]] = []
    solve = localizers_module.solve_ground_pose
    monkeypatch.setattr(localizers_module, "solve_ground_pose",
                        lambda matches, *args: fitted.append(matches) or solve(matches, *args))
    prior = Prior((1.9, -0.2), 0.3, 22.0) if guided else None
    times: dict[str, float] = {}
    fix = loc.locate(np.zeros((CAMERA.height, CAMERA.width, 3), np.uint8), dets, logged(LOT_TRUTH, **row_changes),
                     prior, times)
    assert set(times) == {"encode", "match", "pose"}
    return fix, fitted[0]


def test_guided_matches_fill_in_what_the_k_nn_vote_could_not_tell_apart(encoder_state, monkeypatch):
    loc = lot_localizer(encoder_state, queries(1.0, 41.0, 81.0, *[150.0] * 7))
    fix, matches = locate_lot(loc, monkeypatch)
    assert [(m.detection, m.identity) for m in matches if not m.guided] == [(0, 0), (1, 1), (2, 2)]
    assert [(m.detection, m.identity) for m in matches if m.guided] == [(q, q) for q in range(3, 10)]
    assert fix.ok and (fix.matches, fix.inliers) == (10, 10)
    assert math.hypot(fix.e - 1.5, fix.n + 0.5) < 0.05
    alone, _ = locate_lot(loc, monkeypatch, guided=False)  # without a prediction: k-NN's three only
    assert alone.ok and alone.matches == 3


@pytest.mark.parametrize("alt_m", [None, 0.0])
def test_guided_matching_needs_the_barometer(encoder_state, monkeypatch, alt_m):
    loc = lot_localizer(encoder_state, queries(1.0, 41.0, 81.0, *[150.0] * 7))
    _, matches = locate_lot(loc, monkeypatch, alt_m=alt_m)
    assert [m.guided for m in matches] == [False] * 3


def test_guided_matches_never_reuse_a_car_or_an_identity_that_k_nn_took(encoder_state, monkeypatch):
    # car 9 looks even more like identity 1 than car 1 does: k-NN gives identity 1 to car 9 (a wrong
    # match), so geometry may neither give car 1 identity 1 again nor car 9 its own identity 9
    loc = lot_localizer(encoder_state, queries(1.0, 41.0, 81.0, *[150.0] * 6, 41.5))
    fix, matches = locate_lot(loc, monkeypatch)
    pairs = [(m.detection, m.identity) for m in matches]
    assert [p for p, m in zip(pairs, matches) if not m.guided] == [(0, 0), (2, 2), (9, 1)]
    assert [p for p, m in zip(pairs, matches) if m.guided] == [(q, q) for q in range(3, 9)]
    assert len({q for q, _ in pairs}) == len({i for _, i in pairs}) == len(pairs) == 9
    assert fix.ok and fix.inliers == 8  # RANSAC drops the wrong one
    assert math.hypot(fix.e - 1.5, fix.n + 0.5) < 0.05


def test_a_fix_is_trusted_only_when_enough_of_its_matches_came_from_appearance(encoder_state, monkeypatch):
    descriptors = queries(1.0, 41.0, 81.0, *[150.0] * 7)
    fix, _ = locate_lot(lot_localizer(encoder_state, descriptors), monkeypatch)
    assert fix.inliers == 10 and not fix.trusted  # ten inliers, but seven are the prediction's own
    fix, _ = locate_lot(lot_localizer(encoder_state, descriptors, trusted_inliers=4), monkeypatch)
    assert not fix.trusted
    fix, _ = locate_lot(lot_localizer(encoder_state, descriptors, trusted_inliers=3), monkeypatch)
    assert fix.trusted
    fix, _ = locate_lot(lot_localizer(encoder_state, descriptors, trusted_inliers=3), monkeypatch, guided=False)
    assert fix.inliers == 3 and fix.trusted


# -- key-region fixes first, keypoints where they fail -----------------------------------------


class StubLocalizer:
    """Answers every frame with one `Fix` (its stage taking `seconds`) and remembers its priors."""

    frame, needs_prior, source, warnings = FRAME, False, "key-region", []

    def __init__(self, fix: Fix, stage: str, seconds: float) -> None:
        self.fix, self.stage, self.seconds, self.calls = fix, stage, seconds, []

    def locate(self, image, detections, row, prior=None, times=None) -> Fix:
        self.calls.append(prior)
        if times is not None:
            times[self.stage] = self.seconds
        return self.fix


NO_CARS = Fix(False, "2 cars in view", detections=2)
KEYPOINT_FIX = Fix(True, "", 3.0, 4.0, 61.0, 90.0, matches=40, inliers=30, residual_m=0.3, model="homography",
                   strength=0.5, sigma_m=0.7)
PRIOR = Prior((5.0, 6.0), 1.5, 80.0)


def fall_back(primary: Fix, fallback: Fix) -> tuple[Fix, dict, StubLocalizer, StubLocalizer]:
    first, second = StubLocalizer(primary, "encode", 0.1), StubLocalizer(fallback, "register", 0.2)
    times: dict[str, float] = {}
    fix = FallbackLocalizer(first, second).locate(np.zeros((4, 4, 3), np.uint8), [], TelemetryRow(0, 0.0), PRIOR,
                                                  times)
    return fix, times, first, second


def test_a_key_region_fix_is_used_as_it_is_without_asking_for_keypoints():
    ok = Fix(True, "", 1.0, 2.0, 60.0, 10.0, detections=12, inliers=8, model="similarity")
    fix, times, _, keypoints = fall_back(ok, KEYPOINT_FIX)
    assert fix == ok and keypoints.calls == [] and times == {"encode": 0.1}


def test_where_the_key_region_fix_fails_the_keypoint_fix_is_used_and_says_so():
    fix, times, cars, keypoints = fall_back(NO_CARS, KEYPOINT_FIX)
    assert fix.ok and (fix.e, fix.n, fix.height_m, fix.heading_deg) == (3.0, 4.0, 61.0, 90.0)
    assert fix.model == "keypoints-homography"
    assert (fix.matches, fix.inliers, fix.sigma_m) == (40, 30, 0.7)
    assert fix.detections == 2  # the frame's cars, which keypoints do not count
    assert times == {"encode": 0.1, "register": 0.2}
    assert cars.calls == keypoints.calls == [PRIOR]  # the same prediction for both


def test_when_both_fixes_fail_the_reason_names_both():
    fix, times, _, _ = fall_back(NO_CARS, Fix(False, "6 matches < 8"))
    assert not fix.ok and fix.reason == "2 cars in view; keypoints: 6 matches < 8"
    assert fix.detections == 2 and times == {"encode": 0.1, "register": 0.2} and math.isnan(fix.compass_off_deg)
    turned, _, _, _ = fall_back(NO_CARS, Fix(False, "heading 40 deg disagrees with the compass's 222 deg",
                                             compass_off_deg=178.0))
    assert turned.compass_off_deg == 178.0   # the keypoints' compass refusal reaches kr-locate's warning


def test_keypoint_fixes_come_in_the_frame_they_are_asked_for(pipeline_world, locate_flight_folder):
    flight = Flight.open(locate_flight_folder)
    ref_map = ReferenceMap.open(pipeline_world / "map.tif")
    registrar = make_registrar("sift", ref_map)
    other = LocalFrame(ref_map.frame.lat0 + 0.001, ref_map.frame.lon0 - 0.002)  # 111 m north, 171 m west
    in_map = KeypointLocalizer(ref_map, registrar, flight.camera)
    in_other = KeypointLocalizer(ref_map, registrar, flight.camera, frame=other)
    assert in_map.frame == ref_map.frame and in_other.frame == other
    fixed = 0
    for row, truth in list(zip(flight.telemetry, read_truth(locate_flight_folder / "truth.csv")))[:4]:
        image = flight.read_frame(row.frame)
        a, b = in_map.locate(image, [], row), in_other.locate(image, [], row)
        assert a.ok == b.ok
        if not a.ok:
            continue
        fixed += 1
        converted = other.to_enu(*ref_map.frame.to_latlon(a.e, a.n))
        assert (b.e, b.n) == (pytest.approx(converted[0], abs=1e-6), pytest.approx(converted[1], abs=1e-6))
        assert (b.height_m, b.heading_deg, b.inliers) == (a.height_m, a.heading_deg, a.inliers)
        true_en = other.to_enu(truth.lat, truth.lon)
        assert math.hypot(b.e - true_en[0], b.n - true_en[1]) < 5.0
    assert fixed >= 2


# -- the flight loop and the factory -------------------------------------------------------------


def stub_flight(frames: int) -> SimpleNamespace:
    rows = [TelemetryRow(k, float(k), alt_m=60.0) for k in range(frames)]
    frame = np.zeros((4, 4, 3), np.uint8)
    return SimpleNamespace(telemetry=rows, read_ahead=lambda rows: ((row, frame) for row in rows))


def test_the_loop_starts_from_the_users_guess_then_asks_with_the_filters_prediction():
    stub = StubLocalizer(replace(KEYPOINT_FIX, trusted=True), "register", 0.2)
    start = FRAME.to_latlon(2.0, 3.0)
    results = list(locate_flight(stub_flight(3), stub, init_latlon=start, progress=False))
    first, second, third = stub.calls
    assert first.en == (pytest.approx(2.0, abs=1e-6), pytest.approx(3.0, abs=1e-6))
    assert (first.sigma_m, first.heading_deg) == (INIT_SIGMA_M, None)
    assert second.en == (pytest.approx(3.0), pytest.approx(4.0)) and second.heading_deg == pytest.approx(90.0)
    assert third.sigma_m < second.sigma_m  # the track tightens as fixes come in
    assert [r.point.status for r in results] == ["lock"] * 3
    assert set(results[0].seconds) == {"detect", "register", "filter"} and results[0].seconds["register"] == 0.2
    assert stage_seconds(results)["register"] == 0.2


def test_each_frame_without_a_fix_taken_in_says_why_in_the_track():
    far = replace(KEYPOINT_FIX, e=103.0)   # 100 m off a track that stands still at (3, 4)
    answers = iter([KEYPOINT_FIX] * 4 + [far, NO_CARS, KEYPOINT_FIX])
    stub = StubLocalizer(KEYPOINT_FIX, "register", 0.1)
    stub.locate = lambda *args, **kwargs: next(answers)
    points = [r.point for r in locate_flight(stub_flight(7), stub, progress=False)]
    assert [p.status for p in points] == ["lock"] * 4 + ["coast", "coast", "lock"]
    assert points[4].reason.startswith("the filter's gate: 100.0 m") and points[5].reason == "2 cars in view"
    assert all(p.reason == "" for p in points[:4] + points[6:])


def test_the_loop_refuses_a_localizer_that_cannot_start_without_a_guess():
    stub = StubLocalizer(KEYPOINT_FIX, "register", 0.2)
    stub.needs_prior = True
    with pytest.raises(InputError, match="--init"):
        locate_flight(stub_flight(2), stub, progress=False)


@pytest.mark.parametrize("mode, kwargs, problem", [
    ("key-region", {}, "--dictionary"),
    ("sift", {}, "--map"),
    ("key-region", {"fallback": "sift", "dictionary": "made below"}, "--map"),
    ("orb", {}, "unknown mode"),
])
def test_build_localizer_names_what_the_mode_is_missing(encoder_state, mode, kwargs, problem):
    if kwargs.get("dictionary"):
        kwargs = {**kwargs, "dictionary": make_dictionary(encoder_state)}
    with pytest.raises(InputError, match=problem):
        build_localizer(mode, CAMERA, **kwargs)


def test_build_localizer_makes_the_localizer_the_mode_names(encoder_state, pipeline_world):
    ref_map = ReferenceMap.open(pipeline_world / "map.tif")
    dictionary = make_dictionary(encoder_state)
    assert isinstance(build_localizer("key-region", CAMERA, dictionary=dictionary), KeyRegionLocalizer)
    fallback = build_localizer("key-region", CAMERA, dictionary=dictionary, ref_map=ref_map, fallback="sift")
    assert isinstance(fallback, FallbackLocalizer) and fallback.frame == dictionary.local_frame()
    assert fallback.fallback.frame == dictionary.local_frame()  # keypoint fixes in the dictionary's frame
    keypoints = build_localizer("sift", CAMERA, ref_map=ref_map)
    assert isinstance(keypoints, KeypointLocalizer) and keypoints.frame == ref_map.frame and not keypoints.needs_prior
    scales = build_localizer("sift", CAMERA, ref_map=ref_map, registrar=RegistrarConfig(gsd_factors=(1.0, 0.8)))
    assert scales.tracker.registrar.config.gsd_factors == (1.0, 0.8)   # kr-locate --gsd-factors 1,0.8


# -- several frames behind one pose ------------------------------------------------------------------

CHAIN_VIEWS = {k: (30.0 * k,) for k in range(6)}  # six cars that look like no other (k = 1 below)
CHAIN_CARS = {k: (-12.0 + 5.0 * k, 4.0 if k % 2 else -4.0) for k in range(6)}
SHIFT_PX = 40  # the second frame: the camera 40 px of ground further east
FIRST = Pose(0.0, 0.0, 60.0, 0.0)
SECOND = Pose(SHIFT_PX * 60.0 / CAMERA.fx, 0.0, 60.0, 0.0)


def ground_texture(seed: int, width: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    noise = rng.uniform(0, 255, (CAMERA.height, width)).astype(np.float32)
    grey = cv2.GaussianBlur(noise, (0, 0), 2.0)
    grey = cv2.normalize(grey, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    return np.dstack([grey] * 3)


def chain_localizer(encoder_state, frames: int) -> KeyRegionLocalizer:
    config = LocateConfig(k=1, prob_threshold=1.0, chain=ChainConfig(frames=frames))
    return KeyRegionLocalizer(make_dictionary(encoder_state, CHAIN_VIEWS, CHAIN_CARS), CAMERA, config)


def locate_seeing(loc: KeyRegionLocalizer, image: np.ndarray, pose: Pose, identities: list[int],
                  times: dict | None = None) -> Fix:
    """One frame in which the camera at `pose` detects these identities' cars, each described
    as its identity's one view."""
    uv = seen(pose, *[CHAIN_CARS[k] for k in identities])
    dets = [Detection((u - 12.0, v - 6.0, u + 12.0, v + 6.0), 0.9) for u, v in uv]
    loc.encoder = SimpleNamespace(prepare=lambda image, bbox, gsd: bbox,
                                  transform=lambda crops: queries(*[30.0 * k for k in identities]))
    return loc.locate(image, dets, logged(pose), times=times)


def test_a_chain_of_frames_gives_a_pose_neither_frame_gives_alone(encoder_state):
    ground = ground_texture(0, CAMERA.width + SHIFT_PX)
    first, second = ground[:, :CAMERA.width], ground[:, SHIFT_PX:SHIFT_PX + CAMERA.width]
    alone = chain_localizer(encoder_state, 1)
    assert not locate_seeing(alone, first, FIRST, [0, 1]).ok  # two cars each: too few
    assert not locate_seeing(alone, second, SECOND, [2, 3]).ok
    chained = chain_localizer(encoder_state, 2)
    assert not locate_seeing(chained, first, FIRST, [0, 1]).ok
    times: dict[str, float] = {}
    fix = locate_seeing(chained, second, SECOND, [2, 3], times)
    assert fix.ok and fix.model == "similarity+chain" and fix.inliers == 4 and not fix.trusted
    assert math.hypot(fix.e - SECOND.e, fix.n - SECOND.n) < 0.2
    assert "chain" in times


def test_a_frame_that_does_not_overlap_the_last_one_starts_a_new_chain(encoder_state):
    chained = chain_localizer(encoder_state, 3)
    locate_seeing(chained, ground_texture(0, CAMERA.width), FIRST, [0, 1])
    fix = locate_seeing(chained, ground_texture(1, CAMERA.width), SECOND, [2, 3])
    assert not fix.ok and fix.reason == "2 cars in view"


def test_a_chain_needs_two_frames_or_more():
    with pytest.raises(InputError, match="chain-frames"):
        ChainConfig(frames=0)


def test_descriptors_of_another_length_than_the_encoder_makes_are_refused(encoder_state):
    damaged = make_dictionary(encoder_state)
    damaged.descriptor_dim = DIM - 1
    with pytest.raises(InputError, match="is not the length of its encoder's descriptors"):
        KeyRegionLocalizer(damaged, CAMERA)
