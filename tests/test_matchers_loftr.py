"""The LoFTR engine: weights from a path or the hub cache (else one clear line), a kornia-layout
checkpoint loaded through the real code, and windowed registration against the map."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from cli.locate import main as locate_main
from keyregion.errors import InputError
from keyregion.matchers import PAIR_MATCHERS, PairMatcher, Preprocess, SiftConfig, SiftMatcher, make_matcher
from keyregion.matchers import loftr as loftr_module
from keyregion.registration import COLD_START_HELP, RegistrarConfig, Tracker, WindowRegistrar, make_registrar
from tests.test_cli_map_locate import one_line, run
from tests.test_registration import MAP_GSD, _corner_error, _map, _texture, _true_homography, _warp

torch = pytest.importorskip("torch")
KF = pytest.importorskip("kornia.feature")


@pytest.fixture
def empty_hub(monkeypatch, tmp_path):
    """A torch hub cache without any checkpoint."""
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "torch"))
    return tmp_path / "torch" / "hub" / "checkpoints" / "loftr_outdoor.ckpt"


@pytest.fixture(scope="module")
def random_checkpoint(tmp_path_factory):
    """A randomly initialised LoFTR saved in kornia's layout (a dict holding `state_dict`)."""
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("loftr") / "loftr_random.ckpt"
    torch.save({"state_dict": KF.LoFTR(pretrained=None).state_dict()}, path)
    return path


def test_loftr_is_a_pair_matcher_on_raw_grey_that_needs_its_heading():
    assert PAIR_MATCHERS["loftr"] is loftr_module.LoFTRMatcher
    assert not loftr_module.LoFTRMatcher.rotation_invariant
    assert loftr_module.LoFTRMatcher.default_preprocess == Preprocess(clahe=False)


def test_missing_weights_name_the_file_and_where_to_put_it(empty_hub, tmp_path):
    with pytest.raises(InputError) as err:
        make_matcher("loftr")
    message = str(err.value)
    assert "\n" not in message and "loftr_outdoor.ckpt" in message and str(empty_hub) in message
    assert "--weights" in message
    with pytest.raises(InputError, match="nowhere.ckpt does not exist"):
        make_matcher("loftr", weights=str(tmp_path / "nowhere.ckpt"))


def test_kr_locate_without_loftr_weights_exits_2_with_that_line(empty_hub, small_world, small_flight, tmp_path):
    code, _, err = run(locate_main, [small_flight, "--mode", "loftr", "--map", small_world / "map.tif",
                                     "-o", tmp_path / "t.csv", "-q"])
    assert code == 2
    assert "loftr_outdoor.ckpt" in one_line(err) and str(empty_hub) in err


def test_kr_locate_loftr_without_a_prior_says_it_needs_init(random_checkpoint, small_world, small_flight, tmp_path):
    code, _, err = run(locate_main, [small_flight, "--mode", "loftr", "--weights", random_checkpoint,
                                     "--map", small_world / "map.tif", "-o", tmp_path / "t.csv", "-q"])
    assert code == 2 and "--init" in one_line(err)


def test_make_registrar_gives_loftr_a_window_registrar_that_needs_a_prior(random_checkpoint, tmp_path):
    ref_map = _map(_texture(192, seed=3))
    registrar = make_registrar("loftr", ref_map, index=tmp_path / "unused.npz",
                               options={"weights": str(random_checkpoint)}, config=RegistrarConfig(track_margin_px=60))
    assert isinstance(registrar, WindowRegistrar) and registrar.needs_prior
    assert registrar.config.track_margin_px == 60 and not (tmp_path / "unused.npz").exists()  # nothing to index
    assert registrar.register(_texture(192, seed=4)[:120, :160]).reason == COLD_START_HELP


def test_a_file_that_is_not_a_loftr_checkpoint_is_refused(tmp_path):
    bad = tmp_path / "bad.ckpt"
    torch.save({"weights": torch.zeros(3)}, bad)  # no state_dict
    with pytest.raises(InputError, match="not a LoFTR checkpoint"):
        make_matcher("loftr", weights=str(bad))


def test_a_kornia_layout_checkpoint_loads_and_matches_an_image_pair(random_checkpoint):
    matcher = make_matcher("loftr", weights=str(random_checkpoint), min_confidence=-1.0)
    # random weights score every match near 1/N: let all mutual nearest cells through to see their shape
    matcher.model.coarse_matching.thr = 0.0
    texture = _texture(192, seed=3)
    kp_a, kp_b, conf = matcher.match_pair(texture[:120, :160], texture[20:140, 16:176])
    assert len(kp_a) > 0
    assert kp_a.shape == kp_b.shape == (len(conf), 2) and kp_a.dtype == kp_b.dtype == np.float32
    assert kp_a.min() >= 0 and np.all(kp_a.max(axis=0) <= (160, 120))
    assert kp_b.min() >= 0 and np.all(kp_b.max(axis=0) <= (160, 120))


class _SiftPairs(PairMatcher):
    """SIFT as a pair matcher, so the window geometry is tested without trained LoFTR weights."""

    name = "sift-pairs"
    config_class = SiftConfig
    rotation_invariant = False  # asks for the turn sweep a LoFTR frame gets

    @property
    def frame_rotations_deg(self) -> tuple[int, ...]:
        return (0, 90, 180, 270)

    def match_pair(self, a, b):
        sift = SiftMatcher(preprocess=Preprocess(clahe=False))
        fa, fb = sift.extract(a), sift.extract(b)
        pairs = sift.match(fa, fb)
        self.window = b
        return fa.keypoints[pairs[:, 0]], fb.keypoints[pairs[:, 1]], np.ones(len(pairs), np.float32)


@pytest.fixture(scope="module")
def texture():
    return _texture(640, seed=5)


def test_a_frame_registers_in_the_window_around_a_position_prior_at_any_quarter_turn(texture):
    hom = _true_homography((330.0, 300.0), angle_deg=185.0, scale=0.9)
    registrar = WindowRegistrar(_map(texture), _SiftPairs(), RegistrarConfig(track_margin_px=60))
    reg = registrar.register(_warp(texture, hom), (345.0, 290.0), frame_gsd_m=0.9 * MAP_GSD)
    assert reg.ok, reg.reason
    assert reg.mode == "track" and _corner_error(reg, hom) < 1.5
    # the window is the map rendered at the frame's scale, frame-sized plus the margin on each side
    assert registrar.matcher.window.shape[:2] == (round(240 + 120 / 0.9), round(320 + 120 / 0.9))


def test_the_next_frame_registers_through_the_previous_homography(texture):
    first = _true_homography((330.0, 300.0), angle_deg=40.0, scale=0.9)
    registrar = WindowRegistrar(_map(texture), _SiftPairs(), RegistrarConfig(track_margin_px=60))
    prior = registrar.register(_warp(texture, first), (330.0, 300.0), frame_gsd_m=0.9 * MAP_GSD)
    assert prior.ok, prior.reason
    moved = _true_homography((360.0, 280.0), angle_deg=47.0, scale=0.88)
    reg = registrar.register(_warp(texture, moved), prior)
    assert reg.ok, reg.reason
    assert _corner_error(reg, moved) < 1.5
    turned = cv2.cvtColor(registrar.matcher.window, cv2.COLOR_RGB2GRAY)
    assert turned.std() > 10  # the window holds map imagery, not the black outside it


def test_a_cold_start_without_any_prior_is_refused_with_what_to_pass(texture):
    reg = WindowRegistrar(_map(texture), _SiftPairs()).register(texture[:240, :320])
    assert not reg.ok and reg.reason == COLD_START_HELP and "--init" in reg.reason


def test_a_tracker_starts_from_a_hint_then_follows_its_own_fixes(texture):
    registrar = WindowRegistrar(_map(texture), _SiftPairs(), RegistrarConfig(track_margin_px=60))
    tracker = Tracker(registrar)
    first = _true_homography((330.0, 300.0), angle_deg=10.0, scale=0.9)
    assert tracker(_warp(texture, first), 0.9 * MAP_GSD).reason == COLD_START_HELP  # no hint, no fix yet
    reg = tracker(_warp(texture, first), 0.9 * MAP_GSD, hint=(320.0, 310.0))
    assert reg.ok and reg.mode == "track" and tracker.prior is reg
    moved = _true_homography((350.0, 290.0), angle_deg=14.0, scale=0.9)
    reg = tracker(_warp(texture, moved), 0.9 * MAP_GSD, hint=(100.0, 100.0))  # its own fix wins over a hint
    assert reg.ok and _corner_error(reg, moved) < 1.5
