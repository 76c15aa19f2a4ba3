import math

import numpy as np
import pytest

from keyregion.camera import (
    Intrinsics,
    Pose,
    apply_homography,
    footprint,
    ground_point_below,
    ground_to_image,
    ground_to_image_homography,
    gsd_m,
    image_to_ground,
    image_to_ground_homography,
    optical_axis_ground_point,
    pose_from_ground_homography,
    rotation_enu_from_camera,
)

H = 100.0
INTR = Intrinsics.from_fov(1000, 1000, 90.0)  # fx = 500 / tan(45 deg) = 500 px


def _forward(heading_deg: float) -> np.ndarray:
    a = math.radians(heading_deg)
    return np.array([math.sin(a), math.cos(a)])


def _right(heading_deg: float) -> np.ndarray:
    a = math.radians(heading_deg)
    return np.array([math.cos(a), -math.sin(a)])


def test_from_fov_puts_principal_point_at_image_centre():
    assert INTR.fx == pytest.approx(500.0) and INTR.fy == INTR.fx
    assert (INTR.cx, INTR.cy) == (500.0, 500.0)
    assert INTR.hfov_deg == pytest.approx(90.0)
    np.testing.assert_allclose(INTR.K, [[500, 0, 500], [0, 500, 500], [0, 0, 1]])


def test_rotation_is_proper_orthonormal_for_any_attitude():
    r = rotation_enu_from_camera(Pose(0, 0, H, 37.0, roll_deg=8, pitch_deg=-5, tilt_deg=25))
    np.testing.assert_allclose(r.T @ r, np.eye(3), atol=1e-12)
    assert np.linalg.det(r) == pytest.approx(1.0)


def test_nadir_heading_zero_footprint_is_north_up_square():
    # Each corner ray is (+-1, +-1, 1) in camera units, so it lands +-h = +-100 m away;
    # image up is north and image right is east.
    corners = footprint(INTR, Pose(0, 0, H, 0.0))
    np.testing.assert_allclose(
        corners, [[-100, 100], [100, 100], [100, -100], [-100, -100]], atol=1e-6
    )


def test_nadir_heading_90_footprint_has_image_top_pointing_east():
    # Heading east: image up = forward = east and image right = vehicle right = south, so the
    # top-left corner is forward-left = north-east, top-right forward-right = south-east.
    corners = footprint(INTR, Pose(10.0, -20.0, H, 90.0))
    expected = np.array([[100, 100], [100, -100], [-100, -100], [-100, 100]]) + np.array(
        [10.0, -20.0]
    )
    np.testing.assert_allclose(corners, expected, atol=1e-6)


def test_nadir_gsd_is_height_over_focal_length():
    assert gsd_m(INTR, Pose(0, 0, H, 45.0)) == pytest.approx(H / 500.0)


def test_gsd_matches_finite_difference_jacobian_on_tilted_camera():
    pose = Pose(5, 7, 80.0, 200.0, roll_deg=4, pitch_deg=-3, tilt_deg=30)
    uv = np.array([[300.0, 700.0], [800.0, 450.0]])
    d = 1e-3
    expected = []
    for p in uv:
        du, dv = (
            image_to_ground(INTR, pose, p + s) - image_to_ground(INTR, pose, p - s)
            for s in np.eye(2) * d
        )
        expected.append(math.sqrt(abs(np.linalg.det(np.column_stack([du, dv]) / (2 * d)))))
    np.testing.assert_allclose(gsd_m(INTR, pose, uv), expected, rtol=1e-6)


def test_nadir_optical_axis_hits_the_point_below():
    pose = Pose(3.0, 4.0, H, 123.0)
    np.testing.assert_allclose(optical_axis_ground_point(INTR, pose), ground_point_below(pose))
    np.testing.assert_allclose(ground_point_below(pose), [3.0, 4.0])


@pytest.mark.parametrize("heading", [0.0, 90.0, 215.0])
def test_pitch_up_moves_optical_axis_ground_point_forward(heading):
    # Nose up rotates the body about the right wing: the belly, and the camera fixed to it,
    # swings toward the old forward direction (Ry(pitch) maps down (0,0,1) to (sin, 0, cos)).
    # So a nose-up attitude looks ahead of the vehicle, h*tan(pitch) in front of it.
    got = optical_axis_ground_point(INTR, Pose(0, 0, H, heading, pitch_deg=10.0))
    np.testing.assert_allclose(got, H * math.tan(math.radians(10.0)) * _forward(heading), atol=1e-9)


@pytest.mark.parametrize("heading", [0.0, 90.0, 215.0])
def test_forward_mount_tilt_moves_optical_axis_ground_point_forward(heading):
    got = optical_axis_ground_point(INTR, Pose(0, 0, H, heading, tilt_deg=20.0))
    np.testing.assert_allclose(got, H * math.tan(math.radians(20.0)) * _forward(heading), atol=1e-9)


@pytest.mark.parametrize("heading", [0.0, 90.0, 215.0])
def test_right_wing_down_roll_moves_optical_axis_ground_point_left(heading):
    # Right wing down rotates the body about its forward axis so the lift (up) vector leans
    # right and the belly (down) vector leans LEFT: Rx(roll) maps (0,0,1) to (0, -sin, cos).
    # A belly camera therefore looks h*tan(roll) to the left of the vehicle.
    got = optical_axis_ground_point(INTR, Pose(0, 0, H, heading, roll_deg=15.0))
    np.testing.assert_allclose(got, -H * math.tan(math.radians(15.0)) * _right(heading), atol=1e-9)


def test_pitch_and_mount_tilt_are_equivalent_without_roll():
    pitched = footprint(INTR, Pose(0, 0, H, 60.0, pitch_deg=12.0))
    tilted = footprint(INTR, Pose(0, 0, H, 60.0, tilt_deg=12.0))
    np.testing.assert_allclose(pitched, tilted, atol=1e-9)


def test_image_to_ground_and_ground_to_image_are_inverse():
    pose = Pose(-30, 12, 120.0, 123.0, roll_deg=5, pitch_deg=-3, tilt_deg=30)
    rng = np.random.default_rng(0)
    uv = rng.uniform([0, 300], [1000, 1000], size=(200, 2))  # lower part stays below horizon
    np.testing.assert_allclose(
        ground_to_image(INTR, pose, image_to_ground(INTR, pose, uv)), uv, atol=1e-6
    )
    en = rng.uniform(-100, 100, size=(200, 2)) + image_to_ground(INTR, pose, (500.0, 800.0))
    np.testing.assert_allclose(
        image_to_ground(INTR, pose, ground_to_image(INTR, pose, en)), en, atol=1e-6
    )


def test_homographies_agree_with_ray_casting_and_invert_each_other():
    pose = Pose(4, -9, 90.0, 300.0, roll_deg=-6, pitch_deg=4, tilt_deg=15)
    uv = np.random.default_rng(1).uniform(0, 1000, size=(50, 2))
    en = image_to_ground(INTR, pose, uv)
    h_gi, h_ig = ground_to_image_homography(INTR, pose), image_to_ground_homography(INTR, pose)
    np.testing.assert_allclose(apply_homography(h_ig, uv), en, atol=1e-6)
    np.testing.assert_allclose(apply_homography(h_gi, en), uv, atol=1e-6)
    np.testing.assert_allclose(h_gi @ h_ig, np.eye(3) * (h_gi @ h_ig)[2, 2], atol=1e-9)
    assert h_gi[2, 2] == pytest.approx(1.0) and h_ig[2, 2] == pytest.approx(1.0)


def test_single_point_keeps_its_shape():
    pose = Pose(0, 0, H, 0.0)
    assert image_to_ground(INTR, pose, (0.0, 0.0)).shape == (2,)
    assert apply_homography(np.eye(3), [1.0, 2.0]).shape == (2,)
    assert isinstance(gsd_m(INTR, pose, (10.0, 10.0)), float)


def test_point_above_the_horizon_raises():
    # With a 60 deg forward tilt the top image edge looks 60 + 45 = 105 deg from nadir.
    pose = Pose(0, 0, H, 0.0, tilt_deg=60.0)
    with pytest.raises(ValueError, match="above the horizon"):
        image_to_ground(INTR, pose, [[500.0, 900.0], [500.0, 0.0]])
    with pytest.raises(ValueError, match="above the horizon"):
        footprint(INTR, pose)
    with pytest.raises(ValueError, match="above the horizon"):
        gsd_m(INTR, pose, (500.0, 0.0))


def test_ground_point_behind_the_camera_raises():
    pose = Pose(0, 0, H, 0.0, tilt_deg=60.0)  # looks north; a point far south is behind it
    with pytest.raises(ValueError, match="behind the camera"):
        ground_to_image(INTR, pose, (0.0, -1000.0))


def test_intrinsics_json_round_trip():
    intr = Intrinsics(640, 480, 520.5, 519.0, 321.2, 238.9, dist=(0.1, -0.05, 0.0, 0.001, 0.0))
    assert Intrinsics.from_json(intr.to_json()) == intr
    assert "dist" not in INTR.to_json()
    assert Intrinsics.from_json(INTR.to_json()) == INTR


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"width": 0}, "width"),
        ({"height": 480.5}, "height"),
        ({"fx": 0.0}, "fx"),
        ({"fy": -10.0}, "fy"),
        ({"cx": float("nan")}, "cx"),
        ({"dist": [0.1, 0.2]}, "dist"),
        ({"dist": 0.1}, "dist"),
    ],
)
def test_intrinsics_bad_values_raise(change, message):
    data = {"width": 640, "height": 480, "fx": 500.0, "fy": 500.0, "cx": 320.0, "cy": 240.0}
    with pytest.raises(ValueError, match=message):
        Intrinsics.from_json({**data, **change})


def test_intrinsics_missing_key_is_named():
    with pytest.raises(ValueError, match="fy"):
        Intrinsics.from_json({"width": 640, "height": 480, "fx": 500.0, "cx": 320.0, "cy": 240.0})


def test_pose_below_ground_raises():
    with pytest.raises(ValueError, match="height_m"):
        Pose(0, 0, 0.0, 0.0)


# -- planar pose from a ground -> image homography ------------------------------------------


DECOMPOSED_POSES = [
    Pose(0.0, 0.0, H, 0.0),                                                     # nadir, north up
    Pose(-35.0, 12.5, 80.0, 135.0, roll_deg=6.0, pitch_deg=-4.0),                # rolled and pitched
    Pose(40.0, -25.0, 120.0, 270.0, roll_deg=-2.0, pitch_deg=3.0, tilt_deg=15.0),  # an unlogged mount tilt
]


@pytest.mark.parametrize("pose", DECOMPOSED_POSES, ids=["nadir", "rolled-pitched-135", "tilted-270"])
def test_a_ground_homography_decomposes_into_the_camera_centre_and_rotation(pose):
    seen = optical_axis_ground_point(INTR, pose)  # a ground point the camera sees
    centre, rot = pose_from_ground_homography(INTR, ground_to_image_homography(INTR, pose), seen)
    np.testing.assert_allclose(centre, [pose.e, pose.n, pose.height_m], atol=1e-6)
    np.testing.assert_allclose(rot, rotation_enu_from_camera(pose).T, atol=1e-9)  # camera from ENU


@pytest.mark.parametrize("pose", DECOMPOSED_POSES, ids=["nadir", "rolled-pitched-135", "tilted-270"])
def test_the_decomposition_ignores_the_homographys_sign_and_scale(pose):
    hom = ground_to_image_homography(INTR, pose)
    seen = optical_axis_ground_point(INTR, pose)
    centre, rot = pose_from_ground_homography(INTR, hom, seen)
    flipped_centre, flipped_rot = pose_from_ground_homography(INTR, -3.7 * hom, seen)
    np.testing.assert_allclose(flipped_centre, centre, atol=1e-6)
    np.testing.assert_allclose(flipped_rot, rot, atol=1e-9)
    np.testing.assert_allclose(flipped_centre, [pose.e, pose.n, pose.height_m], atol=1e-6)
