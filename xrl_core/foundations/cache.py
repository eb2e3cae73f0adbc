"""A disk cache keyed by content, whose entries are verified before they are served.

Pass the inputs themselves (file hashes, dataset content keys, parameter dicts) to
:func:`content_key`; a changed input gives a new key, so a stale result is never served.
``XRL_CACHE_DIR`` moves the cache (default ``~/.cache/xrl``; set but empty is refused); ``XRL_NO_CACHE=1``
turns it off: nothing is read from or written into the cache folder (files a caller needs are made in a
private temp folder removed at exit).

Every entry carries a checksum and a schema check, and is recomputed when either fails, so a
torn, truncated, edited or foreign file is never served:

- JSON entries (:func:`cached_json`) are one header line (format, namespace, key, sha256 and size
  of the payload) and the payload; the caller may add a ``validate`` of the payload's shape.
- File entries (:func:`cached_file`) have a sidecar ``<name>.meta.json`` with the same facts; the
  file is hashed on every hit and must look like its format (PNG, GIF, MP4, NPZ, JSON markers).
"""

from __future__ import annotations

import atexit
import hashlib
import json
import os
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path

import numpy as np

from xrl_core.foundations.errors import InvalidParameterError
from xrl_core.foundations.io import atomic_path, atomic_write_text, file_sha256, remove_orphan_temps

CACHE_FORMAT = 1  # part of every content key
ENTRY_FORMAT = 2  # entries carry a checksum; older entries (format 1, none) are simply recomputed

_SWEPT: set[str] = set()


CACHE_DIR_VAR, NO_CACHE_VAR = "XRL_CACHE_DIR", "XRL_NO_CACHE"
_OFF, _ON = ("1", "true", "yes", "on"), ("", "0", "false", "no", "off")


def check_cache_settings() -> None:
    """Refuse, before any work, an ``XRL_CACHE_DIR`` that is set but empty (``Path("")`` is the working
    directory, which the cache would fill) and an ``XRL_NO_CACHE`` that is neither on nor off."""
    root = os.environ.get(CACHE_DIR_VAR)
    if root is not None and not root.strip():
        raise InvalidParameterError(f"{CACHE_DIR_VAR} is set but empty, which would put the cache in the working"
                                    f" directory; unset it (default ~/.cache/xrl) or give a folder")
    flag = os.environ.get(NO_CACHE_VAR, "").strip().lower()
    if flag not in _OFF + _ON:
        raise InvalidParameterError(f"{NO_CACHE_VAR}={os.environ[NO_CACHE_VAR]!r}: use 1 to turn the cache off, or"
                                    " unset it")


def cache_dir() -> Path:
    check_cache_settings()
    root = Path(os.environ.get(CACHE_DIR_VAR) or Path.home() / ".cache" / "xrl")
    root.mkdir(parents=True, exist_ok=True)
    if str(root) not in _SWEPT:  # once per process: temp files of writers that were killed
        _SWEPT.add(str(root))
        for folder in [root, *(p for p in root.iterdir() if p.is_dir())]:
            remove_orphan_temps(folder)
    return root


def cache_enabled() -> bool:
    # Anything but an explicit "off" value turns the cache off: a typo must not write cache files.
    return os.environ.get(NO_CACHE_VAR, "").strip().lower() in _ON


_SCRATCH: list[Path] = []


def scratch_dir() -> Path:
    """A private temp folder of this process, removed at exit: where files are made when the cache is off
    (``XRL_NO_CACHE=1`` means nothing is written into the cache folder)."""
    if not _SCRATCH or not _SCRATCH[0].is_dir():
        _SCRATCH[:] = [Path(tempfile.mkdtemp(prefix="xrl-nocache-"))]
        atexit.register(shutil.rmtree, str(_SCRATCH[0]), True)
    return _SCRATCH[0]


def content_key(*parts) -> str:
    """sha256 over a canonical JSON of ``parts`` (dicts sorted, numpy scalars as numbers)."""

    def default(o):
        if isinstance(o, np.ndarray):
            return hashlib.sha256(np.ascontiguousarray(o).tobytes()).hexdigest() + str(o.shape) + str(o.dtype)
        if isinstance(o, (np.integer, np.floating)):
            return o.item()
        if isinstance(o, (np.bool_,)):
            return bool(o)
        if isinstance(o, Path):
            return str(o)
        return repr(o)

    blob = json.dumps([CACHE_FORMAT, *parts], sort_keys=True, default=default)
    return hashlib.sha256(blob.encode()).hexdigest()[:32]


def _header(namespace: str, key: str, payload: bytes) -> dict:
    return {"xrl_cache": ENTRY_FORMAT, "namespace": namespace, "key": key,
            "sha256": hashlib.sha256(payload).hexdigest(), "size": len(payload)}


def read_json_entry(path: Path, namespace: str, key: str, validate: Callable[[object], bool] | None = None):
    """The payload of a verified JSON entry, or None (and the file removed) if it fails any check."""
    try:
        blob = path.read_bytes()
        head, _, payload = blob.partition(b"\n")
        if json.loads(head) != _header(namespace, key, payload):
            raise ValueError("checksum or header mismatch")
        value = json.loads(payload)
        if validate is not None and not validate(value):
            raise ValueError("schema")
        return value
    except FileNotFoundError:
        return None
    except Exception:  # torn, edited, foreign, or of another shape: recompute
        path.unlink(missing_ok=True)
        return None


def write_json_entry(path: Path, namespace: str, key: str, value) -> None:
    payload = json.dumps(value).encode()
    atomic_write_text(path, json.dumps(_header(namespace, key, payload)) + "\n" + payload.decode())


def cached_json(namespace: str, key: str, compute: Callable[[], dict],
                validate: Callable[[object], bool] | None = None) -> dict:
    """``compute()`` once per key, stored as a verified JSON entry under ``namespace/key.json``.

    ``validate(payload)`` (optional) checks the stored payload's shape; returning False or raising
    makes the entry be recomputed, so a file that passes the checksum but not the schema (written by
    an older xrl, say) never reaches the caller.
    """
    if not cache_enabled():
        return compute()
    path = cache_dir() / namespace / f"{key}.json"
    value = read_json_entry(path, namespace, key, validate)
    if value is not None:
        return value
    result = compute()
    write_json_entry(path, namespace, key, result)
    return result


# -- file entries ------------------------------------------------------------------------------------
def _looks_like(path: Path, suffix: str) -> bool:
    """A cheap schema check of a cached file by its format's markers."""
    size = path.stat().st_size
    if size == 0:
        return False
    with open(path, "rb") as f:
        head = f.read(12)
        f.seek(max(0, size - 12))
        tail = f.read(12)
    suffix = suffix.lower()
    if suffix == ".png":
        return head.startswith(b"\x89PNG\r\n\x1a\n") and tail.endswith(b"IEND\xaeB`\x82")
    if suffix == ".gif":
        return head[:6] in (b"GIF87a", b"GIF89a") and tail.endswith(b";")
    if suffix == ".mp4":
        return head[4:8] == b"ftyp"
    if suffix == ".npz":
        return head.startswith(b"PK\x03\x04")
    if suffix == ".json":
        try:
            json.loads(path.read_bytes())
        except ValueError:
            return False
    return True


def _meta_path(path: Path) -> Path:
    return path.with_name(path.name + ".meta.json")


def verified_file(path: Path, namespace: str, key: str, validate: Callable[[Path], bool] | None = None) -> bool:
    """Whether the cached ``path`` matches its sidecar (checksum, size), its format and ``validate``."""
    meta = _meta_path(path)
    try:
        facts = json.loads(meta.read_text())
        ok = (isinstance(facts, dict) and facts.get("xrl_cache") == ENTRY_FORMAT and facts.get("namespace") == namespace
              and facts.get("key") == key and facts.get("size") == path.stat().st_size
              and facts.get("sha256") == file_sha256(path) and _looks_like(path, path.suffix)
              and (validate is None or bool(validate(path))))
    except Exception:
        ok = False
    if not ok:
        path.unlink(missing_ok=True)
        meta.unlink(missing_ok=True)
    return ok


def cached_file(namespace: str, key: str, suffix: str, produce: Callable[[Path], None],
                validate: Callable[[Path], bool] | None = None) -> Path:
    """A file made once per key: ``produce(tmp_path)`` writes it, then it is renamed into place.

    A hit is served only if the file's checksum equals the one recorded when it was made and the
    file looks like its format (and passes ``validate``, if given); otherwise it is made again.
    """
    if not cache_enabled():  # made outside the cache folder, in this process's scratch folder
        folder = scratch_dir() / namespace
        folder.mkdir(parents=True, exist_ok=True)
        with atomic_path(folder / f"{key}{suffix}") as tmp:
            produce(tmp)
        return folder / f"{key}{suffix}"
    path = cache_dir() / namespace / f"{key}{suffix}"
    if path.exists() and verified_file(path, namespace, key, validate):
        return path
    with atomic_path(path) as tmp:
        produce(tmp)
    # The sidecar is written after the file: a writer killed in between leaves a file without one,
    # which the next run treats as unverified and makes again.
    facts = {"xrl_cache": ENTRY_FORMAT, "namespace": namespace, "key": key, "size": path.stat().st_size,
             "sha256": file_sha256(path)}
    atomic_write_text(_meta_path(path), json.dumps(facts))
    return path
