"""A disk cache keyed by content: the key is a hash of everything the result depends on.

Pass the inputs themselves (file hashes, dataset content keys, parameter dicts) to
:func:`content_key`; a changed input gives a new key, so a stale result is never served.
``XRL_CACHE_DIR`` moves the cache (default ``~/.cache/xrl``); ``XRL_NO_CACHE=1`` turns it off.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Callable
from pathlib import Path

from xrl_core.io import atomic_path, atomic_write_text

CACHE_FORMAT = 1


def cache_dir() -> Path:
    root = Path(os.environ.get("XRL_CACHE_DIR", Path.home() / ".cache" / "xrl"))
    root.mkdir(parents=True, exist_ok=True)
    return root


def cache_enabled() -> bool:
    return os.environ.get("XRL_NO_CACHE", "") not in ("1", "true", "yes")


def content_key(*parts) -> str:
    """sha256 over a canonical JSON of ``parts`` (dicts sorted, numpy scalars as numbers)."""

    def default(o):
        import numpy as np

        if isinstance(o, np.ndarray):
            return hashlib.sha256(np.ascontiguousarray(o).tobytes()).hexdigest() + str(o.shape) + str(o.dtype)
        if isinstance(o, (np.integer, np.floating)):
            return o.item()
        if isinstance(o, Path):
            return str(o)
        return repr(o)

    blob = json.dumps([CACHE_FORMAT, *parts], sort_keys=True, default=default)
    return hashlib.sha256(blob.encode()).hexdigest()[:32]


def cached_json(namespace: str, key: str, compute: Callable[[], dict]) -> dict:
    """``compute()`` once per key; the result is stored as JSON under ``namespace/key.json``."""
    path = cache_dir() / namespace / f"{key}.json"
    if cache_enabled() and path.exists():
        try:
            return json.loads(path.read_text())
        except ValueError:
            path.unlink(missing_ok=True)  # a torn or foreign file: recompute
    result = compute()
    if cache_enabled():
        atomic_write_text(path, json.dumps(result))
    return result


def cached_file(namespace: str, key: str, suffix: str, produce: Callable[[Path], None]) -> Path:
    """A file made once per key: ``produce(tmp_path)`` writes it, then it is renamed into place."""
    path = cache_dir() / namespace / f"{key}{suffix}"
    if cache_enabled() and path.exists() and path.stat().st_size > 0:
        return path
    with atomic_path(path) as tmp:
        produce(tmp)
    return path
