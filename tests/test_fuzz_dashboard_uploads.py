"""Issue 30: generated hostile files for every upload entry point of Bring your own, through the page itself.

The page has two file uploaders, which take four kinds of file: an SB3 agent zip and a zipped RL Zoo
run folder (``byo_agent``), an xrl Parquet dataset and a zipped Minari dataset (``byo_dataset``).
Streamlit's AppTest drives ``st.file_uploader`` (``FileUploader.upload``), so every case is uploaded
to the real page and runs the code a browser upload runs (``_read``, ``_agent_path``,
``_dataset_path``, the loaders), except Streamlit's own ``server.maxUploadSize`` check, which sits in
the HTTP layer (tests/test_fuzz_upload.py checks its setting).

Nothing is hand-listed per file: from four small valid seeds (a tiny PPO trained by ``tiny_run``, its
frozen dataset, a Zoo folder around that agent, a Minari export of the dataset; Minari cases are
skipped without minari) the generators below derive each mutation class over the seed's own
structure: truncations at several points, flipped bytes in every zip header field the reader uses
(local headers, central directory, end record) or in the Parquet magic and footer, wrong magics,
an empty file, zip entries renamed to climb out (``..``, absolute, drive, backslash), symlink and FIFO
entries, duplicates, too many entries, bombs (inflated bytes over the limit, declared sizes that lie
either way), deep nesting, the encrypted flag, marker-writing pickles in every pickled entry of an
agent and in a Zoo ``vecnormalize.pkl``, Parquet columns dropped, retyped or nulled, foreign or
deep metadata, non-finite observations and rewards, another env's id, files inside a Minari
folder truncated, garbled or removed, and a file over the size limit (the limit patched small).

For each case: no exception box; exactly one error box, one line, naming the file as uploaded and
followed by its hint (the fix); the session's upload folder holds exactly what it held before (a
refused upload leaves no file, folder or temp file); the marker file a pickle would write does not
exist (no code from the file ran). The seeds themselves load with no error, so a refusal means
something. The default run takes the first case of every (seed, mutation class); XRL_HOSTILE_FULL=1
runs every generated case.
"""

from __future__ import annotations

import base64
import io
import json
import os
import re
import stat
import struct
import warnings
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import pytest

pytest.importorskip("streamlit")
from _evil import marker_pickle  # noqa: E402
from _zip_mutations import CD_LOCAL_FIELDS, disagreements  # noqa: E402
from streamlit.testing.v1 import AppTest  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
APP = str(ROOT / "dashboard" / "app.py")
ENV = "LunarLander-v3"
FULL = os.environ.get("XRL_HOSTILE_FULL") == "1"
MAX_ERROR = 400


@dataclass
class Case:
    seed: str  # agent, zoo, dataset, minari
    cls: str  # the mutation class
    detail: str
    data: bytes
    filename: str
    patches: dict = field(default_factory=dict)  # "module.attr" -> value, for the limits
    accepted: bool = False  # a seed itself
    benign: bool = False  # hits bytes no reader uses (see _benign): loading is right, refusing too

    @property
    def id(self) -> str:
        return f"{self.seed}-{self.cls}-{self.detail}"

    @property
    def uploader(self) -> str:
        return "byo_agent" if self.seed in ("agent", "zoo") else "byo_dataset"


# -- zips: read, rebuild, and the offsets of their header fields -----------------------------------
def zip_entries(data: bytes) -> list[tuple[zipfile.ZipInfo, bytes]]:
    with zipfile.ZipFile(io.BytesIO(data)) as zf:
        return [(i, zf.read(i)) for i in zf.infolist()]


def build_zip(entries, compression=zipfile.ZIP_DEFLATED) -> bytes:
    """entries: (name or ZipInfo, bytes) or (name, bytes, unix mode)."""
    buf = io.BytesIO()
    with warnings.catch_warnings(), zipfile.ZipFile(buf, "w", compression) as zf:
        warnings.simplefilter("ignore")  # duplicate names are part of the test
        for entry in entries:
            name, raw = entry[0], entry[1]
            info = zipfile.ZipInfo(name.filename if isinstance(name, zipfile.ZipInfo) else name, (2024, 1, 1, 0, 0, 0))
            info.compress_type = compression
            info.external_attr = (entry[2] if len(entry) > 2 else (0o040755 if info.filename.endswith("/")
                                                                     else 0o100644)) << 16
            zf.writestr(info, raw)
    return buf.getvalue()


def zip_fields(data: bytes) -> list[tuple[str, int, int]]:
    """(name, offset, width) of every header field a zip reader trusts: the end record's, and each central
    directory record's and its local header's."""
    eocd = data.rindex(b"PK\x05\x06")
    n, cd_size, cd_off = struct.unpack("<HII", data[eocd + 10: eocd + 20])
    out = [("eocd_sig", eocd, 4), ("eocd_count", eocd + 10, 2), ("eocd_cd_size", eocd + 12, 4),
           ("eocd_cd_offset", eocd + 16, 4)]
    pos = cd_off
    for i in range(n):
        name_len, extra_len, comment_len = struct.unpack("<HHH", data[pos + 28: pos + 34])
        local = struct.unpack("<I", data[pos + 42: pos + 46])[0]
        name = data[pos + 46: pos + 46 + name_len].decode(errors="replace")
        out += [(f"cd_sig[{name}]", pos, 4), (f"cd_method[{name}]", pos + 10, 2), (f"cd_crc[{name}]", pos + 16, 4),
                (f"cd_csize[{name}]", pos + 20, 4), (f"cd_size[{name}]", pos + 24, 4),
                (f"cd_namelen[{name}]", pos + 28, 2), (f"cd_local_offset[{name}]", pos + 42, 4),
                (f"cd_name[{name}]", pos + 46, 1), (f"local_sig[{name}]", local, 4),
                (f"local_method[{name}]", local + 8, 2), (f"local_name[{name}]", local + 30, 1),
                (f"local_data[{name}]", local + 30 + struct.unpack("<HH", data[local + 26: local + 30])[0]
                 + struct.unpack("<HH", data[local + 26: local + 30])[1], 4)]
        pos += 46 + name_len + extra_len + comment_len
    return out


def flipped(data: bytes, offset: int, width: int) -> bytes:
    bad = bytearray(data)
    for i in range(offset, min(offset + width, len(bad))):
        bad[i] ^= 0xFF
    return bytes(bad)


def set_sizes(data: bytes, entry: str, size: int) -> bytes:
    """``data`` with the uncompressed size ``entry`` declares (local header and central directory) set to ``size``."""
    bad = bytearray(data)
    for name, off, _ in zip_fields(data):
        if name == f"cd_size[{entry}]":
            bad[off: off + 4] = struct.pack("<I", size)
        if name == f"local_sig[{entry}]":
            bad[off + 22: off + 26] = struct.pack("<I", size)
    return bytes(bad)


def disagreement_cases(seed: str, data: bytes, filename: str) -> list[Case]:
    """tests/_zip_mutations.py's directory/local-header disagreements of ``data``, as cases."""
    return [Case(seed, cls, detail, raw, filename) for cls, detail, raw in disagreements(data)]


MAGICS = {"zip": b"PK\x03\x04", "parquet": b"PAR1", "hdf5": b"\x89HDF", "pickle": b"\x80\x04\x95\x00",
          "gzip": b"\x1f\x8b\x08\x00", "zeros": b"\0\0\0\0", "pe": b"MZ\x90\x00"}


def byte_cases(seed: str, data: bytes, filename: str, is_zip: bool) -> list[Case]:
    n = len(data)
    cases = [Case(seed, "empty", "0", b"", filename)]
    for cut in sorted({1, 4, 22, 512, n // 4, n // 2, 3 * n // 4, n - 22, n - 4, n - 1}):
        if 0 < cut < n:
            cases.append(Case(seed, "truncated", str(cut), data[:cut], filename))
    own = data[:4]
    for name, magic in MAGICS.items():
        if magic != own:
            cases.append(Case(seed, "wrong_magic", name, magic + data[4:], filename))
    cases.append(Case(seed, "garbage", "random", os.urandom(min(n, 4096)), filename))
    if is_zip:
        for name, off, width in zip_fields(data):
            cases.append(Case(seed, "flipped_header", name, flipped(data, off, width), filename))
        cases += disagreement_cases(seed, data, filename)
    else:  # Parquet: the magics, the footer's length, the footer, the first data page
        footer = int.from_bytes(data[-8:-4], "little")
        for name, off, width in [("head_magic", 0, 4), ("tail_magic", n - 4, 4), ("footer_len", n - 8, 4),
                                 ("footer_start", n - 8 - footer, 8), ("footer_middle", n - 8 - footer // 2, 8),
                                 ("first_page", 4, 16), ("middle_page", (n - footer) // 2, 16)]:
            cases.append(Case(seed, "flipped_header", name, flipped(data, off, width), filename))
    return cases


def archive_cases(seed: str, data: bytes, filename: str) -> list[Case]:
    """Rebuilt archives: names that climb out, special files, duplicates, counts, bombs, nesting, encryption."""
    entries = [(i.filename, raw) for i, raw in zip_entries(data)]
    files = [e for e in entries if not e[0].endswith("/")]
    first = files[0][0]
    top = first.split("/")[0] + "/" if "/" in first else ""
    base = first.rsplit("/", 1)[-1]
    out = []
    for detail, name in [("dotdot", "../" + base), ("dotdot_deep", top + "a/../../../" + base),
                         ("absolute", "/tmp/" + base), ("drive", "C:/" + base), ("backslash", "..\\..\\" + base),
                         ("nul", top + base + "\x7f.txt")]:
        built = build_zip(entries + [(name, b"x")])
        if detail == "nul":  # ZipInfo cuts a name at NUL: the byte is put into both headers' names afterwards
            built = built.replace((base + "\x7f.txt").encode(), (base + "\0.txt").encode())
        out.append(Case(seed, "path_traversal", detail, built, filename))
    out.append(Case(seed, "path_traversal", "replaced", build_zip([("../" + n, r) for n, r in entries]), filename))
    for detail, mode, target in [("symlink_etc", stat.S_IFLNK | 0o777, b"/etc/passwd"),
                                 ("symlink_up", stat.S_IFLNK | 0o777, b"../../.."),
                                 ("fifo", stat.S_IFIFO | 0o644, b""), ("chardev", stat.S_IFCHR | 0o644, b"")]:
        out.append(Case(seed, "special_entry", detail, build_zip(entries + [(top + "link", target, mode)]), filename))
        out.append(Case(seed, "special_entry", detail + "_as_member",
                        build_zip([(n, target, mode) if n == first else (n, r) for n, r in entries]), filename))
    out.append(Case(seed, "duplicate", "same", build_zip(entries + [files[0]]), filename))
    out.append(Case(seed, "duplicate", "case", build_zip(entries + [(first.upper() if first.upper() != first
                                                                      else first.lower(), b"x")]), filename))
    dotted = first.replace("/", "/./", 1) if "/" in first else "./" + first
    out.append(Case(seed, "duplicate", "dot", build_zip(entries + [(dotted, b"x")]), filename))
    limit = 40
    out.append(Case(seed, "many_entries", f"{limit + 1}_over_{limit}",
                    build_zip(entries + [(f"{top}junk/{i}", b"") for i in range(limit + 1)]), filename,
                    patches={"xrl_core.explain.uploads.ZIP_MAX_FILES": limit}))
    bomb = b"\0" * (3 * 1024 * 1024)
    out.append(Case(seed, "zip_bomb", "inflated_over_limit", build_zip(entries + [(top + "bomb.bin", bomb)]), filename,
                    patches={"xrl_core.explain.uploads.ZIP_MAX_BYTES": 1024 * 1024,
                             "xrl_core.agents.agent_zip.MAX_ENTRY_BYTES": 1024 * 1024}))
    bombed = build_zip(entries + [(top + "bomb.bin", bomb)])
    out.append(Case(seed, "zip_bomb", "declares_huge", set_sizes(bombed, top + "bomb.bin", 0xFFFFFFF0), filename))
    out.append(Case(seed, "zip_bomb", "declares_tiny", set_sizes(bombed, top + "bomb.bin", 10), filename,
                    patches={"xrl_core.explain.uploads.ZIP_MAX_BYTES": 1024 * 1024,
                             "xrl_core.agents.agent_zip.MAX_ENTRY_BYTES": 1024 * 1024}))
    for name, _, _ in zip_fields(data):
        if name.startswith("cd_size[") and not name.endswith("/]"):
            member = name[len("cd_size["):-1]
            out.append(Case(seed, "zip_bomb", f"declares_huge[{member}]", set_sizes(data, member, 0xFFFFFFF0),
                            filename))
    out.append(Case(seed, "deep_nesting", "20", build_zip(entries + [(top + "d/" * 20 + "f", b"x")]), filename))
    enc = bytearray(data)
    for name, off, _ in zip_fields(data):
        if name.startswith(("cd_sig[", "local_sig[")):
            enc[off + (8 if name.startswith("cd") else 6)] |= 0x1
    out.append(Case(seed, "encrypted", "all", bytes(enc), filename))
    lzma = build_zip(entries, zipfile.ZIP_LZMA)
    for name, off, _ in zip_fields(lzma):
        if name.startswith("local_data["):
            out.append(Case(seed, "torn_stream", f"lzma_{name}", flipped(lzma, off + 8, 8), filename))
    return out


# -- the seeds and what is derived from each ------------------------------------------------------
def _evil_entry(marker: Path) -> dict:
    return {":type:": "<class 'object'>", ":serialized:": base64.b64encode(marker_pickle(marker)).decode()}


def agent_cases(agent: bytes, marker: Path) -> list[Case]:
    cases = [Case("agent", "seed", "valid", agent, "agent.zip", accepted=True)]
    cases += byte_cases("agent", agent, "agent.zip", is_zip=True)
    cases += archive_cases("agent", agent, "agent.zip")
    entries = zip_entries(agent)
    data = json.loads(dict((i.filename, r) for i, r in entries)["data"])
    # Every pickled entry of "data" in turn, and the weights, hold a pickle that writes the marker.
    for key in [k for k, v in data.items() if isinstance(v, dict) and ":serialized:" in v] + ["not_in_the_file"]:
        edited = {**data, key: _evil_entry(marker)}
        cases.append(Case("agent", "pickle_payload", f"data[{key}]", build_zip(
            [(i.filename, json.dumps(edited).encode() if i.filename == "data" else r) for i, r in entries]),
            "agent.zip"))
    for member in [i.filename for i, _ in entries if i.filename.endswith(".pth")] + ["extra.pkl"]:
        payload = _torch_payload(marker)
        cases.append(Case("agent", "pickle_payload", member, build_zip(
            [(i.filename, payload if i.filename == member else r) for i, r in entries]
            + ([(member, marker_pickle(marker))] if member == "extra.pkl" else [])), "agent.zip"))
    for key, value in [("policy_kwargs", {"net_arch": [6000, 6000]}), ("observation_space", {"shape": [8]}),
                       ("n_envs", "many")]:
        cases.append(Case("agent", "data_edited", key, build_zip(
            [(i.filename, json.dumps({**data, key: value}).encode() if i.filename == "data" else r)
             for i, r in entries]), "agent.zip"))
    cases.append(Case("agent", "data_edited", "nested_json", build_zip(
        [(i.filename, b"[" * 100_000 + b"]" * 100_000 if i.filename == "data" else r) for i, r in entries]),
        "agent.zip"))
    cases.append(Case("agent", "zip_bomb_real", "2gb[data]", real_bomb(entries, "data"), "agent.zip"))
    cases.append(Case("agent", "over_size_limit", "agent", over_limit(agent), "agent.zip",
                      patches={"dashboard.session.AGENT_UPLOAD_LIMIT_MB": 1}))
    return cases


def real_bomb(entries, victim: str, gb: int = 2) -> bytes:
    """The zip of ``entries`` with ``victim`` replaced by ``gb`` GB of zeros that say so (sizes and CRC true):
    a 2 MB file, built from one byte-aligned 1 MB deflate segment repeated. Read whole, it needs ``gb`` GB: past
    the hostile suites' memory bound (conftest), so a size guard made inert fails the test, not the machine."""
    import zlib

    c = zlib.compressobj(9, zlib.DEFLATED, -15)
    segment = c.compress(b"\0" * 2**20) + c.flush(zlib.Z_FULL_FLUSH)
    stream = segment * (gb * 1024) + b"\x03\x00"  # then an empty final block
    crc = 0
    for _ in range(gb * 1024):
        crc = zlib.crc32(b"\0" * 2**20, crc)
    rows = []
    for info, raw in entries:
        n = info.filename
        if n == victim:
            rows.append((n, stream, crc, gb * 2**30))
        else:
            c = zlib.compressobj(9, zlib.DEFLATED, -15)
            rows.append((n, c.compress(raw) + c.flush(), zlib.crc32(raw), len(raw)))
    out, cd = bytearray(), bytearray()
    for n, data, crc_, size in rows:
        name = n.encode()
        cd += struct.pack("<4s4B4HL2L5H2L", b"PK\x01\x02", 20, 3, 20, 0, 0, 8, 0, 33, crc_, len(data), size,
                          len(name), 0, 0, 0, 0, 0o100644 << 16, len(out)) + name
        out += struct.pack("<4s2B4HL2L2H", b"PK\x03\x04", 20, 0, 0, 8, 0, 33, crc_, len(data), size, len(name), 0)
        out += name + data
    return bytes(out + cd + struct.pack("<4s4H2LH", b"PK\x05\x06", 0, 0, len(rows), len(rows), len(cd), len(out), 0))


def over_limit(data: bytes) -> bytes:
    """``data`` padded to just over 1 MB, the smallest limit st.file_uploader takes (a whole number of MB)."""
    return data + b"\0" * (2**20 + 1 - len(data)) if len(data) <= 2**20 else data


def _torch_payload(marker: Path) -> bytes:
    import torch
    from _evil import WritesMarker

    buf = io.BytesIO()
    torch.save({"w": torch.zeros(1), "x": WritesMarker(marker)}, buf)
    return buf.getvalue()


def zoo_cases(agent: bytes, marker: Path) -> list[Case]:
    run = "LunarLander-v3_1/"
    seed = build_zip([(run + "LunarLander-v3.zip", agent), (run + "LunarLander-v3/", b"")])
    cases = [Case("zoo", "seed", "valid", seed, "run.zip", accepted=True)]
    cases += byte_cases("zoo", seed, "run.zip", is_zip=True)
    cases += archive_cases("zoo", seed, "run.zip")
    with_pkl = lambda raw: build_zip([(run + "LunarLander-v3.zip", agent),  # noqa: E731
                                      (run + "LunarLander-v3/vecnormalize.pkl", raw)])
    cases.append(Case("zoo", "pickle_payload", "vecnormalize.pkl", with_pkl(marker_pickle(marker)), "run.zip"))
    cases.append(Case("zoo", "pickle_payload", "config.yml", build_zip(
        [(run + "LunarLander-v3.zip", agent),
         (run + "LunarLander-v3/config.yml", f"!!python/object/apply:builtins.open ['{marker}', 'w']\n".encode())]),
        "run.zip"))
    cases.append(Case("zoo", "pickle_payload", "normalize_eval", build_zip(
        [(run + "LunarLander-v3.zip", agent),
         (run + "LunarLander-v3/config.yml", f"normalize: open('{marker}', 'w')\n".encode())]), "run.zip"))
    cases.append(Case("zoo", "over_size_limit", "zoo", over_limit(seed), "run.zip",
                      patches={"dashboard.session.AGENT_UPLOAD_LIMIT_MB": 1}))
    return cases


def _parquet(table) -> bytes:
    import pyarrow.parquet as pq

    buf = io.BytesIO()
    pq.write_table(table, buf)
    return buf.getvalue()


def dataset_cases(dataset: bytes) -> list[Case]:
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pq.read_table(io.BytesIO(dataset))
    meta = json.loads(table.schema.metadata[b"xrl"])
    cases = [Case("dataset", "seed", "valid", dataset, "data.parquet", accepted=True)]
    cases += byte_cases("dataset", dataset, "data.parquet", is_zip=False)
    with_meta = lambda m: _parquet(table.replace_schema_metadata({b"xrl": m}))  # noqa: E731
    for col in table.schema.names:
        i = table.schema.get_field_index(col)
        cases.append(Case("dataset", "wrong_schema", f"drop[{col}]", _parquet(table.remove_column(i)), "data.parquet"))
        as_text = pa.array([json.dumps(v) for v in table.column(col).to_pylist()], pa.string())
        if table.schema.field(col).type != pa.string():  # policy is a string already
            cases.append(Case("dataset", "wrong_schema", f"string[{col}]",
                              _parquet(table.set_column(i, pa.field(col, pa.string()), as_text)), "data.parquet"))
        if col != "policy":
            nulls = pa.nulls(table.num_rows, table.schema.field(col).type)
            cases.append(Case("dataset", "wrong_schema", f"null[{col}]",
                              _parquet(table.set_column(i, table.schema.field(col), nulls)), "data.parquet"))
    for detail, raw in [("none", None), ("list", b"[1, 2]"), ("not_json", b"{nope"), ("deep", b"[" * 100_000),
                        ("future", json.dumps({**meta, "schema_version": 99}).encode()),
                        ("obs_dim_text", json.dumps({**meta, "obs_dim": "eight"}).encode()),
                        ("pandas_only", None)]:
        if detail in ("none", "pandas_only"):
            t = table.replace_schema_metadata({b"pandas": b'{"index_columns": []}'} if detail == "pandas_only" else {})
            cases.append(Case("dataset", "foreign_metadata", detail, _parquet(t), "data.parquet"))
        else:
            cases.append(Case("dataset", "foreign_metadata", detail, with_meta(raw), "data.parquet"))
    for detail, env in [("another_bundled", "Acrobot-v1"), ("unknown", "NoSuchEnv-v0"), ("not_a_string", 7)]:
        cases.append(Case("dataset", "wrong_env", detail, with_meta(json.dumps({**meta, "env_id": env}).encode()),
                          "data.parquet"))
    rows = table.to_pylist()
    for col in ("observations", "rewards"):
        for name, value in [("nan", float("nan")), ("inf", float("inf")), ("-inf", float("-inf")), ("huge", 1e30)]:
            edited = [dict(r) for r in rows]
            cells = [list(x) if isinstance(x, list) else x for x in edited[0][col]]
            cells[1] = [value] * len(cells[1]) if isinstance(cells[1], list) else value
            edited[0][col] = cells
            t = pa.Table.from_pylist(edited, schema=table.schema)
            cases.append(Case("dataset", "non_finite", f"{col}={name}", _parquet(t), "data.parquet"))
    cases.append(Case("dataset", "wrong_extension", "pickle_as_parquet", b"\x80\x04\x95pickle", "data.parquet"))
    cases.append(Case("dataset", "over_size_limit", "parquet", over_limit(dataset), "data.parquet",
                      patches={"dashboard.session.DATASET_UPLOAD_LIMIT_MB": 1}))
    return cases


def minari_cases(folder: Path) -> list[Case]:
    """``folder``: a Minari export; zipped whole (its data/ inside a top folder)."""
    def zipped(edit=None) -> bytes:
        entries = []
        for p in sorted(folder.rglob("*")):
            rel = "minari/" + p.relative_to(folder).as_posix()
            if p.is_dir():
                continue
            entries.append((rel, p.read_bytes()))
        if edit is not None:
            entries = edit(entries)
        return build_zip(entries)

    seed = zipped()
    cases = [Case("minari", "seed", "valid", seed, "minari.zip", accepted=True)]
    cases += byte_cases("minari", seed, "minari.zip", is_zip=True)
    cases += archive_cases("minari", seed, "minari.zip")
    names = [n for n, _ in zip_entries_plain(seed)]
    for victim in names:
        short = victim.split("/", 1)[1]
        for how, change in [("truncated", lambda r: r[: len(r) // 2]), ("garbage", lambda r: os.urandom(64)),
                            ("empty", lambda r: b"")]:
            cases.append(Case("minari", f"inner_{how}", short, zipped(
                lambda es, v=victim, c=change: [(n, c(r) if n == v else r) for n, r in es]), "minari.zip"))
        cases.append(Case("minari", "inner_removed", short, zipped(
            lambda es, v=victim: [(n, r) for n, r in es if n != v]), "minari.zip"))
    meta_name = next(n for n in names if n.endswith("data/metadata.json"))

    def meta_edit(edit):
        return zipped(lambda es: [(n, json.dumps(edit(json.loads(r))).encode() if n == meta_name else r)
                                  for n, r in es])

    def env_of(spec_text: str, env: str) -> str:
        spec = json.loads(spec_text)
        spec["id"] = env
        return json.dumps(spec)

    cases.append(Case("minari", "wrong_env", "another_bundled",
                      meta_edit(lambda m: {**m, "env_spec": env_of(m["env_spec"], "Acrobot-v1"),
                                           "xrl": {**m["xrl"], "env_id": "Acrobot-v1"}}), "minari.zip"))
    cases.append(Case("minari", "wrong_env", "env_spec_only",
                      meta_edit(lambda m: {**m, "env_spec": env_of(m["env_spec"], "Acrobot-v1")}), "minari.zip"))
    cases.append(Case("minari", "wrong_env", "xrl_only",
                      meta_edit(lambda m: {**m, "xrl": {**m["xrl"], "env_id": "Acrobot-v1"}}), "minari.zip"))
    cases.append(Case("minari", "wrong_env", "no_xrl_entry_env_spec_other",
                      meta_edit(lambda m: {**{k: v for k, v in m.items() if k != "xrl"},
                                           "env_spec": env_of(m["env_spec"], "Acrobot-v1")}), "minari.zip"))
    cases.append(Case("minari", "wrong_env", "entry_point_code", meta_edit(
        lambda m: {**m, "env_spec": json.dumps({**json.loads(m["env_spec"]), "id": "Evil-v0",
                                                 "entry_point": "os:system"})}), "minari.zip"))
    cases.append(Case("minari", "foreign_metadata", "deep_env_spec",
                      meta_edit(lambda m: {**m, "env_spec": "[" * 100_000 + "]" * 100_000}), "minari.zip"))
    cases.append(Case("minari", "foreign_metadata", "deep", zipped(
        lambda es: [(n, b"[" * 100_000 + b"]" * 100_000 if n == meta_name else r) for n, r in es]), "minari.zip"))
    cases.append(Case("minari", "over_size_limit", "minari", over_limit(seed), "minari.zip",
                      patches={"dashboard.session.DATASET_UPLOAD_LIMIT_MB": 1}))
    return cases


def zip_entries_plain(data: bytes) -> list[tuple[str, bytes]]:
    return [(i.filename, raw) for i, raw in zip_entries(data) if not i.filename.endswith("/")]


# Entries the loaders never read, headers zipfile ignores (it takes the method from the central directory),
# and pickled entries the agent loader replaces by constants unread: a mutation there changes nothing read.
UNREAD = ("_stable_baselines3_version", "system_info.txt", "extra.pkl", "clip_range", "lr_schedule",
          "exploration_schedule")


def _benign(case: Case, seed_data: bytes) -> bool:
    if case.id == "dataset-wrong_schema-drop[policy]":
        return True  # an optional column: read as "unknown" (docs/SECURITY.md)
    # A zip's structure is checked whole and every entry read within its bounds, unread ones too: a flipped
    # header byte or a torn stream anywhere is refused. Only pickles never unpickled are left alone.
    if case.cls == "pickle_payload" and any(u in case.detail for u in UNREAD):
        return True
    if case.seed == "dataset" and case.cls == "flipped_header":
        import pyarrow.parquet as pq

        try:  # a flip inside a footer value no reader uses (ARROW:schema): the same table and metadata
            a, b = pq.read_table(io.BytesIO(seed_data)), pq.read_table(io.BytesIO(case.data))
            return a.equals(b) and a.schema.metadata == b.schema.metadata
        except Exception:  # noqa: BLE001
            return False
    return False


def select(cases: list[Case]) -> list[Case]:
    """The default run: every seed, then the first case of every (seed, class). XRL_HOSTILE_FULL=1: all of them."""
    if FULL:
        return cases
    seen, out = set(), []
    for c in cases:
        if (c.seed, c.cls) not in seen:
            seen.add((c.seed, c.cls))
            out.append(c)
    return out


# -- the page ----------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def seeds(tiny_run, tmp_path_factory):
    root = tmp_path_factory.mktemp("upload_seeds")
    run = tiny_run(ENV)
    out = {"marker": root / "pwned", "agent": Path(run.agent_path).read_bytes(),
           "dataset": Path(run.frozen_dataset).read_bytes(), "minari": None}
    try:
        import minari  # noqa: F401
        import h5py  # noqa: F401
    except ImportError:
        return out
    from xrl_core.data.dataset import Dataset, load_dataset
    from xrl_core.data.minari_io import export_minari

    ds = load_dataset(run.frozen_dataset)
    out["minari"] = export_minari(Dataset(ds.env_id, ds.trajectories[:2], kind=ds.kind), root / "minari-export")
    return out


@pytest.fixture(scope="module")
def all_cases(seeds) -> list[Case]:
    cases = agent_cases(seeds["agent"], seeds["marker"]) + zoo_cases(seeds["agent"], seeds["marker"])
    cases += dataset_cases(seeds["dataset"])
    if seeds["minari"] is not None:
        cases += minari_cases(seeds["minari"])
    for c in cases:
        c.benign = _benign(c, seeds["dataset"])
    return cases


def open_page() -> AppTest:
    at = AppTest.from_file(APP, default_timeout=120).run()
    at.switch_page("views/bring_your_own.py").run()
    assert not at.exception, [e.value for e in at.exception]
    assert at.selectbox(key="byo_env").value == ENV
    return at


# What the error of a class says; the byte-level classes may be refused by any reader, in its words.
EXPECTED = {
    "path_traversal": r"climbs out|absolute or Windows|twice|NUL byte",
    "special_entry": r"symlink or special file",
    "duplicate": r"twice",
    "many_entries": r"entries, more than",
    "zip_bomb": r"inflates to more than|declared size",
    "zip_bomb_real": r"inflates to more than|declares",
    "deep_nesting": r"nests folders",
    "encrypted": r"encrypted",
    "over_size_limit": r"MB; the limit here is 1 MB",
    "wrong_env": r"Acrobot-v1|NoSuchEnv|names two envs|env",
}


def _unescaped(text: str) -> str:
    return re.sub(r"\\(.)", r"\1", text)


def _folder_state(at: AppTest) -> set[str]:
    d = at.session_state["_session_dir"] if "_session_dir" in at.session_state else None
    if d is None or not Path(d).is_dir():
        return set()
    return {p.relative_to(d).as_posix() for p in Path(d).rglob("*")} - {".lock", ".session"}  # the folder's own


def drive(at: AppTest, case: Case, monkeypatch) -> None:
    """Upload ``case`` to its uploader (the other one emptied), rerun the page, and check what the user sees."""
    import importlib

    for target, value in case.patches.items():
        module, attr = target.rsplit(".", 1)
        monkeypatch.setattr(importlib.import_module(module), attr, value)
    for key in ("byo_agent", "byo_dataset"):
        at.file_uploader(key=key).set_value(None)
    at.run()
    before = _folder_state(at)
    agents_before = dict(at.session_state["byo_agents"]) if "byo_agents" in at.session_state else {}
    at.file_uploader(key=case.uploader).upload(case.filename, case.data, "application/octet-stream")
    at.run()
    what = case.id
    assert not at.exception, (what, [e.value[:500] for e in at.exception])
    assert {w.key for w in at.file_uploader} == {"byo_agent", "byo_dataset"}, (
        what, "the page stopped before its uploaders", [t.value for t in at.title], [e.value[:300] for e in at.error])
    errors = [_unescaped(e.value) for e in at.error]
    if case.accepted or (case.benign and not errors):
        assert not errors, (what, errors)
        return
    assert len(errors) == 1, (what, errors)
    message = errors[0].strip()
    assert "\n" not in message and len(message) <= MAX_ERROR, (what, message[:600])
    assert "Traceback" not in message and "xrl-dashboard-" not in message, (what, message[:300])
    assert case.filename in message, (what, message)  # the file as the user named it, not a server path
    if case.cls in EXPECTED:  # refused by the guard of its class, not by luck further on
        assert re.search(EXPECTED[case.cls], message), (what, EXPECTED[case.cls], message)
    assert any(c.value.startswith("Hint:") for c in at.caption), (what, "no hint (the fix) under the error")
    after = _folder_state(at)
    assert after == before, (what, "left behind in the upload folder", sorted(after - before))
    now = dict(at.session_state["byo_agents"]) if "byo_agents" in at.session_state else {}
    assert now == agents_before, (what, "a refused agent was kept for the session")


def _ids(cases):
    return [c.id for c in cases]


def test_every_generated_hostile_upload(all_cases, seeds, monkeypatch, record_property):
    """One AppTest session takes every case in turn, as one user uploading file after file would (a new
    session after a case that broke the page, so one failure does not hide the others)."""
    chosen = select(all_cases)
    record_property("cases", len(chosen))
    failures = []
    page = open_page()
    for case in chosen:
        with monkeypatch.context() as mp:
            try:
                drive(page, case, mp)
            except Exception as exc:  # noqa: BLE001 - every case is reported, not only the first
                failures.append(f"{case.id}: {type(exc).__name__}: {str(exc)[:700]}")
                page = open_page()
        assert not seeds["marker"].exists(), (case.id, "code from the uploaded file ran")
    print(f"{len(chosen)} of {len(all_cases)} generated cases run")
    assert not failures, "\n".join(failures)


def test_an_agent_entry_is_read_in_blocks_up_to_its_declared_size(tmp_path):
    """A 300 KB entry declaring 10 bytes was inflated whole in one call (650 MB) before its CRC failed:
    the agent loader now inflates in blocks of at most 1 MB, and stops one byte past the declared size."""
    import tracemalloc

    from xrl_core.agents import agent_zip
    from xrl_core.foundations.errors import AgentLoadError

    path = tmp_path / "bomb.zip"
    path.write_bytes(set_sizes(build_zip([("data", b"\0" * (64 * 2**20))]), "data", 10))
    tracemalloc.start()
    try:
        with pytest.raises(AgentLoadError, match="cannot be read.*inflates to more than the 10 bytes"), \
                zipfile.ZipFile(path) as zf:
            agent_zip._read_entry(zf, "data", path)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 8 * 2**20, peak  # zf.read() would hold the whole 64 MB


def test_every_directory_and_local_header_disagreement_is_refused_by_the_readers(all_cases, tmp_path):
    """Every ``cd_local_*`` case (all of them, by default too; the page test above takes one per class), straight
    to the core readers: the agent loader (CLI and dashboard) for agent zips, extract_zip for Zoo and Minari
    zips. Each is one line naming what disagrees; nothing is unpacked."""
    from xrl_core.agents import agent_zip
    from xrl_core.explain import uploads
    from xrl_core.foundations.errors import AgentLoadError

    cases = [c for c in all_cases if c.cls.startswith("cd_local_")]
    fields = {c.cls[len("cd_local_"):] for c in cases}
    assert fields == set(CD_LOCAL_FIELDS) | {"offset"}, fields
    accepted = []
    for i, case in enumerate(cases):
        path = tmp_path / f"{i}.zip"
        path.write_bytes(case.data)
        try:
            if case.seed == "agent":
                agent_zip.read_zip_data(path)
                agent_zip.verified_copy(path)
            else:
                uploads.extract_zip(path, tmp_path / f"{i}.d", what=repr(case.filename))
        except (AgentLoadError, uploads.ArchiveError) as exc:
            text = str(exc)
            assert "\n" not in text and len(text) <= MAX_ERROR and "Traceback" not in text, (case.id, text)
            assert not (tmp_path / f"{i}.d").exists(), (case.id, "unpacked though refused")
            continue
        accepted.append(case.id)
    print(f"{len(cases)} directory/local-header disagreements refused")
    assert not accepted, accepted
