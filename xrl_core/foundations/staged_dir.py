"""Replace a folder whole: write the new one beside it, swap them at the end (``xrl train --overwrite``).

A run that fails or is killed (SIGKILL, power loss) before the swap leaves the old folder as it was;
the half-written new one is a hidden folder beside it, named with the writer's pid, which the next
call removes once that pid is gone. The swap itself is one ``renameat2(RENAME_EXCHANGE)`` where Linux
has it, else two renames (between which a kill leaves the old folder under its hidden name, put back
by the next call). Entries of the old folder that are not replaced (a log being written, the user's
notes) are moved into the new one after the swap.
"""

from __future__ import annotations

import contextlib
import ctypes
import errno
import glob
import os
import re
import shutil
import stat
import tempfile
from collections.abc import Iterator, Sequence
from pathlib import Path

from xrl_core.foundations.io import _alive

_STAGE, _OLD = "xrl-new", "xrl-old"
_NAME = re.compile(r"^\.(?P<name>.+)\.(?P<pid>\d+)\.[A-Za-z0-9_]{8}\.(?P<kind>xrl-new|xrl-old)$")


@contextlib.contextmanager
def staged_replacement(out: str | os.PathLike, replaced: Sequence[str]) -> Iterator[Path]:
    """Yield a new empty folder beside the existing folder ``out``; when the block ends normally it takes
    ``out``'s place, with the entries of ``out`` not named in ``replaced`` moved into it. On an exception
    ``out`` is untouched and the new folder removed."""
    target = Path(os.path.realpath(out))  # a symlinked --out: the folder it points to is replaced
    remove_orphans(target)
    stage = Path(tempfile.mkdtemp(prefix=f".{target.name}.{os.getpid()}.", suffix=f".{_STAGE}", dir=target.parent))
    with contextlib.suppress(OSError):
        os.chmod(stage, stat.S_IMODE(os.stat(target).st_mode))  # mkdtemp makes 0700; keep the folder's mode
    try:
        yield stage
    except BaseException:
        shutil.rmtree(stage, ignore_errors=True)
        raise
    _swap(stage, target, replaced)


def _swap(stage: Path, target: Path, replaced: Sequence[str]) -> None:
    try:
        exchanged = _exchange(stage, target)
    except BaseException:
        shutil.rmtree(stage, ignore_errors=True)
        raise
    if exchanged:
        old = stage  # the exchange put the old folder where the new one was
    else:
        old = Path(tempfile.mkdtemp(prefix=f".{target.name}.{os.getpid()}.", suffix=f".{_OLD}", dir=target.parent))
        os.rmdir(old)
        os.rename(target, old)
        try:
            os.rename(stage, target)
        except BaseException:
            os.rename(old, target)
            shutil.rmtree(stage, ignore_errors=True)
            raise
    # From here the new folder is in place; the old one is removed only once nothing of it is left to keep.
    keep = set(replaced)
    for entry in os.listdir(old):
        if entry not in keep and not os.path.lexists(target / entry):
            os.rename(old / entry, target / entry)
    shutil.rmtree(old, ignore_errors=True)


def _exchange(a: Path, b: Path) -> bool:
    """Swap two paths in one step (Linux renameat2 RENAME_EXCHANGE); False where the system has none."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        renameat2 = libc.renameat2
    except (OSError, AttributeError):
        return False
    at_fdcwd, rename_exchange = -100, 2
    if renameat2(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), rename_exchange) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.ENOSYS, errno.EINVAL, errno.ENOTSUP, errno.EOPNOTSUPP, errno.EPERM):
        return False  # the kernel or the filesystem cannot: the two renames
    raise OSError(err, os.strerror(err), str(b))


def remove_orphans(target: Path) -> list[Path]:
    """The leftovers of writers of ``target`` that were killed: new folders removed, an old folder put back
    where ``target`` is missing (a kill between the two renames), else removed."""
    done = []
    for entry in target.parent.glob(f".{_glob_escape(target.name)}.*.xrl-*"):
        m = _NAME.match(entry.name)
        if m is None or m.group("name") != target.name or not entry.is_dir() or _alive(int(m.group("pid"))):
            continue
        if m.group("kind") == _OLD and not os.path.lexists(target):
            os.rename(entry, target)
        else:
            shutil.rmtree(entry, ignore_errors=True)
        done.append(entry)
    return done


def _glob_escape(name: str) -> str:
    return glob.escape(name)
