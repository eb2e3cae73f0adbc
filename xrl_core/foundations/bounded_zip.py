"""Zip files from untrusted sources: the whole structure checked, every entry inflated in bounded blocks.

:mod:`zipfile` trusts a zip's central directory and reads an entry's local header only when the entry is
opened, and some disagreements it lets pass: a name length that runs past the directory's end is cut to
what is there, a name is cut at its first NUL byte, the local header's sizes and CRC are never compared
with the directory's, and ``ZipFile.read`` inflates a whole stream in one call, whatever size the entry
declares (about 1,000 times its compressed bytes). Here:

- :func:`read_directory` parses the end record (zip64 too), every central directory record and every
  local header itself, and refuses a zip whose records do not tile the directory exactly, whose counts
  disagree, whose local header differs from its directory record (signature, name length or bytes,
  flags, method, CRC, sizes), whose data or data descriptor lies outside the file or overlaps another
  entry, or whose names hold NUL bytes or invalid UTF-8;
- :func:`iter_entry` / :func:`read_entry` inflate one entry in blocks of at most ``block`` bytes (stored,
  deflate, bzip2 and LZMA, each with a bounded output per call), and refuse a stream that gives more or
  fewer bytes than the entry declares, does not end where its compressed size says, or fails its CRC.

Errors are :class:`ZipStructureError`, whose message says what is wrong without naming the file (the
caller does: an upload by the name it was given, a CLI file by its path).
"""

from __future__ import annotations

import bz2
import io
import lzma
import os
import struct
import zipfile
import zlib
from collections.abc import Iterator
from dataclasses import dataclass

STORED, DEFLATED, BZIP2, LZMA = 0, 8, 12, 14
METHODS = {STORED: "stored", DEFLATED: "deflate", BZIP2: "bzip2", LZMA: "LZMA"}
_END_SEARCH = 22 + 0xFFFF  # the end record and the longest comment it may carry
_FLAGS_COMPARED = 0x0001 | 0x0008 | 0x0040 | 0x0800  # encrypted, data descriptor, strong encryption, UTF-8 names
BLOCK = 1 << 20
_CHUNK = 64 * 1024  # compressed bytes fed per call
MAX_LZMA_DICT = 64 * 2**20  # xz's largest preset (-9) uses 64 MB


class ZipStructureError(ValueError):
    """A zip whose structure is inconsistent or whose entry does not inflate to what it declares."""


@dataclass(frozen=True)
class ZipEntry:
    name: str
    raw_name: bytes
    method: int
    flags: int
    crc: int
    compressed_size: int
    file_size: int
    header_offset: int  # absolute, in the file
    data_offset: int  # absolute: where its compressed bytes start
    external_attr: int

    @property
    def is_dir(self) -> bool:
        return self.name.endswith("/")


def _shown(raw: bytes) -> str:
    text = raw.decode("utf-8", errors="replace")
    text = "".join(ch if ch.isprintable() else "?" for ch in text)
    return text if len(text) <= 60 else text[:59] + "…"


def _zip64_values(extra: bytes, wanted: list[str], where: str) -> dict[str, int]:
    """The zip64 extra field's values for the fields that are saturated (``wanted``, in the spec's order)."""
    fields = _extra_fields(extra, where)
    if 1 not in fields:
        raise ZipStructureError(f"{where} says its sizes are in a zip64 field, but it has none")
    body = fields[1]
    if len(body) < 8 * len(wanted):
        raise ZipStructureError(f"{where}'s zip64 field is too short")
    return {w: struct.unpack_from("<Q", body, 8 * i)[0] for i, w in enumerate(wanted)}


def _extra_fields(extra: bytes, where: str) -> dict[int, bytes]:
    out, pos = {}, 0
    while pos + 4 <= len(extra):
        tag, size = struct.unpack_from("<HH", extra, pos)
        if pos + 4 + size > len(extra):
            raise ZipStructureError(f"{where} has an extra field that runs past its end")
        out.setdefault(tag, extra[pos + 4: pos + 4 + size])
        pos += 4 + size
    return out


def _read_at(f, offset: int, n: int) -> bytes:
    f.seek(offset)
    return f.read(n)


def read_directory(f, max_entries: int = 2000, max_cd_bytes_per_entry: int = 4096) -> list[ZipEntry]:
    """Every entry of the zip open as the seekable binary file ``f``, its structure checked whole (see the
    module's docstring); raises :class:`ZipStructureError`."""
    f.seek(0, os.SEEK_END)
    size = f.tell()
    tail_start = max(0, size - _END_SEARCH)
    tail = _read_at(f, tail_start, size - tail_start)
    at = tail.rfind(b"PK\x05\x06")
    while at >= 0 and (len(tail) - at < 22 or at + 22 + struct.unpack_from("<H", tail, at + 20)[0] != len(tail)):
        at = tail.rfind(b"PK\x05\x06", 0, at)  # a signature inside the comment: the end record is earlier
    if at < 0:
        raise ZipStructureError("has no end record (it is truncated, or bytes follow its end)")
    eocd = tail_start + at
    _, disk, cd_disk, n_here, n_total, cd_size, cd_offset, _ = struct.unpack_from("<4s4H2LH", tail, at)
    cd_end = eocd
    locator = tail[at - 20: at] if at >= 20 else b""
    if locator[:4] == b"PK\x06\x07":
        z64_at = eocd - 20 - 56
        z64 = _read_at(f, z64_at, 56) if z64_at >= 0 else b""
        if len(z64) < 56 or z64[:4] != b"PK\x06\x06":
            raise ZipStructureError("has a zip64 locator but no zip64 end record before it")
        _, _, _, _, disk, cd_disk, n_here, n_total, cd_size, cd_offset = struct.unpack("<4sQ2H2L4Q", z64)
        cd_end = z64_at
    if disk != 0 or cd_disk != 0 or n_here != n_total:
        raise ZipStructureError("spans several disks or counts its entries twice differently")
    if n_total > max_entries:
        raise ZipStructureError(f"declares {n_total} entries, more than the {max_entries} accepted")
    if cd_size > max_entries * max_cd_bytes_per_entry:
        raise ZipStructureError(f"has a {cd_size}-byte directory of entries, more than {max_entries} entries can need")
    concat = cd_end - cd_size - cd_offset  # bytes before the archive (a self-extractor stub); zipfile allows them
    if concat < 0:
        raise ZipStructureError("has a directory of entries that does not fit before its end record")
    cd_start = cd_offset + concat
    cd = _read_at(f, cd_start, cd_size)
    if len(cd) != cd_size:
        raise ZipStructureError("is truncated (its directory of entries is cut short)")
    entries, pos = [], 0
    for i in range(n_total):
        if pos + 46 > cd_size or cd[pos: pos + 4] != b"PK\x01\x02":
            raise ZipStructureError(f"has a damaged directory record (entry {i + 1} of {n_total})")
        (flags, method, crc, csize, usize, n_name, n_extra, n_comment, disk_start, _, external,
         offset) = struct.unpack_from("<4x4x2H4xL2L5H2L", cd, pos)
        end = pos + 46 + n_name + n_extra + n_comment
        if end > cd_size:
            raise ZipStructureError(f"has a directory record (entry {i + 1} of {n_total}) whose name, extra field or"
                                    " comment runs past the directory's end")
        raw = cd[pos + 46: pos + 46 + n_name]
        where = f"entry {_shown(raw)!r}"
        extra = cd[pos + 46 + n_name: pos + 46 + n_name + n_extra]
        wanted = [k for k, v in (("usize", usize), ("csize", csize), ("offset", offset)) if v == 0xFFFFFFFF]
        if wanted:
            z = _zip64_values(extra, wanted, where)
            usize, csize, offset = z.get("usize", usize), z.get("csize", csize), z.get("offset", offset)
        else:
            _extra_fields(extra, where)
        if disk_start not in (0, 0xFFFF):
            raise ZipStructureError(f"has {where} on another disk")
        if b"\0" in raw:
            raise ZipStructureError(f"names an entry with a NUL byte ({_shown(raw)!r}); its name is not what it seems")
        try:
            name = raw.decode("utf-8") if flags & 0x800 else raw.decode("cp437")
        except UnicodeDecodeError:
            raise ZipStructureError(f"names an entry in invalid UTF-8 ({_shown(raw)!r})") from None
        if method not in METHODS:
            raise ZipStructureError(f"has {where} compressed with method {method}, which xrl does not read; zip it"
                                    " again (deflate)")
        if method == STORED and csize != usize and not flags & 0x1:
            raise ZipStructureError(f"has {where}, stored uncompressed, whose declared size ({usize} bytes) is not the"
                                    f" {csize} bytes it holds (corrupt, or a zip bomb)")
        entries.append((name, raw, flags, method, crc, csize, usize, offset + concat, external))
        pos = end
    if pos != cd_size:
        raise ZipStructureError(f"has {cd_size - pos} bytes in its directory of entries after its {n_total} records;"
                                " its counts do not match its directory")
    out = []
    for name, raw, flags, method, crc, csize, usize, header, external in entries:
        where = f"entry {_shown(raw)!r}"
        local = _read_at(f, header, 30) if header >= 0 else b""
        if len(local) < 30 or local[:4] != b"PK\x03\x04" or header + 30 > cd_start:
            raise ZipStructureError(f"has {where} whose local header is not where the directory says")
        l_flags, l_method, _, _, l_crc, l_csize, l_usize, l_name, l_extra = struct.unpack_from("<4x2x4H3L2H", local)
        name_bytes = _read_at(f, header + 30, l_name + l_extra)
        if l_name != len(raw) or name_bytes[:l_name] != raw:
            raise ZipStructureError(f"has {where} whose local header names another entry"
                                    f" ({_shown(name_bytes[:l_name])!r}); its directory and its entries disagree")
        if (l_flags ^ flags) & _FLAGS_COMPARED or l_method != method:
            raise ZipStructureError(f"has {where} whose local header and directory record disagree on its"
                                    " flags or compression method")
        l_extra_bytes = name_bytes[l_name:]
        if len(l_extra_bytes) != l_extra:
            raise ZipStructureError(f"has {where} whose local header is cut short")
        wanted = [k for k, v in (("usize", l_usize), ("csize", l_csize)) if v == 0xFFFFFFFF]
        if wanted:
            z = _zip64_values(l_extra_bytes, ["usize", "csize"], where)  # a local zip64 field holds both
            l_usize = z["usize"] if l_usize == 0xFFFFFFFF else l_usize  # only a saturated value is replaced
            l_csize = z["csize"] if l_csize == 0xFFFFFFFF else l_csize
        else:
            _extra_fields(l_extra_bytes, where)
        descriptor = bool(flags & 0x8)
        # With a data descriptor a writer may leave any of them 0 in the local header (the descriptor, checked
        # below, holds them); otherwise each must be the directory's.
        if any(local_value != value and not (descriptor and local_value == 0)
               for local_value, value in ((l_crc, crc), (l_csize, csize), (l_usize, usize))):
            raise ZipStructureError(f"has {where} whose local header and directory record disagree on its CRC or sizes"
                                    f" ({l_crc:#x}/{l_csize}/{l_usize} against {crc:#x}/{csize}/{usize})")
        data = header + 30 + l_name + l_extra
        span_end = data + csize
        if descriptor:  # CRC and sizes after the data, with an optional signature, 4- or 8-byte sizes
            tail = _read_at(f, span_end, 28)
            body = tail[4:] if tail[:4] == b"PK\x07\x08" else tail
            skip = 4 if tail[:4] == b"PK\x07\x08" else 0
            for width, fmt in ((12, "<3L"), (20, "<LQQ")):
                if len(body) >= width and struct.unpack_from(fmt, body) == (crc, csize, usize):
                    span_end += skip + width
                    break
            else:
                raise ZipStructureError(f"has {where} whose data descriptor disagrees with its directory record")
        if span_end > cd_start:
            raise ZipStructureError(f"has {where} whose data runs past the start of its directory of entries")
        out.append(ZipEntry(name, raw, method, flags, crc, csize, usize, header, data, external))
    spans = sorted((e.header_offset, e) for e in out)
    for (_, a), (start_b, _) in zip(spans, spans[1:]):
        if a.data_offset + a.compressed_size > start_b:
            raise ZipStructureError(f"has entries that overlap ({_shown(a.raw_name)!r} and the next); refused")
    return out


def _decompressor(f, entry: ZipEntry):
    """The decompressor for ``entry``'s method and how many of its compressed bytes a header took."""
    if entry.method == DEFLATED:
        d = zlib.decompressobj(-15)
        return d, 0
    if entry.method == BZIP2:
        return bz2.BZ2Decompressor(), 0
    # LZMA in a zip: 2 bytes of version, 2 of properties' length, the properties, then a raw LZMA1 stream.
    head = _read_at(f, entry.data_offset, 4)
    if len(head) < 4:
        raise ZipStructureError(f"has entry {_shown(entry.raw_name)!r} whose LZMA header is cut short")
    (n_props,) = struct.unpack("<2xH", head)
    props = _read_at(f, entry.data_offset + 4, n_props)
    if len(props) != n_props or 4 + n_props > entry.compressed_size or n_props != 5:
        raise ZipStructureError(f"has entry {_shown(entry.raw_name)!r} whose LZMA header is cut short or damaged")
    # The dictionary the decoder allocates is the header's to say (up to 4 GB): bounded before it is made.
    (dict_size,) = struct.unpack("<I", props[1:5])
    if dict_size > MAX_LZMA_DICT:
        raise ZipStructureError(f"has entry {_shown(entry.raw_name)!r} that asks for an LZMA dictionary of {dict_size}"
                                f" bytes, more than the {MAX_LZMA_DICT // 2**20} MB accepted")
    try:
        filters = [lzma._decode_filter_properties(lzma.FILTER_LZMA1, props)]
        return lzma.LZMADecompressor(lzma.FORMAT_RAW, filters=filters), 4 + n_props
    except (lzma.LZMAError, ValueError):
        raise ZipStructureError(f"has entry {_shown(entry.raw_name)!r} whose LZMA header is damaged") from None


def iter_entry(f, entry: ZipEntry, max_bytes: int, block: int = BLOCK) -> Iterator[bytes]:
    """The bytes of ``entry`` in blocks of at most ``block``; never more than ``entry.file_size`` (itself at
    most ``max_bytes``) are inflated, whatever the stream holds. Raises :class:`ZipStructureError` for an
    encrypted entry, a stream that gives more or fewer bytes than declared or does not end where its
    compressed size says, and a CRC mismatch."""
    where = f"entry {_shown(entry.raw_name)!r}"
    if entry.flags & 0x41:
        raise ZipStructureError(f"has {where} encrypted; xrl reads unencrypted zips only")
    if entry.file_size > max_bytes:
        raise ZipStructureError(f"has {where} that declares {entry.file_size} bytes, more than the {max_bytes}"
                                " accepted")
    want, crc = entry.file_size, 0
    if entry.method == STORED:
        pos, left = entry.data_offset, entry.compressed_size
        while left > 0:
            piece = _read_at(f, pos, min(left, block))
            if not piece:
                raise ZipStructureError(f"has {where} cut short")
            pos, left, crc = pos + len(piece), left - len(piece), zlib.crc32(piece, crc)
            yield piece
    else:
        try:
            d, header = _decompressor(f, entry)
            pos = entry.data_offset + header
            left = entry.compressed_size - header
            pending, produced = b"", 0
            while True:
                needs = (not pending) if entry.method == DEFLATED else d.needs_input
                if needs:
                    if left <= 0:
                        break
                    pending = _read_at(f, pos, min(left, _CHUNK))
                    if not pending:
                        break
                    pos, left = pos + len(pending), left - len(pending)
                # At most one byte past the declared end is ever asked for: that byte is the proof of a lie.
                piece = d.decompress(pending, min(block, want - produced + 1))
                pending = d.unconsumed_tail if entry.method == DEFLATED else b""
                if piece:
                    produced += len(piece)
                    if produced > want:
                        raise ZipStructureError(f"has {where} that inflates to more than the {want} bytes it declares"
                                                " (a zip bomb, or corrupt)")
                    crc = zlib.crc32(piece, crc)
                    yield piece
                if d.eof:
                    break
        # (a MemoryError is left a crash: never called "corrupt")
        except (zlib.error, lzma.LZMAError, OSError, EOFError, ValueError) as exc:
            if isinstance(exc, ZipStructureError):
                raise
            raise ZipStructureError(f"has {where} whose compressed data is corrupt ({type(exc).__name__})") from None
        ended = d.eof or (entry.method == LZMA and not (entry.flags & 0x2))  # LZMA may omit its end marker
        if produced != want or not ended or left > 0 or pending or getattr(d, "unused_data", b""):
            raise ZipStructureError(f"has {where} whose compressed data gives {produced} bytes, not the {want} it"
                                    " declares, or does not end where its size says (truncated or corrupt)")
    if crc != entry.crc:
        raise ZipStructureError(f"has {where} whose CRC does not match its bytes (corrupt)")


def read_entry(f, entry: ZipEntry, max_bytes: int, block: int = BLOCK) -> bytes:
    """The whole of ``entry``, read as :func:`iter_entry` does."""
    return b"".join(iter_entry(f, entry, max_bytes, block))


def stored_copy(f, entries: list[ZipEntry], max_entry_bytes: int, max_total_bytes: int):
    """An in-memory zip (an ``io.BytesIO``) of ``entries`` read with :func:`read_entry`, stored uncompressed:
    what a reader that inflates without bounds (stable-baselines3's loader) may be handed, as it can only
    read bytes already inflated here."""
    total = sum(e.file_size for e in entries)
    if total > max_total_bytes:
        raise ZipStructureError(f"declares {total} bytes in all, more than the {max_total_bytes} accepted")
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_STORED) as out:
        for e in entries:
            info = zipfile.ZipInfo(e.name, (1980, 1, 1, 0, 0, 0))
            info.external_attr = e.external_attr
            out.writestr(info, read_entry(f, e, 0 if e.is_dir else max_entry_bytes))
    buf.seek(0)
    return buf
