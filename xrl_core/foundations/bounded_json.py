"""JSON from untrusted files, parsed only after its nesting depth and size are bounded.

``json.loads`` recurses once per nested ``[`` or ``{``: a few kilobytes of brackets in a dataset's
metadata raise RecursionError, and a document just under the interpreter's limit still breaks the
code that walks it afterwards (``json.dumps``, ``repr``, the dashboard's views). :func:`loads`
counts the depth first, at C speed (strings blanked by one regular expression, then a running sum
of the brackets), and parses only a document within :data:`MAX_DEPTH` levels and ``max_bytes``.
"""

from __future__ import annotations

import json
import re

import numpy as np

MAX_DEPTH = 64  # xrl's own metadata nests 4 levels deep, Minari's (its spaces, env_spec) under 10
MAX_BYTES = 64 * 1024 * 1024  # the default size bound of a document; callers pass tighter ones

_STRING = re.compile(rb'"[^"\\]*(?:\\.[^"\\]*)*"', re.DOTALL)
_NOT_BRACKET = bytes(b for b in range(256) if b not in b"[]{}")
_STEP = np.zeros(256, np.int8)
_STEP[list(b"[{")], _STEP[list(b"]}")] = 1, -1
_CHUNK = 1 << 20


class JSONBoundError(ValueError):
    """A JSON document nested deeper, or larger, than its bound; the message says which."""


def nesting_depth(raw: bytes | str) -> int:
    """The deepest nesting of ``[`` / ``{`` in ``raw`` (brackets inside strings do not count)."""
    data = raw.encode("utf-8", "surrogatepass") if isinstance(raw, str) else bytes(raw)
    brackets = _STRING.sub(b"", data).translate(None, _NOT_BRACKET)
    deepest = level = 0
    for start in range(0, len(brackets), _CHUNK):  # bounded memory for a document that is all brackets
        running = level + np.cumsum(_STEP[np.frombuffer(brackets, np.uint8, min(_CHUNK, len(brackets) - start), start)],
                                    dtype=np.int64)
        deepest, level = max(deepest, int(running.max())), int(running[-1])
    return deepest


def check_bounds(raw: bytes | str, max_depth: int = MAX_DEPTH, max_bytes: int = MAX_BYTES) -> None:
    """Raise :class:`JSONBoundError` unless ``raw`` is at most ``max_bytes`` long and nests at most ``max_depth`` levels."""
    size = len(raw.encode("utf-8", "surrogatepass") if isinstance(raw, str) else raw)
    if size > max_bytes:
        raise JSONBoundError(f"it is {size:,} bytes of JSON, more than the {max_bytes:,} allowed")
    depth = nesting_depth(raw)
    if depth > max_depth:
        raise JSONBoundError(f"its JSON nests {depth} levels deep, more than the {max_depth} allowed")


def loads(raw: bytes | str, max_depth: int = MAX_DEPTH, max_bytes: int = MAX_BYTES):
    """``json.loads(raw)`` of a document within the bounds; :class:`JSONBoundError` (a ValueError) otherwise."""
    check_bounds(raw, max_depth, max_bytes)
    return json.loads(raw)
