"""Hostile files for the hardening tests: SB3 zips whose pickles would write a marker file."""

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
