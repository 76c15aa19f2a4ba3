"""`build_localizer`: a localizer by mode name, assembled from what the user gave."""

from __future__ import annotations

from pathlib import Path

from ..camera import Intrinsics
from ..dictionary import IdentityDictionary
from ..errors import InputError
from ..geo import LocalFrame, ReferenceMap
from ..registration import make_registrar, registrar_engines
from .config import LocateConfig
from .localizers import FallbackLocalizer, KeypointLocalizer, KeyRegionLocalizer, Localizer

KEY_REGION = "key-region"


def localizer_modes() -> tuple[str, ...]:
    """`key-region`, then every keypoint engine a registrar can be made of."""
    return (KEY_REGION, *sorted(registrar_engines()))


def build_localizer(mode: str, camera: Intrinsics, *, dictionary: IdentityDictionary | None = None,
                    ref_map: ReferenceMap | None = None, index: str | Path | None = None,
                    config: LocateConfig = LocateConfig(), fallback: str | None = None,
                    engine_options: dict | None = None, backbone_weights: str | Path | None = None,
                    progress: bool = False) -> Localizer:
    """The localizer for `mode`: key-region against `dictionary` (with a keypoint `fallback`
    engine against `ref_map` where too few cars are in view), or a keypoint engine against
    `ref_map` (its map index saved at or read from `index`). `engine_options` are the engine's
    flat options (e.g. ``{"weights": "loftr_outdoor.ckpt"}``). What is missing for the mode is
    an InputError that names the option."""
    if mode == KEY_REGION:
        if dictionary is None:
            raise InputError("key-region mode needs --dictionary DICT.json (made by kr-map)")
        primary = KeyRegionLocalizer(dictionary, camera, config, None if backbone_weights is None
                                     else str(backbone_weights))
        if fallback is None:
            return primary
        return FallbackLocalizer(primary, _keypoints(fallback, camera, ref_map, index, engine_options, progress,
                                                     primary.frame))
    if mode not in registrar_engines():
        raise InputError(f"unknown mode {mode!r}; choose one of {', '.join(localizer_modes())}")
    return _keypoints(mode, camera, ref_map, index, engine_options, progress)


def _keypoints(engine: str, camera: Intrinsics, ref_map: ReferenceMap | None, index: str | Path | None,
               options: dict | None, progress: bool, frame: LocalFrame | None = None) -> KeypointLocalizer:
    if ref_map is None:
        raise InputError(f"{engine} keypoints match against a reference map: pass --map MAP")
    registrar = make_registrar(engine, ref_map, index=index, options=options, progress=progress)
    return KeypointLocalizer(ref_map, registrar, camera, frame)
