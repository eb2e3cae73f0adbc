"""Zip mutations shared by the hostile suites: every field a central directory record and its local header
both hold, changed in one of them only."""

from __future__ import annotations

import struct


def zip_records(data: bytes) -> list[dict]:
    """Each entry's central directory record and local header: where they sit and what they say."""
    eocd = data.rindex(b"PK\x05\x06")
    n, _, cd_off = struct.unpack("<HII", data[eocd + 10: eocd + 20])
    out, pos = [], cd_off
    for _ in range(n):
        name_len, extra_len, comment_len = struct.unpack("<HHH", data[pos + 28: pos + 34])
        local = struct.unpack("<I", data[pos + 42: pos + 46])[0]
        out.append({"cd": pos, "local": local, "name": data[pos + 46: pos + 46 + name_len].decode(errors="replace"),
                    "name_len": name_len})
        pos += 46 + name_len + extra_len + comment_len
    return out


# Where each field a central directory record and its local header both hold sits in either: (offset, width).
CD_LOCAL_FIELDS = {"name_len": ((28, 2), (26, 2)), "name": ((46, 1), (30, 1)), "csize": ((20, 4), (18, 4)),
                   "usize": ((24, 4), (22, 4)), "crc": ((16, 4), (14, 4)), "method": ((10, 2), (8, 2)),
                   "flags": ((8, 2), (6, 2))}


def _patched(data: bytes, offset: int, width: int, change) -> bytes:
    bad = bytearray(data)
    value = int.from_bytes(bad[offset: offset + width], "little")
    bad[offset: offset + width] = (change(value) % (1 << 8 * width)).to_bytes(width, "little")
    return bytes(bad)


def disagreements(data: bytes, only=None) -> list[tuple[str, str, bytes]]:
    """(class, detail, mutated zip): every field the central directory and a local header both hold, changed
    in one of them only (each entry; +1, -1 and every bit flipped; flags: the UTF-8 and data-descriptor bits;
    method: deflate and stored swapped), and the directory's local offset moved (by one byte either way, and
    onto another entry's header). zipfile reads some of these without a word (a name length past the
    directory's end). Class ``cd_local_<field>``. ``only``: the names of the entries to mutate (default all)."""
    records = zip_records(data)
    changes = {"plus1": lambda v: v + 1, "minus1": lambda v: v - 1, "flipped": lambda v: v ^ 0xFFFFFFFF}
    out = []
    for r in records:
        if only is not None and r["name"] not in only:
            continue
        for field_name, ((cd_at, cd_w), (local_at, local_w)) in CD_LOCAL_FIELDS.items():
            for side, at, width in (("cd", r["cd"] + cd_at, cd_w), ("local", r["local"] + local_at, local_w)):
                if field_name == "name":  # the last byte of the name, changed to another
                    at += r["name_len"] - 1
                kinds = {"utf8": lambda v: v ^ 0x800, "descriptor": lambda v: v ^ 0x8} if field_name == "flags" \
                    else {"deflate_stored": lambda v: 0 if v else 8} if field_name == "method" else changes
                for how, change in kinds.items():
                    out.append((f"cd_local_{field_name}", f"{side}_{how}[{r['name']}]",
                                _patched(data, at, width, change)))
        for how, change in [("plus1", lambda v: v + 1), ("minus1", lambda v: v - 1)] + [
                (f"onto[{o['name']}]", lambda v, o=o: o["local"]) for o in records if o is not r][:1]:
            out.append(("cd_local_offset", f"{how}[{r['name']}]", _patched(data, r["cd"] + 42, 4, change)))
    return out
