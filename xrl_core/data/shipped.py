"""Results shipped with the assets (fidelity results, rankings), verified like cache entries.

A shipped result is a cache entry (:mod:`xrl_core.foundations.cache`): one header line (format, namespace, key,
sha256 and size of the payload) and the payload, which must also pass its schema. Unlike a cache entry,
a shipped file that fails a check is never removed (it is part of the installation): it is ignored, and
the problem is kept for the caller to report (:func:`take_problems`) and logged.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Callable
from pathlib import Path

from xrl_core.foundations import bounded_json
from xrl_core.foundations.cache import ENTRY_FORMAT, _header

_PROBLEMS: dict[str, str] = {}


def entry_text(namespace: str, key: str, payload: bytes) -> str:
    """The text of a verified entry holding ``payload`` exactly (its bytes are not re-serialized)."""
    return json.dumps(_header(namespace, key, payload)) + "\n" + payload.decode()


def check_entry(blob: bytes, namespace: str, key: str, validate: Callable[[object], object] | None = None):
    """The payload of the entry ``blob``, or ValueError naming the first check it fails."""
    head, _, payload = blob.partition(b"\n")
    try:
        facts = json.loads(head)
    except ValueError:
        facts = None
    if not isinstance(facts, dict) or facts.get("xrl_cache") != ENTRY_FORMAT:
        raise ValueError("not a verified entry (no header of format %d)" % ENTRY_FORMAT)
    if facts.get("namespace") != namespace:
        raise ValueError(f"its header names namespace {str(facts.get('namespace'))[:40]!r}, not {namespace!r}")
    if facts.get("key") != key:
        raise ValueError(f"its header names key {str(facts.get('key'))[:40]!r}, not its file name's")
    if facts != _header(namespace, key, payload):
        raise ValueError("its payload does not match the header's sha256 and size (edited or torn)")

    value = bounded_json.loads(payload)
    if validate is not None and validate(value) is False:
        raise ValueError("its payload does not have the schema of a stored result")
    return value


def read_shipped(path: Path, namespace: str, key: str, validate: Callable[[object], object] | None = None):
    """The verified payload of a shipped entry, or None: missing (silently), or failing a check (ignored,
    never removed; the problem is logged and kept for :func:`take_problems`)."""
    path = Path(path)
    try:
        blob = path.read_bytes()
    except FileNotFoundError:
        return None
    except OSError as e:
        return _problem(path, f"cannot be read ({e.strerror or e})")
    try:
        return check_entry(blob, namespace, key, validate)
    except (ValueError, TypeError, KeyError) as e:
        return _problem(path, str(e).splitlines()[0][:200] if str(e) else type(e).__name__)


def _problem(path: Path, why: str) -> None:
    line = f"the shipped result {path.parent.name}/{path.name} fails its check and is ignored: {why}"
    if _PROBLEMS.get(str(path)) != line:
        logging.getLogger("xrl.shipped").warning(line)
    _PROBLEMS[str(path)] = line
    return None


def take_problems() -> list[str]:
    """The shipped files found failing their checks since the last call (one line each), then forgotten."""
    out = list(_PROBLEMS.values())
    _PROBLEMS.clear()
    return out
