"""The per-frame quality gate and re-acquisition of keypoint registration, on a synthetic textured
map (tests/test_registration.py's) and frames warped from it by known homographies."""

from __future__ import annotations

import math
from dataclasses import replace

import cv2
import numpy as np
import pytest

from keyregion.camera import Intrinsics, Pose, ground_to_image
from keyregion.errors import InputError
from keyregion.fitting import Expected, Registration, gate_problem
from keyregion.flight import TelemetryRow
from keyregion.localization.localizers import KeypointLocalizer
from keyregion.mapindex import MapIndex
from keyregion.matchers import make_matcher
from keyregion.registration import CameraFix, IndexRegistrar, RegistrarConfig, Tracker, frame_center, pose_problem
from tests.test_registration import FRAME_H, FRAME_W, INDEX, MAP_GSD, _map, _texture, _true_homography, _warp

GATE = RegistrarConfig()


def _stats(hom: np.ndarray, **fields) -> Registration:
    """A counted fit as the fitter hands it to the gate (what a good lock looks like, unless overridden)."""
    return Registration(False, **{"inliers": 80, "matches": 200, "reprojection_rmse_px": 0.8, "scale": 0.9,
                                  "rotation_deg": 35.0, "mode": "track", "frame_size": (FRAME_W, FRAME_H),
                                  "coverage": 0.5, **fields})


GOOD = _true_homography((400.0, 400.0), angle_deg=35.0, scale=0.9)


def test_the_gate_passes_a_camera_view_that_agrees_with_the_compass():
    assert gate_problem(GOOD, _stats(GOOD), Expected(0.9, rotation_deg=40.0), GATE) == ""


@pytest.mark.parametrize("hom, fields, expected, words", [
    (GOOD, {"inliers": 12, "matches": 4000}, Expected(0.9), "matches agree"),
    (GOOD, {"reprojection_rmse_px": 2.9}, Expected(0.9), "RMS"),
    (GOOD @ np.diag([3.0, 0.3, 1.0]), {}, Expected(0.9), "ill-conditioned"),      # squashed: no camera view
    (GOOD @ np.diag([1.0, 1e-9, 1.0]), {}, Expected(0.9), "ill-conditioned"),     # rank-deficient
    (GOOD @ np.diag([-1.0, 1.0, 1.0]), {}, Expected(0.9), "mirrored"),
    (GOOD, {}, Expected(0.3), "scale"),                                          # the barometer says 3x finer
    (GOOD, {}, Expected(0.9, rotation_deg=125.0), "compass"),                      # turned 90 deg from the compass
], ids=["inlier-ratio", "rmse", "anisotropic", "degenerate", "mirrored", "barometer", "heading"])
def test_a_degenerate_or_inconsistent_registration_is_refused_with_one_reason(hom, fields, expected, words):
    reason = gate_problem(hom, _stats(hom, **fields), expected, GATE)
    assert words in reason and ";" not in reason


def _tilted_view(pitch_deg: float) -> tuple[np.ndarray, Registration]:
    """Frame px -> map px of a 320x240 camera 100 m up, pitched `pitch_deg` from nadir, over a 0.5 m/px map."""
    intr = Intrinsics.from_fov(FRAME_W, FRAME_H, 60.0)
    pose = Pose(e=0.0, n=0.0, height_m=100.0, heading_deg=30.0, roll_deg=0.0, pitch_deg=pitch_deg)
    ground = np.array([[-40.0, -40.0], [40.0, -40.0], [40.0, 40.0], [-40.0, 40.0]])
    image_pts = ground_to_image(intr, pose, ground)
    map_pts = np.column_stack([ground[:, 0], -ground[:, 1]]) / MAP_GSD + 1000.0
    hom = cv2.getPerspectiveTransform(image_pts.astype(np.float32), map_pts.astype(np.float32))
    scale = 100.0 / intr.fx / MAP_GSD
    return hom, _stats(hom, scale=scale)


@pytest.mark.parametrize("pitch_deg, passes", [(5.0, True), (15.0, True), (35.0, False)])
def test_a_homography_that_implies_a_steeply_tilted_camera_is_refused(pitch_deg, passes):
    """What an unpinned perspective fit looks like: a camera far from nadir (x1.1 is 25 deg)."""
    hom, stats = _tilted_view(pitch_deg)
    reason = gate_problem(hom, stats, Expected(stats.scale), replace(GATE, max_corner_deviation_deg=90.0,
                                                                     max_aspect_change=10.0, scale_tolerance=10.0))
    assert (reason == "") == passes and (passes or "ill-conditioned" in reason), reason


@pytest.fixture(scope="module")
def twin_world():
    """A map holding its left half again on the right, turned a half turn: a frame of either half
    matches both places, one of them the wrong one."""
    half = _texture(384, seed=11)[:, :384]
    image = np.ascontiguousarray(np.hstack([half, half[::-1, ::-1]]))
    ref_map = _map(image)
    matcher = make_matcher("sift")
    return image, ref_map, matcher, MapIndex.build(ref_map, matcher, INDEX)


def test_a_frame_matched_against_the_wrong_copy_of_its_scene_is_refused_by_the_compass(twin_world):
    image, _, matcher, index = twin_world
    truth = (192.0, 192.0)  # the left copy, turned 20 deg
    frame = _warp(image, _true_homography(truth, angle_deg=20.0, scale=0.9))
    wrong_copy = (768.0 - truth[0], 384.0 - truth[1])
    registrar = IndexRegistrar(index, matcher, RegistrarConfig(track_margin_px=30))
    unchecked = registrar.register(frame, wrong_copy, 0.9 * MAP_GSD)
    assert unchecked.ok and np.allclose(frame_center(unchecked), wrong_copy, atol=1.0)  # a wrong lock without a compass
    refused = registrar.register(frame, wrong_copy, 0.9 * MAP_GSD, heading_deg=20.0)
    assert not refused.ok and "compass" in refused.reason and refused.homography is None
    assert refused.compass_off_deg == pytest.approx(180.0, abs=2.0)  # refused by the compass alone, half a turn off
    assert math.isnan(unchecked.compass_off_deg)                        # no compass, nothing to be off
    cold = registrar.register(frame, None, 0.9 * MAP_GSD, heading_deg=20.0)  # the whole map: the right copy wins
    assert cold.ok and np.allclose(frame_center(cold), truth, atol=1.0), cold.reason
    assert cold.compass_off_deg < 2.0


class _Spy:
    """A registrar that records how each search was made: (prior kind, margin, ok)."""

    def __init__(self, inner: IndexRegistrar) -> None:
        self.inner, self.config, self.needs_prior, self.calls = inner, inner.config, inner.needs_prior, []

    def register(self, frame, prior=None, frame_gsd_m=None, *, heading_deg=None, margin_px=None):
        reg = self.inner.register(frame, prior, frame_gsd_m, heading_deg=heading_deg, margin_px=margin_px)
        kind = "cold" if prior is None else "near"
        self.calls.append((kind, margin_px, reg.ok))
        return reg


@pytest.fixture(scope="module")
def world():
    image = _texture(768, seed=7)
    matcher = make_matcher("sift")
    return image, matcher, MapIndex.build(_map(image), matcher, INDEX)


class _Windows:
    """A map index that records the radius of every window a registrar asks it for."""

    def __init__(self, inner: MapIndex) -> None:
        self.inner, self.radii = inner, []

    def window(self, center, radius, level):
        self.radii.append(round(radius, 3))
        return self.inner.window(center, radius, level)

    def __getattr__(self, name):
        return getattr(self.inner, name)


@pytest.mark.parametrize("fine", [1.4, None], ids=["finer-sectors", "off"])
def test_a_cold_start_no_sector_fixed_is_searched_again_in_finer_sectors_and_one_that_locked_is_not(world, fine):
    image, matcher, index = world
    footprint = 0.9 * MAP_GSD / index.gsd_m * math.hypot(FRAME_W, FRAME_H) / 2   # map px, at the barometer's scale
    sectors = {round(2.0 * footprint, 3)}
    windows = _Windows(index)
    registrar = IndexRegistrar(windows, matcher, RegistrarConfig(fine_sector_factor=fine))
    locked = registrar.register(_warp(image, _true_homography((400.0, 380.0), 0.0, 0.9)), None, 0.9 * MAP_GSD)
    assert locked.ok and set(windows.radii) - sectors == {round(footprint + GATE.track_margin_px, 3)}  # its re-match
    windows.radii.clear()
    lost = registrar.register(np.full((FRAME_H, FRAME_W, 3), 128, np.uint8), None, 0.9 * MAP_GSD)
    assert not lost.ok and set(windows.radii) == sectors | ({round(fine * footprint, 3)} if fine else set())
    assert windows.radii.count(round(2.0 * footprint, 3)) < len(windows.radii) / 2 or fine is None  # more, smaller
    windows.radii.clear()   # a fit the compass refused would be found again: not searched for twice
    turned = registrar.register(_warp(image, _true_homography((400.0, 380.0), 0.0, 0.9)), None, 0.9 * MAP_GSD,
                                heading_deg=90.0)
    assert "compass" in turned.reason and set(windows.radii) == sectors
    windows.radii.clear()   # without a ground resolution the pyramid's scales are the many hypotheses: once
    assert not registrar.register(np.full((FRAME_H, FRAME_W, 3), 128, np.uint8), None, None).ok
    assert set(windows.radii) == {round(2.0 * s * math.hypot(FRAME_W, FRAME_H) / 2, 3) for s in GATE.scale_pyramid}
    with pytest.raises(InputError, match="fine_sector_factor"):
        RegistrarConfig(fine_sector_factor=1.0)


def _lost_track(world, config: RegistrarConfig, jump_to: tuple[float, float]) -> tuple[Registration, list]:
    """Lock on one frame, then register one that jumped to `jump_to`: the second registration and the searches."""
    image, matcher, index = world
    spy = _Spy(IndexRegistrar(index, matcher, config))
    tracker = Tracker(spy)
    first = tracker(_warp(image, _true_homography((200.0, 380.0), 0.0, 0.9)), 0.9 * MAP_GSD)
    assert first.ok, first.reason
    spy.calls.clear()
    reg = tracker(_warp(image, _true_homography(jump_to, 0.0, 0.9)), 0.9 * MAP_GSD)
    assert reg.ok and np.allclose(frame_center(reg), jump_to, atol=1.0), reg.reason
    assert tracker.prior is reg
    return reg, spy.calls


def test_a_lost_track_is_reacquired_in_a_widened_window_before_any_cold_start(world):
    config = RegistrarConfig(track_margin_px=20, reacquire_factors=(2.0, 16.0))
    reg, calls = _lost_track(world, config, jump_to=(600.0, 380.0))  # 400 px on: outside the first two windows
    assert calls == [("near", None, False), ("near", 40.0, False), ("near", 320.0, True)]
    assert reg.mode == "track"


def test_a_track_lost_beyond_every_widened_window_is_reacquired_by_a_cold_start(world):
    config = RegistrarConfig(track_margin_px=20, reacquire_factors=(2.0,))
    reg, calls = _lost_track(world, config, jump_to=(600.0, 380.0))
    assert calls == [("near", None, False), ("near", 40.0, False), ("cold", None, True)]
    assert reg.mode == "cold"


def test_a_failed_registration_never_becomes_the_next_prior(world):
    image, matcher, index = world
    tracker = Tracker(IndexRegistrar(index, matcher))
    first = tracker(_warp(image, _true_homography((400.0, 380.0), 0.0, 0.9)), 0.9 * MAP_GSD)
    blank = np.full((FRAME_H, FRAME_W, 3), 128, np.uint8)
    assert first.ok and not tracker(blank, 0.9 * MAP_GSD).ok and tracker.prior is first


class _Turning:
    """A registrar that registers every frame 5° off the compass and records each prior's rotation."""

    needs_prior = False

    def __init__(self) -> None:
        self.config, self.rotations = RegistrarConfig(), []

    def register(self, frame, prior=None, frame_gsd_m=None, *, heading_deg=None, margin_px=None):
        self.rotations.append(prior.rotation_deg if isinstance(prior, Registration) else None)
        return Registration(True, homography=np.eye(3), rotation_deg=(heading_deg + 5.0) % 360.0, frame_size=(64, 48))


def test_a_tracked_frame_is_searched_at_the_last_rotation_turned_as_the_compass_turned():
    spy = _Turning()
    tracker = Tracker(spy)
    for heading in (100.0, 103.0, 160.0, 250.0):
        tracker(np.zeros((48, 64, 3), np.uint8), 1.0, None, heading)
    # 3°: the compass's noise, the last rotation kept; 57° and 90°: turns, the last rotation turned by them
    assert spy.rotations == [None, 105.0, pytest.approx(165.0), pytest.approx(255.0)]


def test_a_cold_start_tries_nearby_scales_and_keeps_the_one_with_most_inliers(world):
    """The frame is at 1.2 map px per px; the barometer says 15 % more. Its scale x0.8 is nearer the truth
    and matches more; the footprint is still gated against the barometer's scale."""
    image, matcher, index = world
    frame = _warp(image, _true_homography((400.0, 380.0), 15.0, 1.2))
    one = IndexRegistrar(index, matcher).register(frame, None, 1.38 * MAP_GSD)
    several = IndexRegistrar(index, matcher, RegistrarConfig(gsd_factors=(1.0, 0.8, 1.25))).register(
        frame, None, 1.38 * MAP_GSD)
    assert one.ok and several.ok and several.scale == pytest.approx(1.2, rel=0.02), several.reason
    assert several.inliers > one.inliers
    with pytest.raises(InputError, match="gsd_factors"):
        RegistrarConfig(gsd_factors=(1.0, 0.0))


def test_the_keypoint_localizer_gives_no_fix_when_the_compass_disagrees(world):
    image, matcher, index = world
    ref_map = _map(image)
    height = 100.0
    fx = height / (0.9 * MAP_GSD)
    camera = Intrinsics(FRAME_W, FRAME_H, fx, fx, FRAME_W / 2, FRAME_H / 2)
    frame = _warp(image, _true_homography((400.0, 380.0), 30.0, 0.9, perspective=(0.0, 0.0)))
    row = TelemetryRow(0, 0.0, alt_m=height, heading_deg=30.0)
    fix = KeypointLocalizer(ref_map, IndexRegistrar(index, matcher), camera).locate(frame, [], row)
    assert fix.ok and fix.heading_deg == pytest.approx(30.0, abs=1.0)
    refused = KeypointLocalizer(ref_map, IndexRegistrar(index, matcher), camera).locate(
        frame, [], replace(row, heading_deg=120.0))
    assert not refused.ok and "compass" in refused.reason and math.isnan(refused.e)


def test_a_fix_refused_for_the_imus_tilt_does_not_become_the_trackers_prior(world):
    image, matcher, index = world
    height = 100.0
    fx = height / (0.9 * MAP_GSD)
    camera = Intrinsics(FRAME_W, FRAME_H, fx, fx, FRAME_W / 2, FRAME_H / 2)
    frame = _warp(image, _true_homography((400.0, 380.0), 30.0, 0.9, perspective=(0.0, 0.0)))
    localizer = KeypointLocalizer(_map(image), IndexRegistrar(index, matcher), camera)
    refused = localizer.locate(frame, [], TelemetryRow(0, 0.0, alt_m=height, heading_deg=30.0, pitch_deg=40.0))
    assert not refused.ok and "off nadir" in refused.reason and localizer.tracker.prior is None


@pytest.mark.parametrize("tilt_deg, pitch_deg, passes", [(3.0, None, True), (24.0, None, False), (24.0, 20.0, True)])
def test_a_fit_that_puts_the_camera_far_from_the_imus_attitude_is_refused(tilt_deg, pitch_deg, passes):
    reason = pose_problem(CameraFix(0.0, 0.0, 90.0, tilt_deg), GATE, roll_deg=0.0, pitch_deg=pitch_deg)
    assert (reason == "") == passes and (passes or "off nadir" in reason)
