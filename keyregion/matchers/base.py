"""The one interface every keypoint engine (SIFT now, learned matchers later) implements.

Registration only ever sees `Features` and index pairs, so an engine can be swapped by name
without touching the map index or the geometry. Image conditioning is part of the engine's
configuration because what helps one engine hurts another: CLAHE helps SIFT on real drone
video but lowers LoFTR's lock rate (VNS report, section 4.4), so each engine declares its own
measured default.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass, fields, replace
from typing import ClassVar

import cv2
import numpy as np
from scipy.spatial import cKDTree

from ..errors import InputError

_ROTATE = {1: cv2.ROTATE_90_CLOCKWISE, 2: cv2.ROTATE_180, 3: cv2.ROTATE_90_COUNTERCLOCKWISE}
_TURN_MARGIN_PX = 8.0


@dataclass(frozen=True)
class Features:
    """Keypoints (N, 2) float32 in image pixels (pixel (0, 0) centred at (0.5, 0.5)),
    descriptors (N, D), optional detector scores (N,), higher is stronger, and the clockwise
    turn in degrees (N,) of the image each feature was described in (`extract_turned`; 0: the
    image as it is). A matcher that reads where keypoints lie to each other (LightGlue) needs
    the turn to see them as their descriptors did."""

    keypoints: np.ndarray
    descriptors: np.ndarray
    scores: np.ndarray | None = None
    turns: np.ndarray | None = None

    def __post_init__(self) -> None:
        kp = np.asarray(self.keypoints, dtype=np.float32).reshape(-1, 2)
        desc = np.asarray(self.descriptors)
        if desc.ndim != 2 or len(desc) != len(kp):
            raise ValueError(f"descriptors must be (N, D) with N = {len(kp)}, got {desc.shape}")
        object.__setattr__(self, "keypoints", kp)
        if self.scores is not None:
            scores = np.asarray(self.scores, dtype=np.float32).reshape(-1)
            if len(scores) != len(kp):
                raise ValueError(f"scores must have {len(kp)} entries, got {len(scores)}")
            object.__setattr__(self, "scores", scores)
        turns = np.zeros(len(kp), np.int16) if self.turns is None else np.asarray(self.turns).astype(np.int16) % 360
        if turns.shape != (len(kp),):
            raise ValueError(f"turns must have {len(kp)} entries, got {turns.shape}")
        object.__setattr__(self, "turns", turns)

    def __len__(self) -> int:
        return len(self.keypoints)

    def subset(self, index: np.ndarray) -> Features:
        """The features at `index` (integer indices or a boolean mask)."""
        scores = None if self.scores is None else self.scores[index]
        return Features(self.keypoints[index], self.descriptors[index], scores, self.turns[index])

    def strongest(self, rows: np.ndarray, n: int) -> np.ndarray:
        """The `n` strongest of the feature indices `rows` (all where there are no more; without
        scores, the first `n`)."""
        if len(rows) <= n:
            return rows
        return rows[:n] if self.scores is None else rows[np.argsort(-self.scores[rows], kind="stable")[:n]]

    @classmethod
    def empty(cls, dim: int, dtype: np.dtype = np.float32) -> Features:
        return cls(np.zeros((0, 2), np.float32), np.zeros((0, dim), dtype), np.zeros(0, np.float32))


@dataclass(frozen=True)
class Preprocess:
    """Conditioning applied to every image before extraction: grey conversion, optional CLAHE."""

    clahe: bool = False
    clahe_clip: float = 2.0
    clahe_tiles: int = 8

    def __call__(self, image: np.ndarray) -> np.ndarray:
        """RGB or grey uint8 in, grey uint8 out."""
        image = np.asarray(image)
        if image.dtype != np.uint8 or image.ndim not in (2, 3):
            raise ValueError(f"expected a uint8 grey or RGB image, got {image.dtype} {image.shape}")
        gray = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY) if image.ndim == 3 else image
        if self.clahe:
            tiles = (self.clahe_tiles, self.clahe_tiles)
            gray = cv2.createCLAHE(clipLimit=self.clahe_clip, tileGridSize=tiles).apply(gray)
        return gray

    def for_network(self, image: np.ndarray) -> np.ndarray:
        """A learned engine's input: the RGB or grey uint8 image as it is (the networks see colour),
        or CLAHE'd grey with `clahe`; a one-channel image comes back 2-D."""
        image = np.asarray(image)
        if image.dtype != np.uint8 or image.ndim not in (2, 3) or (image.ndim == 3 and image.shape[2] not in (1, 3)):
            raise InputError(f"expected a uint8 grey or RGB image, got {image.dtype} {image.shape}")
        if image.ndim == 3 and image.shape[2] == 1:
            image = image[:, :, 0]
        return self(image) if self.clahe else image


def radius_nms(keypoints: np.ndarray, scores: np.ndarray, radius: float) -> np.ndarray:
    """Indices of the keypoints kept by greedy non-maximum suppression within `radius` pixels.

    The strongest keypoint wins its neighbourhood; this sets the density of a reference map
    (the key-region paper's 6115 vs 1224 keypoints came from NMS radii 1 and 25).
    """
    if radius <= 0 or len(keypoints) < 2:
        return np.arange(len(keypoints))
    order = np.argsort(-scores, kind="stable")
    pts = keypoints[order]
    neighbours = cKDTree(pts).query_ball_point(pts, r=radius)
    suppressed = np.zeros(len(pts), bool)
    keep = []
    for i, near in enumerate(neighbours):
        if not suppressed[i]:
            keep.append(i)
            suppressed[near] = True
    return np.sort(order[keep])


def unrotate(uv: np.ndarray, k: int, w: int, h: int) -> np.ndarray:
    """Pixels of the image turned by k quarter turns clockwise back to the (w, h) original, in
    float64, where they are exact: a caller that rescales them (a resized frame) rounds once."""
    x, y = uv[:, 0].astype(np.float64), uv[:, 1].astype(np.float64)
    out = [(x, y), (y, h - x), (w - x, h - y), (w - y, x)][k % 4]
    return np.column_stack(out)


def turn_image(image: np.ndarray, deg: int) -> tuple[np.ndarray, Callable[[np.ndarray], np.ndarray]]:
    """The image turned clockwise by `deg` on a canvas that holds it whole, and a function that
    maps pixels of the turned image back to the original (quarter turns are exact)."""
    h, w = image.shape[:2]
    if deg % 90 == 0:
        k = (deg // 90) % 4
        return (cv2.rotate(image, _ROTATE[k]) if k else image), (lambda uv: unrotate(uv, k, w, h))
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    rot = np.array([[c, -s], [s, c]])
    size = (math.ceil(abs(c) * w + abs(s) * h), math.ceil(abs(s) * w + abs(c) * h))
    centre, new_centre = np.array([w, h]) / 2.0, np.array(size) / 2.0
    # pixel-centred x' = R (x - centre) + new_centre, written for OpenCV's integer pixel centres
    m = np.hstack([rot, (rot @ (0.5 - centre) + new_centre - 0.5)[:, None]])
    turned = cv2.warpAffine(image, m, size, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT_101)
    return turned, lambda uv: ((uv - new_centre) @ rot + centre).astype(np.float32)  # R^T (x' - c') + c


def _typed(text: str, default: object) -> object:
    """`text` as a value of `default`'s type (ValueError where it is not one)."""
    if isinstance(default, bool):
        if text.lower() not in ("true", "false", "1", "0", "yes", "no"):
            raise ValueError(text)
        return text.lower() in ("true", "1", "yes")
    if isinstance(default, tuple):
        kind = type(default[0]) if default else float
        return tuple(kind(part) for part in text.split(",") if part.strip())
    if isinstance(default, (int, float)):
        return type(default)(text)
    return None if default is None and text.lower() == "none" else text


class Engine(ABC):
    """What every matching engine shares: a name, its knobs, its image conditioning and
    whether its descriptions survive a rotation.

    Subclasses set `name` (the registry key), `config_class` (a frozen dataclass of their
    knobs), `default_preprocess` (chosen by measurement for that engine), `rotation_invariant`
    and `scale_invariant`.
    """

    name: ClassVar[str]
    config_class: ClassVar[type]
    default_preprocess: ClassVar[Preprocess] = Preprocess()
    rotation_invariant: ClassVar[bool] = True
    """False: what the engine sees changes with the image's rotation, so a frame of unknown
    heading must be tried at the turns of `frame_rotations_deg` against a north-up map."""
    scale_invariant: ClassVar[bool] = False
    """True: an image described at another resolution still matches (a scale-space detector:
    SIFT), so a tracked frame may be described smaller than the map (`RegistrarConfig.track_max_mpx`)."""

    def __init__(self, config: object | None = None, preprocess: Preprocess | None = None) -> None:
        self.config = self.config_class() if config is None else config
        self.preprocess = self.default_preprocess if preprocess is None else preprocess

    @classmethod
    def from_options(cls, **options: object) -> Engine:
        """Build from flat keyword options: `Preprocess` fields (e.g. ``clahe=False``) and the
        engine's config fields; an unknown key raises InputError naming the valid ones."""
        unknown = sorted(set(options) - cls.options())
        if unknown:
            valid = ", ".join(sorted(cls.options()))
            raise InputError(f"matcher {cls.name!r}: unknown option(s) {', '.join(unknown)}; valid: {valid}")
        pre_keys = {f.name for f in fields(Preprocess)}
        pre = {k: v for k, v in options.items() if k in pre_keys}
        cfg = {k: v for k, v in options.items() if k not in pre_keys}
        return cls(cls.config_class(**cfg), replace(cls.default_preprocess, **pre))

    @classmethod
    def parse_options(cls, pairs: Iterable[str]) -> dict[str, object]:
        """`KEY=VALUE` texts (kr-locate's and kr-index's --engine-option) as `from_options` keywords,
        each value read as its option's default is: a number, true/false, a comma-separated tuple,
        text (``none``: None where the default is None)."""
        defaults = {f.name: f.default for f in (*fields(Preprocess), *fields(cls.config_class))}
        options: dict[str, object] = {}
        for pair in pairs:
            key, sep, text = pair.partition("=")
            key = key.strip()
            if not sep or key not in defaults:
                valid = ", ".join(sorted(defaults))
                raise InputError(f"engine option {pair!r}: give KEY=VALUE with a key of {cls.name}'s: {valid}")
            try:
                options[key] = _typed(text.strip(), defaults[key])
            except ValueError:
                kind = {bool: "true or false", int: "a whole number", float: "a number",
                        tuple: "numbers separated by commas"}.get(type(defaults[key]), "text")
                raise InputError(f"engine option {pair!r}: expected {kind} (its default is {defaults[key]!r})") \
                    from None
        return options

    @classmethod
    def options(cls) -> frozenset[str]:
        """The flat option names `from_options` takes: `Preprocess` and config fields."""
        return frozenset(f.name for f in (*fields(Preprocess), *fields(cls.config_class)))

    @property
    def frame_rotations_deg(self) -> tuple[int, ...]:
        """Clockwise turns a frame of unknown heading is tried at: none for an invariant engine."""
        return (0,)


class PairMatcher(Engine):
    """A detector-free engine (LoFTR): correspondences of two images at once, no features to
    index, so it matches a frame against a map window rendered for it (`WindowRegistrar`)."""

    @abstractmethod
    def match_pair(self, a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(N, 2) float32 pixels in `a`, the (N, 2) pixels they match in `b` and (N,) confidences;
        both images grey or RGB uint8 at compatible ground scales."""


class Matcher(Engine):
    """A keypoint engine: `extract` features of one image, `match` two feature sets.

    `extract` always describes the image as it is; a caller with a frame of unknown heading
    asks `frame_rotations_deg` and describes it with `extract_turned`.
    """

    query_options: ClassVar[frozenset[str]] = frozenset()
    """Config fields that do not change the features of an indexed map (matching, frame caps)."""

    @property
    def track_caps(self) -> tuple[int, int] | None:
        """The most features of a tracked frame and of the map it may see, for an engine whose
        matching cost grows with their product (LightGlue's attention); None: the engine's own caps.
        Tracking knows where the frame is to within a margin, so fewer features suffice there than
        at a cold start."""
        return None

    @abstractmethod
    def extract(self, image: np.ndarray, max_features: int | None = None) -> Features:
        """Features of a grey or RGB uint8 image; `max_features` caps the count (strongest kept)."""

    @abstractmethod
    def match(self, a: Features, b: Features) -> np.ndarray:
        """(M, 2) int index pairs (i into `a`, j into `b`) of putative correspondences."""

    def extract_turned(self, image: np.ndarray, rotations_deg: tuple[int, ...],
                       max_features: int | None = None) -> Features:
        """Features of the image described at each clockwise turn, all in the image's own
        pixels, strongest first; matching then picks the turn that fits the map. Keypoints of
        a non-quarter turn within `_TURN_MARGIN_PX` of the image's edge (the canvas fill) are dropped."""
        turns = tuple(dict.fromkeys(int(r) % 360 for r in rotations_deg))
        if turns == (0,):
            return self.extract(image, max_features)
        h, w = image.shape[:2]
        parts = []
        for deg in turns:
            turned, back = turn_image(image, deg)
            feats = self.extract(turned, max_features)
            uv = back(feats.keypoints)
            inside = np.ones(len(uv), bool)
            if deg % 90:
                e = _TURN_MARGIN_PX
                inside = (uv[:, 0] >= e) & (uv[:, 0] <= w - e) & (uv[:, 1] >= e) & (uv[:, 1] <= h - e)
            parts.append(Features(uv[inside], feats.descriptors[inside],
                                  None if feats.scores is None else feats.scores[inside],
                                  np.full(int(inside.sum()), deg)))
        scores = None if any(p.scores is None for p in parts) else np.concatenate([p.scores for p in parts])
        feats = Features(np.concatenate([p.keypoints for p in parts]), np.concatenate([p.descriptors for p in parts]),
                         scores, np.concatenate([p.turns for p in parts]))
        return feats if scores is None else feats.subset(np.argsort(-scores, kind="stable"))

    def fingerprint(self) -> dict:
        """Everything that changes the features, so an index built otherwise is detected as stale."""
        config = {k: v for k, v in asdict(self.config).items() if k not in self.query_options}
        return {"name": self.name, "config": config, "preprocess": asdict(self.preprocess)}
