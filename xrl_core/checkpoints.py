"""Policy checkpoints of a training run: the weights that played each recorded episode.

One file per run, ``checkpoints.npz`` beside ``training.parquet``: a plain NumPy archive (no
pickles; read with ``allow_pickle=False``) holding

- ``__meta__``: UTF-8 JSON ``{"format": "xrl-checkpoints", "version": 1, "env_id", "algorithm",
  "run_id", "ids": [...], "timesteps": [...], "params": {name: shape}, "sha256": {id: hex}}``;
- ``c<id>/<param>``: one float32 array per parameter of the acting policy (``policy.state_dict()``
  without the critic, which acting does not need) for every checkpoint id.

A checkpoint id is the index of the training rollout whose weights it holds (the weights are
fixed while a rollout is collected, so they are exactly the policy that played its steps).
A dataset names its run (``run_id``) in its metadata and, per episode, the checkpoint ids that
played it (``checkpoint_ids``, from step ``checkpoint_starts``). Only the checkpoints some
recorded episode needs are written.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from xrl_core.errors import DatasetError
from xrl_core.io import atomic_path

FORMAT = "xrl-checkpoints"
VERSION = 1
META_ENTRY = "__meta__"
FILE_NAME = "checkpoints.npz"


class CheckpointError(DatasetError):
    """A checkpoint file that is missing, corrupt or does not belong to the dataset."""


def weights_sha256(state: dict[str, np.ndarray]) -> str:
    h = hashlib.sha256()
    for name in sorted(state):
        h.update(name.encode())
        h.update(np.ascontiguousarray(state[name], dtype=np.float32).tobytes())
    return h.hexdigest()


# Parameters of the critic: acting needs none of them, so checkpoints leave them out (half the size).
CRITIC_PREFIXES = ("mlp_extractor.value_net.", "value_net.", "vf_features_extractor.")


def policy_state(policy) -> dict[str, np.ndarray]:
    """A numpy copy of the acting part of an SB3 policy's weights (the critic left out)."""
    return {k: v.detach().cpu().numpy().astype(np.float32, copy=True) for k, v in policy.state_dict().items()
            if not k.startswith(CRITIC_PREFIXES)}


def save_checkpoints(path: str | os.PathLike, env_id: str, algorithm: str, run_id: str,
                     checkpoints: dict[int, tuple[int, dict[str, np.ndarray]]]) -> Path:
    """Write ``{id: (timestep, state)}`` atomically; returns the path."""
    if not checkpoints:
        raise ValueError("no checkpoints to write")
    ids = sorted(int(i) for i in checkpoints)
    first = checkpoints[ids[0]][1]
    meta = {
        "format": FORMAT, "version": VERSION, "env_id": env_id, "algorithm": algorithm, "run_id": run_id,
        "ids": ids, "timesteps": [int(checkpoints[i][0]) for i in ids],
        "params": {k: list(v.shape) for k, v in first.items()},
        "sha256": {str(i): weights_sha256(checkpoints[i][1]) for i in ids},
    }
    arrays = {META_ENTRY: np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)}
    for i in ids:
        for name, value in checkpoints[i][1].items():
            arrays[f"c{i}/{name}"] = np.asarray(value, dtype=np.float32)
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    with atomic_path(path) as tmp:
        tmp.write_bytes(buf.getvalue())
    return Path(path)


@dataclass
class CheckpointStore:
    """A loaded ``checkpoints.npz``: every checkpoint read and checked against its checksum on open."""

    path: Path
    meta: dict
    states: dict[int, dict[str, np.ndarray]]

    @property
    def run_id(self) -> str:
        return str(self.meta["run_id"])

    @property
    def ids(self) -> list[int]:
        return [int(i) for i in self.meta["ids"]]

    def timestep(self, ckpt_id: int) -> int:
        return int(self.meta["timesteps"][self.ids.index(int(ckpt_id))])

    def sha256(self, ckpt_id: int) -> str:
        return str(self.meta["sha256"][str(int(ckpt_id))])

    def state(self, ckpt_id: int) -> dict[str, np.ndarray]:
        if int(ckpt_id) not in self.states:
            raise CheckpointError(f"{self.path} has no checkpoint {ckpt_id} (it holds {len(self.ids)});"
                                  " it belongs to another run: pass the run's own checkpoints.npz")
        return self.states[int(ckpt_id)]


def _read_states(path: Path, meta: dict) -> dict[int, dict[str, np.ndarray]]:
    corrupt = f"{path}: the checkpoints could not be read whole; the file is corrupt: copy it again from the training run"
    try:
        ids = [int(i) for i in meta["ids"]]
        params = {str(k): [int(x) for x in v] for k, v in meta["params"].items()}
        if len(meta["timesteps"]) != len(ids) or set(meta["sha256"]) != {str(i) for i in ids}:
            raise ValueError("ids, timesteps and checksums disagree")
        states = {}
        with np.load(path, allow_pickle=False) as z:
            for i in ids:
                states[i] = {name: np.array(z[f"c{i}/{name}"]) for name in params}
    except (KeyError, ValueError, TypeError, AttributeError, OSError, EOFError, zipfile.BadZipFile) as exc:
        raise CheckpointError(f"{corrupt} ({type(exc).__name__})") from None
    for i, state in states.items():
        if any(list(state[name].shape) != shape or state[name].dtype != np.float32 for name, shape in params.items()):
            raise CheckpointError(f"{path}: checkpoint {i} has parameters of the wrong shape; the file is corrupt")
        if weights_sha256(state) != str(meta["sha256"][str(i)]):
            raise CheckpointError(f"{path}: checkpoint {i} does not match its checksum; the file is corrupt:"
                                  " copy it again from the training run")
    return states


def open_checkpoints(path: str | os.PathLike, env_id: str | None = None, run_id: str | None = None) -> CheckpointStore:
    """Open and check a checkpoint file (format, env, run); refuse anything else whole."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint file {path} does not exist; pass the run's checkpoints.npz with"
                              " --checkpoints FILE, or branch with the loaded agent (--policy final)")
    try:
        with np.load(path, allow_pickle=False) as z:
            meta = json.loads(bytes(z[META_ENTRY]).decode())
    except Exception as exc:  # not a zip, no meta entry, a pickled entry, bad JSON
        raise CheckpointError(f"{path} is not an xrl checkpoint file ({type(exc).__name__}); pass the"
                              f" {FILE_NAME} written by `xrl train`") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise CheckpointError(f"{path} is not an xrl checkpoint file; pass the {FILE_NAME} written by `xrl train`")
    if not isinstance(meta.get("version"), int) or meta["version"] > VERSION:
        raise CheckpointError(f"{path} uses checkpoint format version {meta.get('version')}, newer than this xrl"
                              f" reads ({VERSION}); upgrade xrl")
    if env_id is not None and meta.get("env_id") != env_id:
        raise CheckpointError(f"{path} holds checkpoints of {meta.get('env_id')}, not {env_id}; pass the"
                              " checkpoints of the run that recorded the dataset")
    if run_id is not None and meta.get("run_id") != run_id:
        raise CheckpointError(f"{path} belongs to training run {meta.get('run_id')}, but the dataset was recorded"
                              f" by run {run_id}; pass that run's {FILE_NAME} (--checkpoints FILE)")
    return CheckpointStore(path=path, meta=meta, states=_read_states(path, meta))
