"""Keypoint registration on a synthetic textured map and frames warped from it by a known homography."""

from __future__ import annotations

import math
import re
from dataclasses import replace

import cv2
import numpy as np
import pytest
from affine import Affine
from scipy.spatial import cKDTree

from keyregion.camera import Intrinsics, Pose, ground_to_image, image_to_ground
from keyregion.errors import InputError
from keyregion.geo import ReferenceMap
from keyregion.mapindex import IndexConfig, MapIndex
from keyregion.matchers import MATCHERS, Features, SiftMatcher, make_matcher, parse_engine_options, radius_nms
from keyregion.registration import (IndexRegistrar, RegistrarConfig, Registration, Tracker, camera_position,
                                    frame_center, frame_to_map_points, make_registrar, registrar_engines)

MAP_GSD = 0.5
FRAME_W, FRAME_H = 320, 240
INDEX = IndexConfig(tile_px=256, overlap=0.25, bucket_px=64)


def _texture(size: int, seed: int) -> np.ndarray:
    """Multi-scale noise plus random boxes and discs: plenty of SIFT blobs and corners."""
    rng = np.random.default_rng(seed)
    img = np.zeros((size, size), np.float32)
    for sigma, weight in ((1.5, 0.4), (4.0, 0.8), (12.0, 1.0)):
        img += weight * cv2.GaussianBlur(rng.standard_normal((size, size)).astype(np.float32), (0, 0), sigma) * sigma
    img = (img - img.min()) / (img.max() - img.min()) * 180 + 30
    for _ in range(size // 4):
        x, y = (int(c) for c in rng.integers(0, size, 2))
        value = float(rng.integers(0, 256))
        if rng.random() < 0.5:
            cv2.rectangle(img, (x, y), (x + int(rng.integers(4, 30)), y + int(rng.integers(4, 30))), value, -1)
        else:
            cv2.circle(img, (x, y), int(rng.integers(3, 15)), value, -1)
    gray = np.clip(img, 0, 255).astype(np.uint8)
    return np.dstack([gray, np.roll(gray, 3, axis=1), 255 - gray])


def _map(image: np.ndarray) -> ReferenceMap:
    return ReferenceMap.from_array(image, Affine(MAP_GSD, 0, 500000.0, 0, -MAP_GSD, 4430000.0), "EPSG:32617")


def _true_homography(center: tuple[float, float], angle_deg: float, scale: float,
                     perspective: tuple[float, float] = (2e-5, -1e-5)) -> np.ndarray:
    """Frame px -> map px: rotate and scale about the frame centre, a mild perspective, then shift."""
    a = math.radians(angle_deg)
    to_origin = np.array([[1, 0, -FRAME_W / 2], [0, 1, -FRAME_H / 2], [0, 0, 1.0]])
    rot = np.array([[scale * math.cos(a), -scale * math.sin(a), 0], [scale * math.sin(a), scale * math.cos(a), 0],
                    [*perspective, 1.0]])
    shift = np.array([[1, 0, center[0]], [0, 1, center[1]], [0, 0, 1.0]])
    return shift @ rot @ to_origin


def _warp(image: np.ndarray, hom: np.ndarray) -> np.ndarray:
    """frame(x) = map(H x) in keyregion's pixel convention (OpenCV's centres are 0.5 px off)."""
    half = np.array([[1, 0, 0.5], [0, 1, 0.5], [0, 0, 1.0]])
    hom_cv = np.linalg.inv(half) @ hom @ half
    return cv2.warpPerspective(image, hom_cv, (FRAME_W, FRAME_H), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)


CORNERS = np.array([[0.0, 0.0], [FRAME_W, 0.0], [FRAME_W, FRAME_H], [0.0, FRAME_H]])


@pytest.fixture(scope="module")
def world():
    image = _texture(768, seed=7)
    ref_map = _map(image)
    matcher = make_matcher("sift")
    return image, ref_map, matcher, MapIndex.build(ref_map, matcher, INDEX)


@pytest.fixture(scope="module")
def frame(world):
    image = world[0]
    hom = _true_homography((470.0, 300.0), angle_deg=35.0, scale=0.9)
    return _warp(image, hom), hom


def _corner_error(reg, hom_true) -> float:
    return float(np.abs(frame_to_map_points(reg, CORNERS) - cv2.perspectiveTransform(CORNERS[None], hom_true)[0]).max())


def test_known_homography_is_recovered_at_cold_start(world, frame):
    _, _, matcher, index = world
    image, hom = frame
    reg = IndexRegistrar(index, matcher).register(image, frame_gsd_m=0.9 * MAP_GSD)
    assert reg.ok, reg.reason
    assert reg.mode == "cold" and reg.inliers >= 50
    assert _corner_error(reg, hom) < 1.0
    assert reg.scale == pytest.approx(0.9, rel=0.02)
    assert reg.rotation_deg == pytest.approx(35.0, abs=1.0)
    assert np.allclose(frame_center(reg), (470.0, 300.0), atol=0.5)


def test_registration_is_deterministic(world, frame):
    _, _, matcher, index = world
    image, _ = frame
    registrar = IndexRegistrar(index, matcher)
    a, b = (registrar.register(image, frame_gsd_m=0.9 * MAP_GSD) for _ in range(2))
    assert np.array_equal(a.homography, b.homography) and a.inliers == b.inliers


def test_a_frame_coarser_than_the_map_uses_the_coarse_level(world):
    image, ref_map, matcher, _ = world
    index = MapIndex.build(ref_map, matcher, replace(INDEX, levels=2))
    hom = _true_homography((384.0, 384.0), angle_deg=-20.0, scale=1.8)
    reg = IndexRegistrar(index, matcher).register(_warp(image, hom), frame_gsd_m=1.8 * MAP_GSD)
    assert reg.ok and reg.level == 1, reg.reason
    assert _corner_error(reg, hom) < 2.0


@pytest.mark.parametrize("scale_invariant", [True, False])
def test_a_tracked_frame_is_described_within_the_pixel_budget_by_a_scale_invariant_engine(world, frame,
                                                                                           scale_invariant):
    _, _, matcher, index = world
    image, hom = frame
    sizes = []

    class Spy(SiftMatcher):
        def extract(self, img, max_features=None):
            sizes.append(img.shape[0] * img.shape[1])
            return super().extract(img, max_features)

    Spy.scale_invariant = scale_invariant
    registrar = IndexRegistrar(index, Spy(matcher.config), RegistrarConfig(track_max_mpx=0.03))
    cold = registrar.register(image, frame_gsd_m=0.9 * MAP_GSD)
    tracked = registrar.register(image, cold, 0.9 * MAP_GSD)
    assert cold.ok and tracked.ok, (cold.reason, tracked.reason)
    assert sizes[0] == round(FRAME_W * 0.9) * round(FRAME_H * 0.9)  # a cold start at the map's resolution
    assert (sizes[1] <= 0.03e6) == scale_invariant
    assert _corner_error(tracked, hom) < 2.0


def test_a_capped_engine_tracks_with_its_caps_on_the_strongest_map_features_its_last_footprint_sees(world, frame):
    _, _, matcher, index = world
    image, hom = frame
    seen = []

    class Capped(SiftMatcher):
        track_caps = (300, 250)

        def extract(self, img, max_features=None):
            seen.append(("frame", max_features))
            return super().extract(img, max_features)

        def match(self, a, b):
            seen.append(("map", b))
            return super().match(a, b)

    registrar = IndexRegistrar(index, Capped(matcher.config), RegistrarConfig(track_margin_px=20))
    cold = registrar.register(image, frame_gsd_m=0.9 * MAP_GSD)
    seen.clear()
    tracked = registrar.register(image, cold, 0.9 * MAP_GSD)
    assert cold.ok and tracked.ok, (cold.reason, tracked.reason)
    assert _corner_error(tracked, hom) < 2.0
    assert ("frame", 300) in seen
    maps = [b for what, b in seen if what == "map"]
    assert len(maps) == 1 and len(maps[0]) == 250
    # every map feature lies in the footprint grown by the margin; the 35-degree turn leaves the
    # bounding box's corners out, and of those inside the strongest are kept
    m = 20 / cold.scale + 1e-6   # the margin in frame pixels
    quad = frame_to_map_points(cold, np.array([[-m, -m], [FRAME_W + m, -m], [FRAME_W + m, FRAME_H + m], [-m, FRAME_H + m]]))
    path = cv2.convexHull(quad.astype(np.float32))
    assert all(cv2.pointPolygonTest(path, (float(u), float(v)), False) >= 0 for u, v in maps[0].keypoints)
    footprint = frame_to_map_points(cold, CORNERS)
    lo, hi = footprint.min(axis=0) - 20, footprint.max(axis=0) + 20   # the window searched
    in_box = np.all((index.features.keypoints >= lo) & (index.features.keypoints <= hi), axis=1)
    in_quad = np.array([cv2.pointPolygonTest(path, (float(u), float(v)), False) >= 0
                        for u, v in index.features.keypoints]) & in_box & (index.levels == tracked.level)
    assert in_box.sum() > 1.3 * in_quad.sum()
    assert maps[0].scores.min() >= np.sort(index.features.scores[in_quad])[-250] - 1e-6


def test_rotation_sweep_maps_keypoints_back_to_the_frame(world, frame):
    _, _, matcher, index = world
    image, hom = frame
    registrar = IndexRegistrar(index, matcher, RegistrarConfig(rotations_deg=(90, 180, 270)))
    reg = registrar.register(image, None, 0.9 * MAP_GSD)
    assert reg.ok, reg.reason
    assert _corner_error(reg, hom) < 1.0


def test_camera_position_undoes_attitude():
    """The point below a tilted camera comes from the homography, not from the frame centre."""
    ref_map = _map(np.zeros((2000, 2000, 3), np.uint8))
    intr = Intrinsics.from_fov(1280, 720, 70.0)
    pose = Pose(e=12.0, n=-30.0, height_m=90.0, heading_deg=50.0, roll_deg=3.0, pitch_deg=-2.0)
    ground = np.array([[-40.0, -40.0], [40.0, -40.0], [40.0, 40.0], [-40.0, 40.0]]) + [pose.e, pose.n]
    image_pts = ground_to_image(intr, pose, ground)
    map_pts = np.column_stack(ref_map.enu_to_pixel(ground[:, 0], ground[:, 1]))
    hom = cv2.getPerspectiveTransform(image_pts.astype(np.float32), map_pts.astype(np.float32))
    reg = Registration(True, homography=hom, frame_size=(1280, 720))
    fix = camera_position(reg, intr, ref_map)
    below = ref_map.enu_to_pixel(pose.e, pose.n)
    assert np.hypot(fix.u - below[0], fix.v - below[1]) * MAP_GSD < 0.02
    assert fix.height_m == pytest.approx(90.0, abs=0.05)
    assert fix.tilt_deg == pytest.approx(math.degrees(math.acos(math.cos(math.radians(3)) * math.cos(math.radians(2)))),
                                         abs=0.05)
    assert np.hypot(*(frame_center(reg) - below)) * MAP_GSD > 2.0  # the centre is metres off


def _fit_of(ref_map: ReferenceMap, intr: Intrinsics, pose: Pose) -> Registration:
    """The frame -> map registration a camera at `pose` would give, exactly."""
    ground = np.array([[-40.0, -40.0], [40.0, -40.0], [40.0, 40.0], [-40.0, 40.0]]) + [pose.e, pose.n]
    image_pts = ground_to_image(intr, pose, ground)
    map_pts = np.column_stack(ref_map.enu_to_pixel(ground[:, 0], ground[:, 1]))
    hom = cv2.getPerspectiveTransform(image_pts.astype(np.float32), map_pts.astype(np.float32))
    return Registration(True, homography=hom, frame_size=(intr.width, intr.height))


def test_the_imu_places_a_camera_whose_fit_strays_in_tilt_but_not_one_it_disagrees_with():
    """A fit 1.5° too steep (what loose perspective terms do) sees the right ground at the frame
    centre but puts the camera 2.6 m off; the IMU's attitude under that ground point puts it back.
    An IMU 10° from the fit (an unlogged mount tilt) is not used."""
    ref_map = _map(np.zeros((2000, 2000, 3), np.uint8))
    intr = Intrinsics.from_fov(1280, 720, 70.0)
    true = Pose(e=12.0, n=-30.0, height_m=90.0, heading_deg=50.0, roll_deg=0.0, pitch_deg=5.0)
    centre = image_to_ground(intr, true, np.array([[640.0, 360.0]]))[0]
    forward = np.array([math.sin(math.radians(50.0)), math.cos(math.radians(50.0))])
    steep = replace(true, pitch_deg=6.5)   # the same ground point at the frame centre, the camera further back
    e, n = centre - 90.0 * math.tan(math.radians(6.5)) * forward
    reg = _fit_of(ref_map, intr, replace(steep, e=float(e), n=float(n)))
    below = np.array(ref_map.enu_to_pixel(true.e, true.n))
    off_m = lambda fix: float(np.hypot(fix.u - below[0], fix.v - below[1]) * MAP_GSD)
    fit = camera_position(reg, intr, ref_map)
    lean = lambda a, b: 90.0 * (math.tan(math.radians(a)) - math.tan(math.radians(b)))  # metres between two tilts
    assert not fit.by_imu and off_m(fit) == pytest.approx(lean(6.5, 5.0), abs=0.05)
    placed = camera_position(reg, intr, ref_map, imu=(0.0, 5.0), within_deg=3.0)
    assert placed.by_imu and off_m(placed) < 0.05 and placed.tilt_deg == pytest.approx(6.5, abs=0.05)
    near = camera_position(reg, intr, ref_map, imu=(0.0, 4.0), within_deg=3.0)     # 2.5° from the fit's axis
    assert near.by_imu and off_m(near) == pytest.approx(lean(5.0, 4.0), abs=0.05)
    back = camera_position(reg, intr, ref_map, imu=(0.0, -4.0), within_deg=3.0)  # as steep, but 10.5° the other way
    assert not back.by_imu and (back.u, back.v) == (fit.u, fit.v)
    assert camera_position(reg, intr, ref_map, imu=(0.0, 5.0)).by_imu is False   # not asked to


def test_unknown_frame_scale_uses_the_pyramid(world, frame):
    _, _, matcher, index = world
    image, hom = frame
    reg = IndexRegistrar(index, matcher).register(image)
    assert reg.ok, reg.reason
    assert _corner_error(reg, hom) < 1.0


def test_tracking_matches_only_the_window_around_the_prior(world, frame):
    _, _, matcher, index = world
    image, hom = frame
    calls = []

    class Spy(MapIndex):
        def window(self, center_uv, radius_px, level=0):
            result = MapIndex.window(self, center_uv, radius_px, level)
            calls.append((center_uv, radius_px, result))
            return result

    spy = Spy.__new__(Spy)
    spy.__dict__.update(index.__dict__)
    prior = (455.0, 320.0)
    reg = IndexRegistrar(spy, matcher, RegistrarConfig(track_margin_px=60)).register(image, prior, 0.9 * MAP_GSD)
    assert reg.ok and reg.mode == "track", reg.reason
    assert _corner_error(reg, hom) < 1.0
    assert len(calls) == 1
    center, radius, window = calls[0]
    assert center == prior and radius < 768 / 2
    assert reg.map_features == len(window.indices) < len(index) / 2
    assert window.scanned < len(index) / 2  # the buckets read, not the whole map
    uv = index.features.keypoints[window.indices]
    assert np.all(np.abs(uv - prior) <= radius)
    inside = np.all(np.abs(index.features.keypoints - prior) < radius, axis=1)
    assert inside.sum() == len(window.indices)


@pytest.mark.parametrize("kind", ["noise", "blank"])
def test_a_frame_that_is_not_the_map_is_rejected_with_a_reason(world, kind):
    _, _, matcher, index = world
    rng = np.random.default_rng(1)
    image = (rng.integers(0, 256, (FRAME_H, FRAME_W, 3)).astype(np.uint8) if kind == "noise"
             else np.full((FRAME_H, FRAME_W, 3), 128, np.uint8))
    reg = IndexRegistrar(index, matcher).register(image, frame_gsd_m=0.9 * MAP_GSD)
    assert not reg.ok and reg.reason and reg.homography is None
    with pytest.raises(ValueError, match="not registered"):
        frame_center(reg)


def test_similarity_stands_in_when_a_homography_is_not_pinned(world):
    image, _, matcher, index = world
    hom = _true_homography((400.0, 380.0), angle_deg=-60.0, scale=0.9, perspective=(0.0, 0.0))
    config = RegistrarConfig(min_inliers=100_000)  # no homography can pass
    reg = IndexRegistrar(index, matcher, config).register(_warp(image, hom), frame_gsd_m=0.9 * MAP_GSD)
    assert reg.ok and reg.model == "similarity", reg.reason
    assert _corner_error(reg, hom) < 1.0
    strict = replace(config, min_similarity_inliers=0)
    reg = IndexRegistrar(index, matcher, strict).register(_warp(image, hom), frame_gsd_m=0.9 * MAP_GSD)
    assert not reg.ok and "< 100000" in reg.reason


def test_inliers_bunched_in_a_corner_are_not_a_lock(world, frame):
    """Only a 90 px patch of the frame shows the map: a lock on it would be a guess."""
    _, _, matcher, index = world
    image, _ = frame
    patched = np.random.default_rng(2).integers(0, 256, image.shape).astype(np.uint8)
    patched[:90, :90] = image[:90, :90]
    reg = IndexRegistrar(index, matcher).register(patched, frame_gsd_m=0.9 * MAP_GSD)
    assert not reg.ok and "span" in reg.reason and reg.inliers >= 12, reg


def test_a_footprint_that_is_not_a_camera_view_fails_the_sanity_check(world, frame):
    _, _, matcher, index = world
    image, _ = frame
    reg = IndexRegistrar(index, matcher).register(image, frame_gsd_m=0.3 * MAP_GSD)  # claims 3x too fine a GSD
    assert not reg.ok and "scale" in reg.reason


def test_track_follows_a_sequence(world):
    image, _, matcher, index = world
    centers = [(300.0 + 25 * i, 350.0 + 10 * i) for i in range(3)]
    frames = [(_warp(image, _true_homography(c, 10.0 * i, 0.9)), 0.9 * MAP_GSD) for i, c in enumerate(centers)]
    registrar = IndexRegistrar(index, matcher, RegistrarConfig(track_margin_px=40))
    tracker = Tracker(registrar)
    regs = [tracker(frame, gsd) for frame, gsd in frames]
    assert [r.mode for r in regs] == ["cold", "track", "track"]
    for reg, c in zip(regs, centers):
        assert reg.ok and np.allclose(frame_center(reg), c, atol=0.5)
    by_point = registrar.register(frames[1][0], tuple(frame_center(regs[0])), frames[1][1])
    assert by_point.ok and regs[1].map_features < by_point.map_features  # the heading narrows the window


def test_make_registrar_picks_an_indexed_registrar_by_engine_name(world, frame, tmp_path):
    image, ref_map, matcher, index = world
    assert {"sift", "xfeat", "loftr"} <= set(registrar_engines()) and "loftr" not in registrar_engines(indexed_only=True)
    path = tmp_path / "index.npz"
    built = make_registrar("sift", ref_map, index=path)  # built and saved there
    assert isinstance(built, IndexRegistrar) and not built.needs_prior and path.is_file()
    reopened = make_registrar("sift", ref_map, index=path, config=RegistrarConfig(track_margin_px=60))
    assert len(reopened.index) == len(built.index) and reopened.config.track_margin_px == 60
    given = make_registrar("sift", ref_map, index=index)
    assert given.index is index
    reg = given.register(frame[0], frame_gsd_m=0.9 * MAP_GSD)
    expected = IndexRegistrar(index, matcher).register(frame[0], frame_gsd_m=0.9 * MAP_GSD)
    assert reg.ok and np.array_equal(reg.homography, expected.homography) and reg.inliers == expected.inliers
    with pytest.raises(InputError, match="unknown engine"):
        make_registrar("orb", ref_map)
    with pytest.raises(InputError, match="built with sift"):
        make_registrar("xfeat", ref_map, index=index)
    with pytest.raises(InputError, match="another map"):
        make_registrar("sift", _map(image[:700]), index=index)


def test_index_round_trip_and_stale_index_is_refused(world, tmp_path):
    image, ref_map, matcher, index = world
    path = index.save(tmp_path / "map.npz")
    loaded = MapIndex.load(path, ref_map, matcher)
    assert len(loaded) == len(index) and loaded.meta == index.meta
    assert np.array_equal(loaded.features.keypoints, index.features.keypoints)
    assert np.array_equal(loaded.features.descriptors, index.features.descriptors)
    assert np.array_equal(loaded.window((400, 400), 100).indices, index.window((400, 400), 100).indices)
    other_size = _map(image[:700])
    with pytest.raises(InputError, match="another map"):
        MapIndex.load(path, other_size)
    other_day = _map(np.ascontiguousarray(image[:, ::-1]))  # same georeference, other imagery
    with pytest.raises(InputError, match="imagery differs"):
        MapIndex.load(path, other_day)
    with pytest.raises(InputError, match="matcher settings"):
        MapIndex.load(path, ref_map, make_matcher("sift", clahe=not matcher.preprocess.clahe))
    (tmp_path / "junk.npz").write_bytes(b"not an npz")
    with pytest.raises(InputError, match="not a keyregion map index"):
        MapIndex.load(tmp_path / "junk.npz")


def test_index_tiles_keep_each_keypoint_once(world):
    """Overlapping tiles own disjoint cores, so tiling finds what one whole-map pass finds
    (without CLAHE, whose local statistics depend on the tile)."""
    ref_map = _map(np.ascontiguousarray(world[0][:448, :448]))
    matcher = make_matcher("sift", clahe=False)
    index = MapIndex.build(ref_map, matcher, IndexConfig(tile_px=160, bucket_px=64))
    whole = MapIndex.build(ref_map, matcher, IndexConfig(tile_px=512))
    assert len(index) == pytest.approx(len(whole), rel=0.1)  # without ownership: ~1.8x
    dist, _ = cKDTree(whole.features.keypoints).query(index.features.keypoints)
    assert np.mean(dist < 0.5) > 0.9
    sparse = MapIndex.build(ref_map, matcher, IndexConfig(tile_px=160, bucket_px=64, nms_radius_px=12.0))
    assert len(sparse) < 0.8 * len(index)


def test_matcher_registry_and_options():
    assert MATCHERS["sift"] is SiftMatcher
    sift = make_matcher("sift", clahe=False, nfeatures=500, ratio=0.8)
    assert sift.preprocess.clahe is False and sift.config.nfeatures == 500 and sift.config.ratio == 0.8
    with pytest.raises(InputError, match="unknown matcher"):
        make_matcher("orb")
    with pytest.raises(InputError, match="unknown option"):
        make_matcher("sift", ratio_test=0.8)
    with pytest.raises(InputError, match="RANSAC"):
        RegistrarConfig(ransac="lmeds")


def test_engine_options_from_the_command_line_take_their_defaults_types():
    options = parse_engine_options("lightglue", ["features=xfeat", "resize=0.75", "top_k=512", "clahe=true",
                                                 "rotations_deg=0,180", "weights=none"])
    assert options == {"features": "xfeat", "resize": 0.75, "top_k": 512, "clahe": True, "rotations_deg": (0, 180),
                       "weights": None}
    assert make_matcher("lightglue", **options).config.rotations_deg == (0, 180)
    for pair, message in [("resize", "give KEY=VALUE"), ("size=1", "a key of lightglue's: clahe"),
                          ("top_k=0.5", "expected a whole number (its default is 1024)"),
                          ("clahe=maybe", "expected true or false"), ("resize=x", "expected a number")]:
        with pytest.raises(InputError, match=re.escape(message)):
            parse_engine_options("lightglue", [pair])


def test_sift_features_follow_the_pixel_convention():
    """A bright disc centred at (60.5, 40.5) in keyregion pixels is detected there."""
    image = np.zeros((81, 121), np.uint8)
    cv2.circle(image, (60, 40), 6, 255, -1)
    feats = make_matcher("sift", clahe=False).extract(image)
    assert isinstance(feats, Features) and feats.descriptors.shape[1] == 128
    best = feats.keypoints[np.argmax(feats.scores)]
    assert np.allclose(best, (60.5, 40.5), atol=0.3)


def test_radius_nms_keeps_the_strongest_point_per_neighbourhood():
    pts = np.array([[0, 0], [1, 0], [10, 0], [10.5, 0.5]], np.float32)
    keep = radius_nms(pts, np.array([1.0, 2.0, 0.5, 0.1], np.float32), radius=3.0)
    assert keep.tolist() == [1, 2]
