"""Checks and escaping for files and names that come from a user (dashboard uploads, messages)."""

from __future__ import annotations

import contextlib
import lzma
import os
import re
import shutil
import struct
import tempfile
import time
import zipfile
import zlib
from pathlib import Path

from xrl_core.foundations import bounded_zip
from xrl_core.foundations.errors import DatasetError, InvalidParameterError

try:
    import fcntl
except ImportError:  # no flock (not POSIX): the callers fall back as they say
    fcntl = None

# -- uploads -----------------------------------------------------------------------------------
PARQUET_MAGIC = b"PAR1"


def check_parquet_bytes(name: str, data: bytes) -> None:
    """Refuse anything that is not a Parquet file before it touches a reader (never a pickle)."""
    if not name.lower().endswith(".parquet"):
        raise DatasetError(f"{name!r} is not a .parquet file; datasets are accepted as Parquet only (never pickle),"
                           " as written by `xrl collect`")
    if len(data) < 12 or data[:4] != PARQUET_MAGIC or data[-4:] != PARQUET_MAGIC:
        raise DatasetError(f"{name!r} does not look like a Parquet file (no PAR1 marker); it may be truncated or"
                           " another format. Write datasets with `xrl collect`")


_MD_SPECIAL = re.compile(r"([\\`*_{}\[\]()#+!|<>~$]|:(?=//))")


_CODE_SPAN = re.compile(r"`[^`\n]*`")


def md_escape(text: str) -> str:
    """``text`` with the markdown-active characters escaped: it renders as itself (no links, images, HTML, math)."""
    text = str(text).replace("\n", " ").replace("\r", " ")
    return _MD_SPECIAL.sub(r"\\\1", text).replace("www.", "www\\.")


def safe_markdown(message: str) -> str:
    """A message for a markdown element: `code spans` kept (rendered literally), everything else escaped."""
    out, last = [], 0
    for m in _CODE_SPAN.finditer(message):
        out += [md_escape(message[last:m.start()]), m.group(0)]
        last = m.end()
    out.append(md_escape(message[last:]))
    return "".join(out)


def display_name(name: str, limit: int = 80) -> str:
    """An uploaded file's name as shown to the user: its last path part, printable, at most ``limit`` characters."""
    base = re.split(r"[\\/]", str(name))[-1]
    base = "".join(ch if ch.isprintable() else "?" for ch in base).strip() or "upload"
    return base if len(base) <= limit else base[: limit - 1] + "…"


class UploadTooLargeError(InvalidParameterError):
    """An upload over the dashboard's limit for its kind."""


def check_upload_size(name: str, n_bytes: int, limit_mb: float) -> None:
    if n_bytes > limit_mb * 1024 * 1024:
        raise UploadTooLargeError(f"{name!r} is {n_bytes / 1024 / 1024:.1f} MB; the limit here is {limit_mb:g} MB")


# -- zip archives: an RL Zoo folder or a Minari dataset, uploaded zipped -------------------------
ZIP_MAX_FILES = 2000
ZIP_MAX_BYTES = 512 * 1024 * 1024  # uncompressed, counted on the bytes actually inflated
ZIP_MAX_DEPTH = 12
# What model.save() writes at the top of its zip.
_SB3_MEMBERS = {"data", "policy.pth", "pytorch_variables.pth", "_stable_baselines3_version"}
_S_IFMT, _S_IFREG, _S_IFDIR = 0o170000, 0o100000, 0o040000


def is_sb3_model_zip(path) -> bool:
    """Whether the zip at ``path`` is to be read as one SB3 model file rather than as an archive of a
    folder (an RL Zoo run: a model .zip beside folders). A zip with any of model.save()'s entries at
    its top, or with neither folders nor zips in it, is a model file (and is refused as one if broken)."""
    try:
        check_end_record(path, structure=False)
    except ArchiveError:
        return False  # extract_zip refuses it, in its words
    try:
        directory(path)
    except ArchiveError:
        return True  # a truncated or corrupt zip: the agent loader (check_model_zip first) names what is wrong
    try:
        with zipfile.ZipFile(path) as zf:
            names = zf.namelist()
    except (zipfile.BadZipFile, OSError, ValueError):
        return True  # the agent loader names what is wrong with it
    if _SB3_MEMBERS & set(names):
        return True
    return not any("/" in n.strip("/") or n.endswith("/") or n.lower().endswith(".zip") for n in names)


class ArchiveError(InvalidParameterError):
    """An uploaded zip that is refused for its structure (names, special files, counts, sizes), not its content."""


_ZIP_END_SEARCH = 22 + 0xFFFF  # the end record and the longest comment it may carry
ZIP_MAX_CD_BYTES_PER_ENTRY = 4096  # a central directory record: 46 bytes, its name, extra field and comment


def check_end_record(path, what: str = "the zip", max_files: int | None = None, structure: bool = True) -> None:
    """Refuse a zip whose end record declares more than ``max_files`` entries, or a central directory longer
    than that many entries can fill, before :mod:`zipfile` reads it: zipfile parses the whole central
    directory when it opens a file (650k entries fit in 50 MB), so :func:`check_members` comes too late for
    that. A file without a readable end record is left to the reader that opens it, which says so; one with an
    end record then has its whole structure checked (:func:`directory`)."""
    max_files = ZIP_MAX_FILES if max_files is None else max_files
    try:
        with open(path, "rb") as f:
            f.seek(0, os.SEEK_END)
            size = f.tell()
            f.seek(max(0, size - _ZIP_END_SEARCH))
            tail = f.read()
            at = tail.rfind(b"PK\x05\x06")
            if at < 0 or len(tail) - at < 22:
                return
            _, _, _, _, entries, cd_size, _, _ = struct.unpack("<4sHHHHIIH", tail[at:at + 22])
            locator = tail[at - 20:at] if at >= 20 else b""
            if locator[:4] == b"PK\x06\x07":  # zip64: the counts are in the zip64 end record
                (record,) = struct.unpack("<Q", locator[8:16])
                if record + 56 <= size:
                    f.seek(record)
                    z64 = f.read(56)
                    if z64[:4] == b"PK\x06\x06":
                        entries, cd_size = struct.unpack("<QQ", z64[32:48])
    except OSError:
        return
    if entries > max_files:
        raise ArchiveError(f"{what} declares {entries} entries, more than the {max_files} accepted")
    if cd_size > max_files * ZIP_MAX_CD_BYTES_PER_ENTRY:
        raise ArchiveError(f"{what} has a {cd_size}-byte directory of entries, more than {max_files} entries can"
                           " need; the archive is corrupt or built to exhaust the reader")
    if structure:
        directory(path, what, max_files)


def directory(path, what: str = "the zip", max_files: int | None = None) -> list:
    """The zip's entries as :func:`xrl_core.foundations.bounded_zip.read_directory` reads them: its whole structure checked
    (central directory against local headers: names, name lengths, flags, methods, CRCs, sizes, offsets, no
    overlaps), so that no reader of it (zipfile, stable-baselines3) sees other entries than the checks did."""
    max_files = ZIP_MAX_FILES if max_files is None else max_files
    try:
        with open(path, "rb") as f:
            return bounded_zip.read_directory(f, max_files, ZIP_MAX_CD_BYTES_PER_ENTRY)
    except bounded_zip.ZipStructureError as exc:
        raise ArchiveError(f"{what} is a corrupt zip: it {exc}; zip it again with a standard tool") from None
    except OSError as exc:
        raise ArchiveError(f"{what} cannot be read ({type(exc).__name__})") from None


def _safe_member_path(name: str, what: str) -> tuple[str, ...]:
    """The parts of a member's name, refusing names that would land outside the folder (zip slip)."""
    if "\\" in name or "\0" in name or name.startswith("/") or (len(name) > 1 and name[1] == ":"):
        raise ArchiveError(f"{what} holds a file named {display_name(name)!r} with an absolute or Windows"
                           " path; zip the folder itself (files with relative names only)")
    parts = tuple(p for p in name.split("/") if p not in ("", "."))
    if any(p == ".." for p in parts):
        raise ArchiveError(f"{what} holds a file named {display_name(name)!r} that climbs out of the folder"
                           " (..); refused")
    if len(parts) > ZIP_MAX_DEPTH:
        raise ArchiveError(f"{what} nests folders more than {ZIP_MAX_DEPTH} deep; zip the folder itself")
    return parts


def check_members(zf, what: str = "the zip", max_files: int | None = None,
                  max_bytes: int | None = None) -> list[tuple[tuple[str, ...], bool, object]]:
    """The members of the open zip ``zf`` as (name parts, is a folder, ZipInfo), refusing, before any byte is
    inflated: more than ``max_files`` entries, names that would escape a folder (absolute, ``..``, drive
    letters) or repeat (also by case, or through ``./``), folders nested too deep, encrypted members,
    symlinks and other special files, more than ``max_bytes`` declared in all, and a member whose
    compressed data is longer than its declared size allows (its size lies: a bomb that says it is small).
    The limits are read when called (``None``: :data:`ZIP_MAX_FILES`, :data:`ZIP_MAX_BYTES`)."""
    max_files = ZIP_MAX_FILES if max_files is None else max_files
    max_bytes = ZIP_MAX_BYTES if max_bytes is None else max_bytes
    members = zf.infolist()
    if len(members) > max_files:
        raise ArchiveError(f"{what} holds {len(members)} entries, more than the {max_files} accepted")
    plan, seen, declared = [], set(), 0
    for m in members:
        parts = _safe_member_path(m.filename, what)
        kind = (m.external_attr >> 16) & _S_IFMT
        if m.flag_bits & 0x1:
            raise ArchiveError(f"{what} is encrypted ({display_name(m.filename)!r}); upload it unencrypted")
        if kind not in (0, _S_IFREG, _S_IFDIR):
            raise ArchiveError(f"{what} holds {display_name(m.filename)!r}, a symlink or special file;"
                               " only plain files and folders are accepted")
        # Deflate, bzip2 and LZMA never grow data by more than a small share (stored: not at all).
        if m.compress_size > m.file_size * 1.01 + 1024:
            raise ArchiveError(f"{what} holds {display_name(m.filename)!r}, whose declared size ({m.file_size} bytes)"
                               f" is less than its {m.compress_size} compressed bytes can hold; the archive is corrupt"
                               " or a zip bomb")
        declared += m.file_size
        if declared > max_bytes:
            raise ArchiveError(f"{what} inflates to more than {max_bytes / 2**20:.0f} MB (as its entries"
                               " declare); refused")
        if not parts:
            continue
        key = "/".join(parts).lower()
        if key in seen:
            raise ArchiveError(f"{what} holds {display_name(m.filename)!r} twice; the archive is corrupt")
        seen.add(key)
        plan.append((parts, m.is_dir() or kind == _S_IFDIR, m))
    return plan


def check_model_zip(path, what: str = "the zip") -> None:
    """An SB3 model zip's members checked as :func:`check_members` does (the loader reads it in place, but the
    same archive is no more acceptable as an agent); a file that is no readable zip is left to the agent
    loader, which says what is wrong with it."""
    check_end_record(path, what)
    try:
        zf = zipfile.ZipFile(path)
    except (zipfile.BadZipFile, OSError, ValueError):
        return
    with zf:
        check_members(zf, what)


def extract_zip(path, dest, what: str = "the zip", max_files: int | None = None,
                max_bytes: int | None = None):
    """Unpack the zip at ``path`` into the new folder ``dest``, as untrusted input, and return the folder
    the archive is of (its single top folder, if it has one).

    Refused, with one line and nothing left behind: a file that is not a zip, and everything
    :func:`check_members` refuses; the bytes actually inflated are counted too (at most ``max_bytes``),
    whatever the archive claims.
    """
    max_bytes = ZIP_MAX_BYTES if max_bytes is None else max_bytes
    dest = Path(dest)
    check_end_record(path, what, max_files)
    try:
        zf = zipfile.ZipFile(path)
    except (zipfile.BadZipFile, OSError, ValueError):
        raise ArchiveError(f"{what} is not a readable zip file; it may be truncated or another format") from None
    with zf:
        plan = check_members(zf, what, max_files, max_bytes)
        if not any(not is_dir for _, is_dir, _ in plan):
            raise ArchiveError(f"{what} holds no files")
        # The entries as bounded_zip read them (the same ones: their names and offsets were checked against
        # each other), each inflated in blocks up to its declared size and no further.
        by_offset = {e.header_offset: e for e in directory(path, what, max_files)}
        dest.mkdir(parents=True, exist_ok=False)
        total = 0
        try:
            for parts, is_dir, m in plan:
                target = dest.joinpath(*parts)
                entry = by_offset.get(m.header_offset)
                if entry is None or entry.name != m.filename:
                    raise ArchiveError(f"{what} is a corrupt zip: its entries are not where its directory says")
                if is_dir:  # a folder holds no bytes, and its (empty) stream must be whole too
                    with open(path, "rb") as src:
                        bounded_zip.read_entry(src, entry, 0)
                    target.mkdir(parents=True, exist_ok=True)
                    continue
                target.parent.mkdir(parents=True, exist_ok=True)
                fd = os.open(target, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0), 0o600)
                with open(path, "rb") as src, os.fdopen(fd, "wb") as out:
                    for block in bounded_zip.iter_entry(src, entry, max_bytes):
                        total += len(block)
                        if total > max_bytes:
                            raise ArchiveError(f"{what} inflates to more than {max_bytes / 2**20:.0f} MB;"
                                               " refused")
                        out.write(block)
        except InvalidParameterError:
            shutil.rmtree(dest, ignore_errors=True)
            raise
        except bounded_zip.ZipStructureError as exc:
            shutil.rmtree(dest, ignore_errors=True)
            raise ArchiveError(f"{what} could not be unpacked: it {exc}") from None
        except (zipfile.BadZipFile, OSError, EOFError, ValueError, NotImplementedError, zlib.error,
                lzma.LZMAError) as exc:  # a corrupt deflate/LZMA stream raises its codec's own error
            shutil.rmtree(dest, ignore_errors=True)
            raise ArchiveError(f"{what} could not be unpacked ({type(exc).__name__}); it is corrupt or"
                               " truncated") from None
    return archive_root(dest)


def archive_root(folder) -> Path:
    """The folder a zip unpacked into ``folder`` (by :func:`extract_zip`) is of: its single top folder, if
    it has one, else ``folder`` itself."""
    folder = Path(folder)
    inside = list(folder.iterdir())
    return inside[0] if len(inside) == 1 and inside[0].is_dir() else folder


# -- the dashboard's per-session upload folders ------------------------------------------------------
# Two dashboards of one user share the temp dir. A server may only remove the folders it made (its own
# registry below, once the session has ended) and folders whose server is gone: each folder holds a
# lock file that its server keeps locked for as long as it runs, so a folder whose lock can be taken,
# and that is older than the grace, has no live owner. (Asking Streamlit's runtime whether a session
# is active says nothing of another server's sessions: it deleted their live uploads.)
UPLOAD_DIR_PREFIX = "xrl-dashboard-"
STALE_UPLOAD_DIR_S = 24 * 3600  # a folder without a lock file (an older xrl made it): an orphan after a day
ORPHAN_GRACE_S = 60  # a lock-free folder younger than this may be one being made: left alone
_LOCK_NAME, _SESSION_NAME = ".lock", ".session"
_OWN_SESSION_DIRS: dict[str, int] = {}  # folder -> the fd that holds its lock


def make_session_dir(root: str | os.PathLike | None = None, session_id: str | None = None) -> Path:
    """A new private upload folder in ``root`` (the temp dir), locked by this process until it ends."""
    d = Path(tempfile.mkdtemp(prefix=UPLOAD_DIR_PREFIX, dir=root))
    fd = os.open(d / _LOCK_NAME, os.O_CREAT | os.O_RDWR, 0o600)
    _lock(fd, shared=True)  # held until this process ends (False only where the platform has no flock)
    _OWN_SESSION_DIRS[str(d)] = fd
    (d / _SESSION_NAME).write_text(session_id or "")
    return d


def remove_session_dir(d: str | os.PathLike) -> None:
    fd = _OWN_SESSION_DIRS.pop(str(d), None)
    shutil.rmtree(d, ignore_errors=True)
    if fd is not None:
        with contextlib.suppress(OSError):
            os.close(fd)


def remove_own_session_dirs() -> None:
    """This server's folders, at its exit."""
    for d in list(_OWN_SESSION_DIRS):
        remove_session_dir(d)


def sweep_session_dirs(root: str | os.PathLike, is_active=None, current_session: str | None = None,
                       now: float | None = None) -> list[str]:
    """Remove the upload folders in ``root`` that nobody needs: this server's of sessions that have ended
    (``is_active(session_id)`` False; None: the runtime cannot say, so none), and any server's once no
    process holds its lock (and it is older than :data:`ORPHAN_GRACE_S`), or, without a lock file, once
    it is a day old. Returns the folders removed."""
    now = time.time() if now is None else now
    removed = []
    for d in Path(root).glob(f"{UPLOAD_DIR_PREFIX}*"):
        try:
            if not d.is_dir() or d.is_symlink():
                continue
            if str(d) in _OWN_SESSION_DIRS:
                sid = (d / _SESSION_NAME).read_text().strip() if (d / _SESSION_NAME).exists() else ""
                if sid and sid != current_session and is_active is not None and not is_active(sid):
                    remove_session_dir(d)
                    removed.append(str(d))
                continue
            age = now - d.stat().st_mtime
            lock = d / _LOCK_NAME
            if lock.exists():
                if age > ORPHAN_GRACE_S and _owner_gone(lock):
                    shutil.rmtree(d, ignore_errors=True)
                    removed.append(str(d))
            elif age > STALE_UPLOAD_DIR_S:
                shutil.rmtree(d, ignore_errors=True)
                removed.append(str(d))
        except OSError:
            continue
    return removed


def _lock(fd: int, shared: bool) -> bool:
    if fcntl is None:  # no flock (Windows): nothing is ever taken for an orphan but by age
        return False
    try:
        fcntl.flock(fd, (fcntl.LOCK_SH if shared else fcntl.LOCK_EX) | fcntl.LOCK_NB)
    except OSError:
        return False
    return True


def _owner_gone(lock: Path) -> bool:
    """Whether no process holds ``lock`` (taken and released at once to find out)."""
    if fcntl is None:
        return False
    fd = os.open(lock, os.O_RDWR | getattr(os, "O_NOFOLLOW", 0))
    try:
        return _lock(fd, shared=False)
    finally:
        os.close(fd)  # releases the lock it may have taken
