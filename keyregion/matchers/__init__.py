"""Keypoint engines behind one interface, picked by name (hloc-style plug-in folder)."""

from __future__ import annotations

from ..errors import InputError
from .base import Features, Matcher, Preprocess, radius_nms
from .sift import SiftConfig, SiftMatcher
from .xfeat import XFeatConfig, XFeatMatcher

MATCHERS: dict[str, type[Matcher]] = {"sift": SiftMatcher, "xfeat": XFeatMatcher}


def make_matcher(name: str, **options: object) -> Matcher:
    """The engine registered as `name`, built from flat options (see `Matcher.from_options`)."""
    try:
        cls = MATCHERS[name]
    except KeyError:
        raise InputError(f"unknown matcher {name!r}; choose one of {', '.join(sorted(MATCHERS))}") from None
    return cls.from_options(**options)


__all__ = ["MATCHERS", "Features", "Matcher", "Preprocess", "SiftConfig", "SiftMatcher", "XFeatConfig",
           "XFeatMatcher", "make_matcher", "radius_nms"]
