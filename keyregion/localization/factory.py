"""`build_localizer`: a localizer by mode name, assembled from what the user gave."""

from __future__ import annotations

from pathlib import Path

from ..camera import Intrinsics
from ..dictionary import IdentityDictionary
from ..errors import InputError
from ..geo import LocalFrame, ReferenceMap
from ..registration import RegistrarConfig, make_registrar, registrar_engines
from .config import LocateConfig
from .localizers import FallbackLocalizer, KeypointLocalizer, KeyRegionLocalizer, Localizer

KEY_REGION = "key-region"
FUSED = "fused"
FUSED_FALLBACK = "sift"
"""The keypoint engine of `fused` unless another is named: indexed, rotation invariant, and
the fastest on a CPU (docs/BENCHMARKS.md, keypoint modes)."""


def localizer_modes() -> tuple[str, ...]:
    """`key-region`, `fused`, then every keypoint engine a registrar can be made of."""
    return (KEY_REGION, FUSED, *sorted(registrar_engines()))


def default_mode(dictionary: bool, ref_map: bool) -> str:
    """`fused` where a dictionary and a map are both given (every source in one filter), else
    `key-region` (which asks for the dictionary it lacks)."""
    return FUSED if dictionary and ref_map else KEY_REGION


def keypoint_engine(mode: str, fallback: str | None = None) -> str | None:
    """The keypoint engine `mode` runs: its own, the `fallback` named, fused's default one, or None."""
    if mode in (KEY_REGION, FUSED):
        return fallback or (FUSED_FALLBACK if mode == FUSED else None)
    return mode


def build_localizer(mode: str, camera: Intrinsics, *, dictionary: IdentityDictionary | None = None,
                    ref_map: ReferenceMap | None = None, index: str | Path | None = None,
                    config: LocateConfig = LocateConfig(), fallback: str | None = None,
                    engine_options: dict | None = None, backbone_weights: str | Path | None = None,
                    progress: bool = False, registrar: RegistrarConfig | None = None) -> Localizer:
    """The localizer for `mode`: key-region against `dictionary` (with a keypoint `fallback`
    engine against `ref_map` where too few cars are in view; `fused` is that with
    `FUSED_FALLBACK` unless another is named, the loop adding odometry), or a keypoint engine
    against `ref_map` (its map index saved at or read from `index`). `engine_options` are the
    engine's flat options (e.g. ``{"weights": "loftr_outdoor.ckpt"}``), `registrar` its search and
    quality gate (`RegistrarConfig`, default its defaults). What is missing for the
    mode is an InputError that names the option."""
    if mode == FUSED:
        if dictionary is None or ref_map is None:
            raise InputError("fused mode needs --dictionary DICT.json (made by kr-map) and --map MAP")
        fallback = fallback or FUSED_FALLBACK
    if mode in (KEY_REGION, FUSED):
        if dictionary is None:
            raise InputError("key-region mode needs --dictionary DICT.json (made by kr-map)")
        primary = KeyRegionLocalizer(dictionary, camera, config, None if backbone_weights is None
                                     else str(backbone_weights))
        if fallback is None:
            return primary
        return FallbackLocalizer(primary, _keypoints(fallback, camera, ref_map, index, engine_options, progress,
                                                     registrar, primary.frame))
    if mode not in registrar_engines():
        raise InputError(f"unknown mode {mode!r}; choose one of {', '.join(localizer_modes())}")
    return _keypoints(mode, camera, ref_map, index, engine_options, progress, registrar)


def _keypoints(engine: str, camera: Intrinsics, ref_map: ReferenceMap | None, index: str | Path | None,
               options: dict | None, progress: bool, config: RegistrarConfig | None = None,
               frame: LocalFrame | None = None) -> KeypointLocalizer:
    if ref_map is None:
        raise InputError(f"{engine} keypoints match against a reference map: pass --map MAP")
    registrar = make_registrar(engine, ref_map, index=index, options=options, config=config, progress=progress)
    return KeypointLocalizer(ref_map, registrar, camera, frame)
