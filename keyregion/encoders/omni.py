"""The Omni-Modeler: a label-free car encoder on a generic backbone (after Karnes & Yilmaz 2023).

The backbone is a feature extractor from `backbones.py` (`backbone="vgg11"`, the seeded random
VGG-11 by default, or `xfeat`, `aliked`, `disk`: networks trained on real photos). Per tapped
layer, each position's channel vector is a sample. FastICA on samples from the flight's own
crops gives an unmixing matrix (the *letters*); k-means over the letter
vectors gives a codebook (the *words*); a crop's *sentence* is each layer's word
histogram, concatenated. Nothing is trained with labels, and the whole fitted state is
plain numbers, so a dictionary carries its encoder to another machine.

Crops are canonicalised (`crops.prepare_crop`): fixed ground resolution, long axis
horizontal. The 180° ambiguity that leaves is settled by a rule, brighter half to the left
(`half_turn="brighter-left"`); describing each crop together with its half-turn
(`"both"`, exactly invariant) measured as accurate at twice the cost, and ignoring the
ambiguity (`"none"`) far worse.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import numpy as np
import torch
from sklearn.base import BaseEstimator, TransformerMixin
from sklearn.cluster import KMeans
from sklearn.decomposition import FastICA
from sklearn.exceptions import ConvergenceWarning

from ..dictionary import MATRICES, check_encoder_params, encoder_block, encoder_matrix
from ..errors import InputError
from ..formats import ENCODER_FORMAT, ENCODER_VERSION, ENCODER_VERSIONS, ENCODER_VERSIONS_TEXT
from .colour import BINS, centre_histogram
from .crops import DEFAULT_SIZE, FOOTPRINT_M, Crop, prepare_crop
from .backbones import DEFAULT_BACKBONE, Backbone, backbone_class, load_backbone
from .runtime import CALIBRATION_CROPS

ICA_MAX_ITER = 100  # FastICA may stop unconverged here: 50 and 200 iterations re-identified alike
SOFTNESS = 0.1      # soft assignment temperature, as a share of the mean squared distance to the nearest word
# a state without a crop size predates each backbone having its own: every one then cut 128 × 64 at 0.05 m/px
LEGACY_CROP = {"crop_size": list(DEFAULT_SIZE), "target_gsd_m": 0.05}


@dataclass(frozen=True)
class LayerModel:
    """What was fitted for one tapped layer: the letters (unmixing) and the words (codebook), float32 as the
    encoder computes with them and a dictionary stores them."""

    mean: np.ndarray        # C: the samples' mean
    unmixing: np.ndarray    # n_letters × C: FastICA's whitening and unmixing in one matrix
    words: np.ndarray       # n_words × n_letters: k-means centres in letter space
    bandwidth: float        # soft-assignment temperature (SOFTNESS × mean squared distance to the nearest word)

    def to_json(self) -> dict:
        return {**{key: encoder_block(getattr(self, key)) for key in MATRICES}, "bandwidth": float(self.bandwidth)}

    @classmethod
    def from_json(cls, d: dict, where: str = "encoder.layers") -> "LayerModel":
        """Encoder version 2's float32 blocks, or version 1's lists of numbers (rounded to float32)."""
        return cls(*(encoder_matrix(f"{where}.{key}", d[key], ndim) for key, ndim in MATRICES.items()),
                   float(d["bandwidth"]))


class OmniModeler(TransformerMixin, BaseEstimator):
    """Scikit-learn estimator: `fit(crops)` on unannotated crops, `transform` → N×D sentences.

    Crops are `Crop` records (from `prepare`, i.e. `prepare_crop` with this estimator's
    `crop_px`, `crop_gsd_m` and `half_turn`) or plain RGB uint8 arrays of one car each,
    which are canonicalised here. Sentences are float32 and L2-normalised, so a dot product
    is their cosine similarity. Defaults are the best of the re-identification benchmark on
    the simulator (`keyregion/bench/reid.py`); `colour_weight` scales a block of the car body's HSV
    histogram against the unit-norm word histograms of the layers. `crop_size` None is the backbone's
    own (`Backbone.CROP_SIZE`), `target_gsd_m` None whatever puts `crops.FOOTPRINT_M` of ground in it;
    a dictionary stores both as numbers, so a later default never changes what it means.
    """

    def __init__(self, layers: Sequence[str] | None = None, n_letters: int = 32, n_words: int = 256,
                 assignment: str = "soft", crop_size: tuple[int, int] | None = None, target_gsd_m: float | None = None,
                 canonicalize: bool = True, half_turn: str = "brighter-left", colour_weight: float = 2.0,
                 max_samples: int = 10000, max_fit_crops: int = 1000, backbone: str = DEFAULT_BACKBONE,
                 backbone_weights: str | None = None, backbone_seed: int = 0, batch_size: int = 32,
                 random_state: int = 0) -> None:
        self.layers = layers
        self.n_letters = n_letters
        self.n_words = n_words
        self.assignment = assignment
        self.crop_size = crop_size
        self.target_gsd_m = target_gsd_m
        self.canonicalize = canonicalize
        self.half_turn = half_turn
        self.colour_weight = colour_weight
        self.max_samples = max_samples
        self.max_fit_crops = max_fit_crops
        self.backbone = backbone
        self.backbone_weights = backbone_weights
        self.backbone_seed = backbone_seed
        self.batch_size = batch_size
        self.random_state = random_state

    @property
    def tapped(self) -> tuple[str, ...]:
        """The layers tapped: `layers`, or the backbone's default ones."""
        return tuple(self.layers) if self.layers else backbone_class(self.backbone).DEFAULT_LAYERS

    @property
    def crop_px(self) -> tuple[int, int]:
        """The crops' width and height: `crop_size`, or the backbone's default."""
        return tuple(self.crop_size) if self.crop_size else backbone_class(self.backbone).CROP_SIZE

    @property
    def crop_gsd_m(self) -> float:
        """The crops' ground metres per pixel: `target_gsd_m`, or the footprint's width over `crop_px`'s."""
        return self.target_gsd_m or FOOTPRINT_M[0] / self.crop_px[0]

    def _check(self) -> None:
        """The parameters against the dictionary schema's (one rule set for files and code), then the backbone's own."""
        check_encoder_params(self._stored_params(), "OmniModeler")
        kind = backbone_class(self.backbone)
        kind.check_layers(self.tapped)
        kind.check_size(*self.crop_px)

    def _stored_params(self) -> dict:
        """The parameters as a dictionary stores them: lists for tuples, the crop's size and resolution as
        numbers, no weights path (it is this machine's)."""
        params = {**self.get_params(), "crop_size": self.crop_px, "target_gsd_m": self.crop_gsd_m}
        return {k: (list(v) if isinstance(v, (tuple, list)) else v) for k, v in params.items() if k != "backbone_weights"}

    @property
    def network(self) -> Backbone:
        """The feature extractor of `backbone`, loaded on first use (see `backbones.load_backbone`)."""
        if getattr(self, "_network", None) is None:
            self._network = load_backbone(self.backbone, self.backbone_weights, self.backbone_seed)
        return self._network

    def ready(self) -> "OmniModeler":
        """The backbone's runtime for these crops loaded and run once now, not at the first crop: an
        ONNX Runtime session takes ~1 s to build, which a live flight's first frame should not wait for."""
        width, height = self.crop_px
        self.network.tap(np.zeros((1, height, width, 3), np.uint8), self.tapped, getattr(self, "activation_ranges_", None))
        return self

    # -- crops and features -----------------------------------------------------------------

    def prepare(self, image: np.ndarray, bbox_xyxy: tuple[float, float, float, float] | None = None,
                gsd_m: float | None = None) -> Crop:
        """A canonical crop of one box of a frame, as this encoder expects it."""
        return prepare_crop(image, bbox_xyxy, gsd_m, self.crop_gsd_m, self.crop_px, self.canonicalize,
                            brighter_left=self.half_turn == "brighter-left")

    def _images(self, crops: Sequence[Crop | np.ndarray]) -> np.ndarray:
        if len(crops) == 0:
            raise InputError("no crops to encode")
        width, height = self.crop_px
        out = np.empty((len(crops), height, width, 3), np.uint8)
        for i, crop in enumerate(crops):
            image = crop.image if isinstance(crop, Crop) else self.prepare(crop).image
            if image.shape[:2] != out.shape[1:3]:
                raise InputError(f"crop {i} is {image.shape[1]}×{image.shape[0]} px; this encoder takes "
                                 f"{width}×{height} (prepare it with .prepare)")
            out[i] = image
        return out

    def _batches(self, images: np.ndarray, dtype: type = np.float32) -> Iterator[tuple[np.ndarray, dict[str, np.ndarray]]]:
        """Per batch: its images and layer → n×P×C activations (with `half_turn="both"`, P covers both turns);
        float64 for fitting (ICA's whitening), float32 for encoding (the backbone's own precision)."""
        ranges = getattr(self, "activation_ranges_", None)
        for start in range(0, len(images), self.batch_size):
            chunk = images[start:start + self.batch_size]
            # both turns in one backbone call: one ONNX Runtime run a batch, not two (~15 % of encoding)
            views = np.concatenate([chunk, chunk[:, ::-1, ::-1]]) if self.half_turn == "both" else chunk
            taps = self.network.tap(np.ascontiguousarray(views), self.tapped, ranges)
            yield chunk, {name: torch.cat(taps[name].permute(0, 2, 3, 1).flatten(1, 2).split(len(chunk)), dim=1)
                          .numpy().astype(dtype, copy=False) for name in self.tapped}

    # -- fitting ----------------------------------------------------------------------------

    def fit(self, crops: Sequence[Crop | np.ndarray], y=None) -> "OmniModeler":
        """Learn letters and words per layer from unannotated crops (labels are never used).

        At most `max_fit_crops` crops are used, and from them `max_samples` positions per
        layer, drawn evenly over the crops with `random_state`. The backbone's activation ranges
        are measured on them too, for int8 encoding (`runtime.py`); fitting itself is float32.
        """
        self._check()
        self.activation_ranges_ = None
        rng = np.random.default_rng(self.random_state)
        if len(crops) > self.max_fit_crops:
            crops = [crops[i] for i in np.sort(rng.choice(len(crops), self.max_fit_crops, replace=False))]
        images = self._images(crops)
        quota = math.ceil(self.max_samples / len(images))
        samples: dict[str, list[np.ndarray]] = {name: [] for name in self.tapped}
        for _, features in self._batches(images, np.float64):
            for name, f in features.items():
                samples[name] += [row[np.sort(rng.choice(len(row), min(quota, len(row)), replace=False))] for row in f]
        self.layer_models_ = {}
        for name in self.tapped:
            x = np.concatenate(samples[name])
            if len(x) > self.max_samples:
                x = x[np.sort(rng.choice(len(x), self.max_samples, replace=False))]
            self.layer_models_[name] = self._fit_layer(x)
        few = np.linspace(0, len(images) - 1, min(len(images), CALIBRATION_CROPS)).round().astype(int)
        self.activation_ranges_ = self.network.calibrate(images[np.unique(few)], self.tapped)
        return self

    def _fit_layer(self, samples: np.ndarray) -> LayerModel:
        n_letters = min(self.n_letters, samples.shape[1], len(samples) - 1)
        if len(samples) < self.n_words:
            raise InputError(f"{len(samples)} samples cannot make {self.n_words} words: give more crops")
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ConvergenceWarning)
            warnings.filterwarnings("ignore", "There are some small singular values")  # dead ReLUs; not kept
            ica = FastICA(n_components=n_letters, whiten="unit-variance", whiten_solver="eigh", max_iter=ICA_MAX_ITER,
                          tol=1e-3, random_state=self.random_state).fit(samples)
        letters = (samples - ica.mean_) @ ica.components_.T
        km = KMeans(n_clusters=self.n_words, n_init=3, random_state=self.random_state).fit(letters)
        bandwidth = SOFTNESS * float(np.mean(np.min(_sq_dist(letters, km.cluster_centers_), axis=1)))
        # float32, as stored: the flight's own descriptors are exactly what its dictionary's encoder gives
        return LayerModel(ica.mean_.astype(np.float32), ica.components_.astype(np.float32),
                          km.cluster_centers_.astype(np.float32), float(max(bandwidth, 1e-6)))

    # -- encoding ---------------------------------------------------------------------------

    def _histograms(self, name: str, features: np.ndarray) -> np.ndarray:
        model = self._encoding_model(name)
        n, p, _ = features.shape
        # letters·words expanded as one product: |l - w|² = |l|² - 2 l·w + |w|², all in float32
        letters = features.reshape(n * p, -1) @ model.unmixing_t - model.offset
        d2 = (letters * letters).sum(1, keepdims=True) - 2 * letters @ model.words_t + model.words_sq
        if self.assignment == "hard":
            weights = np.zeros_like(d2)
            weights[np.arange(len(d2)), d2.argmin(axis=1)] = 1.0
        else:
            # below e^-80 of the nearest word a weight is nothing in float32; clipped, exp skips its slow underflow
            weights = np.exp(np.maximum((d2.min(axis=1, keepdims=True) - d2) * np.float32(1.0 / model.bandwidth),
                                        np.float32(-80.0)))
            weights /= weights.sum(axis=1, keepdims=True)
        hist = np.sqrt(weights.reshape(n, p, -1).mean(axis=1))  # square root: bursty words count less
        return hist / np.maximum(np.linalg.norm(hist, axis=1, keepdims=True), 1e-12)

    def _encoding_model(self, name: str) -> "_EncodingLayer":
        """A layer's fitted numbers rearranged once for encoding (float32, the mean folded into an offset)."""
        cache = self.__dict__.setdefault("_encoding", {})
        model = self.layer_models_[name]
        if cache.get(name, (None,))[0] is not model:
            cache[name] = (model, _EncodingLayer.of(model))
        return cache[name][1]

    @property
    def output_dim(self) -> int:
        """D, the length of a fitted encoder's sentences: its words over all layers, and the colour bins."""
        colour = int(np.prod(BINS)) if self.colour_weight > 0 else 0
        return sum(len(self.layer_models_[name].words) for name in self.tapped) + colour

    def transform(self, crops: Sequence[Crop | np.ndarray]) -> np.ndarray:
        """N×D float32 sentences, L2-normalised (D = `output_dim`)."""
        if not hasattr(self, "layer_models_"):
            raise InputError("the Omni-Modeler is not fitted: call fit(crops) or from_state(state) first")
        out = []
        for chunk, features in self._batches(self._images(crops)):
            blocks = [self._histograms(name, features[name]) for name in self.tapped]
            if self.colour_weight > 0:
                blocks.append(self.colour_weight * np.stack([centre_histogram(im) for im in chunk]))
            out.append(np.concatenate(blocks, axis=1))
        sentences = np.concatenate(out)
        return (sentences / np.linalg.norm(sentences, axis=1, keepdims=True)).astype(np.float32)

    # -- state ------------------------------------------------------------------------------

    def get_state(self) -> dict:
        """Everything needed to encode elsewhere, as plain JSON numbers, lists and strings."""
        if not hasattr(self, "layer_models_"):
            raise InputError("the Omni-Modeler is not fitted: nothing to save")
        params = {**self._stored_params(), "layers": list(self.tapped)}  # explicit: a later default changes nothing
        net = self.network
        return {"format": ENCODER_FORMAT, "version": ENCODER_VERSION, "params": params,
                "backbone": {"name": net.name, "id": net.backbone_id, "weights_sha256": net.weights_sha256,
                             "config": dict(net.config),
                             "taps": {name: {"channels": net.TAPS[name].channels, "stride": net.TAPS[name].stride}
                                      for name in self.tapped},
                             **({"activation_ranges": self.activation_ranges_} if self.activation_ranges_ else {})},
                "layers": {name: m.to_json() for name, m in self.layer_models_.items()}}

    @classmethod
    def from_state(cls, state: dict, backbone_weights: str | None = None) -> "OmniModeler":
        """Rebuild a fitted encoder on the same backbone; refuses one whose weights differ from the ones it
        was fitted on (a dictionary made before backbones had names is a VGG-11 one)."""
        found = state.get("format") if isinstance(state, dict) else type(state).__name__
        if found != ENCODER_FORMAT:
            raise InputError(f"not an Omni-Modeler state (format {found!r}, expected {ENCODER_FORMAT!r})")
        if state.get("version") not in ENCODER_VERSIONS:
            raise InputError(f"Omni-Modeler state version {state.get('version')} is not {ENCODER_VERSIONS_TEXT}")
        check_encoder_params(state.get("params"))
        expected = state["backbone"]
        params = {"backbone": expected.get("name", DEFAULT_BACKBONE), **LEGACY_CROP, **state["params"]}
        if params["backbone"] != expected.get("name", params["backbone"]):
            raise InputError(f"Omni-Modeler state names backbone {params['backbone']!r} in its params and "
                             f"{expected.get('name')!r} in its backbone record")
        model = cls(**params, backbone_weights=backbone_weights)
        model._check()
        if model.backbone == "vgg11" and backbone_weights is None and expected["id"].startswith("vgg11-random:"):
            # the seeded random VGG-11, not whatever the hub cache holds now
            model._network = load_backbone("vgg11", None, model.backbone_seed, random_vgg=True)
        net = model.network
        if net.weights_sha256 != expected["weights_sha256"]:
            raise InputError(f"this encoder was fitted on backbone {expected['id']} (weights sha256 "
                             f"{expected['weights_sha256'][:12]}); {net.backbone_id} differs: pass "
                             f"the same {net.name} weights file (--backbone-weights)")
        model.layer_models_ = {name: LayerModel.from_json(d, f"encoder.layers.{name}") for name, d in state["layers"].items()}
        model.activation_ranges_ = _checked_ranges(expected.get("activation_ranges"))
        return model


@dataclass(frozen=True)
class _EncodingLayer:
    """One `LayerModel` as `transform` uses it: letters = features @ unmixing_t - offset."""

    unmixing_t: np.ndarray   # C × n_letters
    offset: np.ndarray       # n_letters: mean @ unmixing_t
    words_t: np.ndarray      # n_letters × n_words
    words_sq: np.ndarray     # n_words: |word|²
    bandwidth: float

    @classmethod
    def of(cls, model: LayerModel) -> "_EncodingLayer":
        mean, unmixing, words = (np.asarray(m, np.float64) for m in (model.mean, model.unmixing, model.words))
        return cls(model.unmixing.T.astype(np.float32), (mean @ unmixing.T).astype(np.float32),
                   model.words.T.astype(np.float32), (words ** 2).sum(1).astype(np.float32), model.bandwidth)


def _checked_ranges(ranges) -> dict[str, list[float]] | None:
    """An encoder state's activation ranges: tensor name → [lowest, highest], finite, lowest ≤ 0 ≤ highest."""
    if ranges is None:
        return None
    ok = isinstance(ranges, dict) and all(
        isinstance(k, str) and isinstance(v, list) and len(v) == 2
        and all(isinstance(x, (int, float)) and math.isfinite(x) for x in v) and v[0] <= 0 <= v[1]
        for k, v in ranges.items())
    if not ok:
        raise InputError("the encoder's activation_ranges are damaged (expected tensor name → [lowest, highest]): "
                         "remake the dictionary with kr-map")
    return {k: [float(lo), float(hi)] for k, (lo, hi) in ranges.items()}


def _sq_dist(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.maximum((a * a).sum(1)[:, None] - 2 * a @ b.T + (b * b).sum(1)[None, :], 0.0)
