"""Text from files keyregion did not write: parsed without blowing the stack, printed without
letting it drive the terminal.

A dictionary or flight handed over by another drone or team is untrusted: a JSON nested a
hundred thousand deep must be one bad-input line, not a RecursionError, and a flight name
carrying escape sequences must not retitle or clear the terminal it is printed on.
"""

from __future__ import annotations

import json
import unicodedata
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


def printable(value: Any) -> str:
    """`str(value)` with control, format and line-break characters escaped as Python writes
    them (ESC → \\x1b, U+202E → \\u202e, newline → \\n): safe on any terminal, on one line."""
    text = str(value)
    if text.isprintable():
        return text
    return "".join(c.encode("unicode_escape").decode("ascii") if unicodedata.category(c) in _UNPRINTABLE else c
                   for c in text)
