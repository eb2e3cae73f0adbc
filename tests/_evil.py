"""Hostile inputs for the hardening tests: SB3 zips whose pickles would write a marker file, broken
datasets, corrupted pages, recorded episodes that no longer replay."""

from __future__ import annotations

import base64
import io
import json
import pickle
import zipfile
from pathlib import Path


class WritesMarker:
    """Unpickling this opens ``path`` for writing, which creates it: proof that code ran."""

    def __init__(self, path: Path) -> None:
        self.path = str(path)

    def __reduce__(self):
        return (open, (self.path, "w"))


def marker_pickle(marker: Path) -> bytes:
    return pickle.dumps(WritesMarker(marker))


def rewrite_zip(src: Path, dst: Path, data_edit=None, extra: dict[str, bytes] | None = None) -> Path:
    """A copy of the SB3 zip ``src`` with its JSON ``data`` passed through ``data_edit`` and entries added."""
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w") as zout:
        for item in zin.infolist():
            raw = zin.read(item.filename)
            if item.filename == "data" and data_edit is not None:
                data = json.loads(raw)
                data_edit(data)
                raw = json.dumps(data).encode()
            if extra and item.filename in extra:
                raw = extra.pop(item.filename)
            zout.writestr(item, raw)
        for name, raw in (extra or {}).items():
            zout.writestr(name, raw)
    return dst


def evil_zip(src: Path, dst: Path, marker: Path, entry: str = "observation_space") -> Path:
    """``src`` with the pickled ``entry`` replaced by one that writes ``marker`` when unpickled."""

    def edit(data):
        data[entry] = {":type:": "<class 'object'>", ":serialized:": base64.b64encode(marker_pickle(marker)).decode()}

    return rewrite_zip(src, dst, edit)


def evil_weights_zip(src: Path, dst: Path, marker: Path) -> Path:
    """``src`` whose ``policy.pth`` holds the marker-writing object next to the weights."""
    import torch

    buf = io.BytesIO()
    torch.save({"w": torch.zeros(1), "x": WritesMarker(marker)}, buf)
    return rewrite_zip(src, dst, extra={"policy.pth": buf.getvalue()})


# -- hostile datasets ---------------------------------------------------------------------------------
def edit_dataset(src: Path, dst: Path, edit=None, meta_edit=None, raw_meta: bytes | None = None) -> Path:
    """A copy of the xrl dataset ``src`` with its rows (a list of dicts) passed through ``edit`` and its
    metadata through ``meta_edit`` (or replaced by ``raw_meta`` bytes), written as plain Parquet so
    nothing on the write side checks it."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pq.read_table(src)
    meta = json.loads(table.schema.metadata[b"xrl"])
    rows = table.to_pylist()
    if edit is not None:
        rows = edit(rows)
    if meta_edit is not None:
        meta = meta_edit(meta)
    out = pa.Table.from_pylist(rows, schema=table.schema) if rows else table.schema.empty_table()
    out = out.replace_schema_metadata({b"xrl": raw_meta if raw_meta is not None else json.dumps(meta).encode()})
    pq.write_table(out, dst)
    return dst


def at_step(column: str, t: int, value, episode: int = 0):
    """An ``edit`` that sets ``column[t]`` (a whole row for observations/continuous actions) of one episode."""

    def edit(rows):
        row = rows[episode][column]
        row[t] = value if not isinstance(row[t], list) or isinstance(value, list) else [value] * len(row[t])
        if column == "rewards":
            rows[episode]["return"] = float(sum(row))
        return rows

    return edit


def bad_datasets(src: Path, folder: Path, continuous: bool) -> dict[str, Path]:
    """Every kind of dataset the probe found accepted, or crashing a command, each as a file."""
    nan, inf = float("nan"), float("inf")
    cases = {
        "nan_observation": at_step("observations", 1, nan),
        "inf_observation": at_step("observations", 1, inf),
        "huge_observation": at_step("observations", 1, 1e30),
        "nan_reward": at_step("rewards", 0, nan),
        "inf_reward": at_step("rewards", 0, inf),
        "no_rows": lambda rows: [],
        "negative_seed": lambda rows: [{**rows[0], "seed": -5}, *rows[1:]],
    }
    if continuous:
        cases.update({
            "nan_action": at_step("actions", 0, [nan, 0.0]),
            "out_of_space_action": at_step("actions", 0, [5.0, 0.0]),
            "ragged_actions": at_step("actions", 0, [0.5]),
        })
    else:
        cases["out_of_range_action"] = at_step("actions", 0, 7)
    out = {name: edit_dataset(src, folder / f"{name}.parquet", edit) for name, edit in cases.items()}
    out["metadata_list"] = edit_dataset(src, folder / "metadata_list.parquet", raw_meta=b"[1, 2]")
    out["metadata_not_json"] = edit_dataset(src, folder / "metadata_not_json.parquet", raw_meta=b"{nope")
    out["metadata_future"] = edit_dataset(src, folder / "metadata_future.parquet",
                                          meta_edit=lambda m: {**m, "schema_version": 99})
    out["metadata_obs_dim_text"] = edit_dataset(src, folder / "metadata_obs_dim_text.parquet",
                                                meta_edit=lambda m: {**m, "obs_dim": "eight"})
    (folder / "garbage.parquet").write_bytes(b"PAR1" + bytes(range(256)) * 4 + b"PAR1")
    out["garbage"] = folder / "garbage.parquet"
    (folder / "empty.parquet").write_bytes(b"")
    out["empty"] = folder / "empty.parquet"
    (folder / "pickle.parquet").write_bytes(pickle.dumps({"not": "parquet"}))
    out["pickle"] = folder / "pickle.parquet"
    return out


def flipped_pages(path: Path, width: int = 16, stride: int = 97):
    """Write ``path`` again with ``width`` bytes XOR-flipped, at every ``stride``-th offset of its data
    pages (before the Parquet footer), yielding after each write; the good bytes are back at the end."""
    good = path.read_bytes()
    footer = int.from_bytes(good[-8:-4], "little") + 8
    try:
        for start in range(4, len(good) - footer - width, stride):
            bad = bytearray(good)
            for i in range(start, start + width):
                bad[i] ^= 0x5A
            path.write_bytes(bytes(bad))
            yield start
    finally:
        path.write_bytes(good)


def nudged(traj, step: int, column: int = 0, by: float = 1e-3):
    """``traj`` with one recorded observation moved a little: an episode that no longer replays there."""
    import dataclasses

    obs = traj.observations.copy()
    obs[step, column] += by
    return dataclasses.replace(traj, observations=obs)
