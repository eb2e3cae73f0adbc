"""Atomic file writes and content hashing."""

from __future__ import annotations

import contextlib
import glob
import hashlib
import json
import os
import re
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from xrl_core.foundations.errors import OutputPathError


def check_writable(path: str | os.PathLike) -> Path:
    """Fail early, before any work, if ``path`` cannot be written."""
    if str(path).endswith(("/", os.sep)):
        raise OutputPathError(f"cannot write {path}: it names a folder (ends with a slash); give a file name")
    path = Path(path)
    parent = path.parent if str(path.parent) else Path(".")
    if path.is_dir():
        raise OutputPathError(f"cannot write {path}: it is a directory; give a file name")
    if parent.exists() and not parent.is_dir():
        raise OutputPathError(f"cannot write {path}: {parent} is a file, not a folder; choose another path")
    make_parent(parent, path)
    probe_writable(parent, path)
    return path


def make_parent(parent: Path, target) -> None:
    """Create the folder ``parent`` that will hold ``target``, or one line naming why it cannot be."""
    try:
        parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputPathError(f"cannot create folder {parent} for {target}: {exc.strerror}") from None


def probe_writable(parent: Path, path) -> None:
    """Refuse, before any work, a folder that cannot take a new file (os.access says yes to root even on /proc)."""
    if not os.access(parent, os.W_OK):
        raise OutputPathError(f"cannot write {path}: folder {parent} is not writable; choose another --out")
    try:
        fd, probe = tempfile.mkstemp(prefix=".xrl-probe.", dir=parent)
    except OSError as exc:
        raise OutputPathError(f"cannot write {path}: folder {parent} does not take new files"
                              f" ({exc.strerror or type(exc).__name__}); choose another --out") from None
    os.close(fd)
    os.unlink(probe)


_TEMP_MARK = ".tmp"
# .<stem>.<pid>.<8 random chars>.tmp<suffix>; without the pid, as written by older versions
_TEMP_NAME = re.compile(r"^\..*?(?:\.(?P<pid>\d+))?\.[A-Za-z0-9_]{8}\.tmp(\.[^/]*)?$")


def _temp_prefix(path: Path) -> str:
    # The writer's pid is in the name, so a temp file whose writer died (kill -9) can be told from
    # one that is still being written by another process.
    return f".{path.stem}.{os.getpid()}."


def remove_orphan_temps(folder: str | os.PathLike, stem: str | None = None) -> int:
    """Remove temp files of :func:`atomic_path` in ``folder`` whose writing process is gone."""
    folder = Path(folder)
    pattern = f".{glob.escape(stem)}.*{_TEMP_MARK}*" if stem is not None else f".*{_TEMP_MARK}*"
    removed = 0
    try:
        candidates = list(folder.glob(pattern))
    except OSError:
        return 0
    for tmp in candidates:
        m = _TEMP_NAME.match(tmp.name)
        if m is None or not tmp.is_file():
            continue
        if m.group("pid") is not None:
            orphan = not _alive(int(m.group("pid")))
        else:  # written before temp names carried the pid: an orphan once it is a day old
            orphan = time.time() - tmp.stat().st_mtime > 86400
        if orphan:
            with contextlib.suppress(OSError):
                tmp.unlink()
                removed += 1
    return removed


def _alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OverflowError):
        return True
    return True


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temp path beside ``path``; on success rename it over ``path``, on failure remove it."""
    path = check_writable(path)
    remove_orphan_temps(path.parent, path.stem)
    # The temp name keeps the suffix, so writers that infer the format from it still work.
    try:
        fd, tmp = tempfile.mkstemp(prefix=_temp_prefix(path), suffix=f"{_TEMP_MARK}{path.suffix}", dir=path.parent)
    except OSError as exc:
        raise OutputPathError(f"cannot write {path}: {exc.strerror}; choose another path") from exc
    os.close(fd)
    tmp_path = Path(tmp)
    # mkstemp creates 0600; the result should get the permissions an ordinary file would.
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp_path, 0o666 & ~umask)
    try:
        yield tmp_path
        os.replace(tmp_path, path)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp_path.unlink()
        raise


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)
    return Path(path)


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    return atomic_write_bytes(path, text.encode("utf-8"))


def file_sha256(path: str | os.PathLike, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def content_sha256(path: str | os.PathLike) -> str:
    """The sha256 of a file's bytes, or of a folder's files (each one's relative name and sha256, sorted):
    the identity of an agent given as a file or as an RL Zoo run folder."""
    path = Path(path)
    if not path.is_dir():
        return file_sha256(path)
    h = hashlib.sha256(b"folder-v1\0")
    for f in sorted(p for p in path.rglob("*") if p.is_file() and not p.is_symlink()):
        h.update(f.relative_to(path).as_posix().encode() + b"\0" + file_sha256(f).encode() + b"\0")
    return h.hexdigest()


def json_default(o):
    """How xrl writes numpy values (and anything else) into JSON output: as plain numbers and lists."""
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.bool_):
        return bool(o)
    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.floating):
        return float(o)
    return str(o)


def to_json_bytes(obj) -> bytes:
    """The JSON every front-end writes (``--json`` on stdout, the dashboard's downloads): one encoder."""
    return json.dumps(obj, indent=2, default=json_default).encode()
