"""Checks and escaping for files and names that come from a user (dashboard uploads, messages)."""

from __future__ import annotations

import re

from xrl_core.errors import DatasetError, InvalidParameterError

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


def check_upload_size(name: str, n_bytes: int, limit_mb: float) -> None:
    if n_bytes > limit_mb * 1024 * 1024:
        raise InvalidParameterError(f"{name!r} is {n_bytes / 1024 / 1024:.1f} MB; the limit here is {limit_mb:g} MB")
