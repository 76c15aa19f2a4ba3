"""Text from files keyregion did not write: parsed without blowing the stack, printed without
letting it drive the terminal.

A dictionary or flight handed over by another drone or team is untrusted: a JSON nested a
hundred thousand deep must be one bad-input line, not a RecursionError, and a flight name
carrying escape sequences must not retitle or clear the terminal it is printed on.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import types
import typing
import unicodedata
from numbers import Integral, Real
from typing import Any

MAX_JSON_DEPTH = 64   # keyregion's own files nest at most ~6 deep
_CONTAINERS = {dict, list}
_UNPRINTABLE = {"Cc", "Cf", "Cs", "Co", "Cn", "Zl", "Zp"}   # controls, format (bidi), surrogates, unassigned, breaks


class JSONTooDeep(ValueError):
    """A JSON document nested deeper than any keyregion file is."""


def loads_json(text: str | bytes, **kwargs: Any) -> Any:
    """`json.loads`, refusing nesting deeper than MAX_JSON_DEPTH (a ValueError, like a syntax
    error), so that code walking the document recursively afterwards is safe too."""
    try:
        doc = json.loads(text, **kwargs)
    except RecursionError:
        raise JSONTooDeep(f"nested deeper than {MAX_JSON_DEPTH} levels") from None
    _check_depth(doc)
    return doc


def _check_depth(doc: Any) -> None:
    """Level by level, without recursion; `map(type, ...)` keeps lists of numbers (descriptors) cheap."""
    level, depth = ([doc] if type(doc) in _CONTAINERS else []), 1
    while level:
        if depth > MAX_JSON_DEPTH:
            raise JSONTooDeep(f"nested deeper than {MAX_JSON_DEPTH} levels")
        deeper = []
        for value in level:
            children = value.values() if type(value) is dict else value
            if _CONTAINERS.intersection(map(type, children)):
                deeper.extend(c for c in children if type(c) in _CONTAINERS)
        level, depth = deeper, depth + 1


def typed(hint: Any, value: Any, where: str) -> Any:
    """A parsed JSON value as the type `hint` says, checked all the way down: a dataclass (from
    an object; keys it has no field for are ignored), `tuple[X, ...]` or `tuple[X, Y]` (from a
    list or tuple), `X | None`, a finite float, an int, a str, a bool or a dict (taken as it is). A
    ValueError names `where` the value is not, so that a hand-edited file fails when it is
    read, not as a TypeError deep in the work."""
    if hint in _SCALARS:
        return _scalar(hint, value, where)
    if dataclasses.is_dataclass(hint):
        if not isinstance(value, dict):
            raise ValueError(f"{where}: expected an object, got {_kind(value)}")
        kwargs = {}
        for name, field_hint, required in _fields(hint):
            if name in value:
                kwargs[name] = typed(field_hint, value[name], f"{where}.{name}")
            elif required:
                raise ValueError(f"{where}: missing {name!r}")
        return hint(**kwargs)
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        return typed(next(a for a in args if a is not type(None)), value, where)
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ValueError(f"{where}: expected a list, got {_kind(value)}")
        if len(args) == 2 and args[1] is Ellipsis:
            args = (args[0],) * len(value)
        elif len(value) != len(args):
            raise ValueError(f"{where}: expected {len(args)} values, got {len(value)}")
        return tuple(typed(a, v, f"{where}[{i}]") for i, (a, v) in enumerate(zip(args, value)))
    raise TypeError(f"typed() does not know {hint!r}")


_SCALARS = {float: "a finite number", int: "an integer", str: "a string", bool: "true or false", dict: "an object"}


def _scalar(hint: type, value: Any, where: str) -> Any:
    kind = type(value)
    number = kind is float or kind is int or (isinstance(value, Real) and kind is not bool)  # JSON's true is not 1
    if hint is float and number and math.isfinite(value):
        return float(value)
    if hint is int and number and isinstance(value, Integral):
        return int(value)
    if hint not in (float, int) and isinstance(value, hint):
        return value
    raise ValueError(f"{where}: expected {_SCALARS[hint]}, got {_kind(value)}")


@functools.cache
def _fields(cls: type) -> tuple[tuple[str, Any, bool], ...]:
    """(name, type, required) of each field: the annotations evaluated once per class, not per car."""
    hints = typing.get_type_hints(cls)
    return tuple((f.name, hints[f.name], f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING)
                 for f in dataclasses.fields(cls))


def _kind(value: Any) -> str:
    return "an object" if isinstance(value, dict) else "a list" if isinstance(value, (list, tuple)) else repr(value)[:40]


def printable(value: Any) -> str:
    """`str(value)` with control, format and line-break characters escaped as Python writes
    them (ESC → \\x1b, U+202E → \\u202e, newline → \\n): safe on any terminal, on one line."""
    text = str(value)
    if text.isprintable():
        return text
    return "".join(c.encode("unicode_escape").decode("ascii") if unicodedata.category(c) in _UNPRINTABLE else c
                   for c in text)
