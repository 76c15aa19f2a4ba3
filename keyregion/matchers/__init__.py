"""Matching engines behind one interface, picked by name (hloc-style plug-in folder).

`MATCHERS` hold keypoint engines (SIFT, XFeat, LightGlue), whose map features are indexed once (kr-index);
`PAIR_MATCHERS` hold detector-free ones (LoFTR), which match a frame against a map window.
"""

from __future__ import annotations

from collections.abc import Iterable

from ..errors import InputError
from .base import Engine, Features, Matcher, PairMatcher, Preprocess, radius_nms, turn_image
from .lightglue import LightGlueConfig, LightGlueMatcher
from .loftr import LoFTRConfig, LoFTRMatcher
from .sift import SiftConfig, SiftMatcher
from .xfeat import XFeatConfig, XFeatMatcher

MATCHERS: dict[str, type[Matcher]] = {"sift": SiftMatcher, "xfeat": XFeatMatcher, "lightglue": LightGlueMatcher}
PAIR_MATCHERS: dict[str, type[PairMatcher]] = {"loftr": LoFTRMatcher}
ENGINES: dict[str, type[Engine]] = {**MATCHERS, **PAIR_MATCHERS}


def _engine(name: str) -> type[Engine]:
    try:
        return ENGINES[name]
    except KeyError:
        raise InputError(f"unknown matcher {name!r}; choose one of {', '.join(sorted(ENGINES))}") from None


def make_matcher(name: str, **options: object) -> Engine:
    """The engine registered as `name`, built from flat options (see `Engine.from_options`)."""
    return _engine(name).from_options(**options)


def parse_engine_options(name: str, pairs: Iterable[str]) -> dict[str, object]:
    """`KEY=VALUE` texts as the flat options of the engine `name` (see `Engine.parse_options`)."""
    return _engine(name).parse_options(pairs)


__all__ = ["ENGINES", "MATCHERS", "PAIR_MATCHERS", "Engine", "Features", "LightGlueConfig", "LightGlueMatcher",
           "LoFTRConfig", "LoFTRMatcher", "Matcher", "PairMatcher", "Preprocess", "SiftConfig", "SiftMatcher",
           "XFeatConfig", "XFeatMatcher", "make_matcher", "parse_engine_options", "radius_nms", "turn_image"]
