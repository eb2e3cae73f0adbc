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
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from xrl_core.agents.kinds import ALGORITHMS
from xrl_core.foundations import bounded_zip
from xrl_core.foundations.errors import DatasetError
from xrl_core.foundations.io import atomic_path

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


# Bounds checked before anything is read or allocated: the meta entry, and every array's declared size
# (a .npy header can declare any shape; the bytes it needs must be in the file, and all of them under this).
MAX_META_BYTES = 16 * 1024 * 1024
MAX_CHECKPOINT_BYTES = 2 * 1024 * 1024 * 1024
MAX_PARAMS = 10_000  # parameters per checkpoint
MAX_DIMS = 8


def _is_int(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _check_meta(path: Path, meta: dict) -> None:
    """Refuse a meta entry whose fields are not what ``save_checkpoints`` writes, naming the field."""
    def bad(field: str, what: str):
        value = repr(meta.get(field))
        raise CheckpointError(f"{path}: its {field} {value[:60]}{'...' if len(value) > 60 else ''} is not {what};"
                              " the file is corrupt or hand-edited: copy it again from the training run")

    for field in ("env_id", "algorithm", "run_id"):
        if not isinstance(meta.get(field), str) or not meta[field]:
            bad(field, "a name")

    if meta["algorithm"] not in ALGORITHMS:
        bad("algorithm", f"one of {', '.join(ALGORITHMS.names())}")
    ids, timesteps = meta.get("ids"), meta.get("timesteps")
    if not isinstance(ids, list) or not ids or not all(_is_int(i) and 0 <= i < 2**53 for i in ids) \
            or len(set(ids)) != len(ids):
        bad("ids", "a list of distinct checkpoint ids (non-negative integers)")
    if not isinstance(timesteps, list) or len(timesteps) != len(ids) \
            or not all(_is_int(t) and 0 <= t < 2**53 for t in timesteps):
        bad("timesteps", f"a list of {len(ids)} non-negative integers (one per checkpoint id)")
    params = meta.get("params")
    if params == {}:
        raise CheckpointError(f"{path}: its meta names no parameters, so its checkpoints hold no weights; the file is"
                              " corrupt or hand-edited: copy it again from the training run")
    if not isinstance(params, dict) or len(params) > MAX_PARAMS or not all(
            isinstance(k, str) and k and isinstance(v, list) and len(v) <= MAX_DIMS
            and all(_is_int(x) and 0 <= x < 2**31 for x in v) for k, v in params.items()):
        bad("params", "a mapping of parameter names to shapes (lists of non-negative integers)")
    sha = meta.get("sha256")
    if not isinstance(sha, dict) or set(sha) != {str(i) for i in ids} or not all(
            isinstance(v, str) and len(v) == 64 and all(c in "0123456789abcdef" for c in v) for v in sha.values()):
        bad("sha256", "one hex checksum per checkpoint id")


def _read_member(zf: zipfile.ZipFile, member: str, shape: list[int], where: str) -> np.ndarray:
    """One float32 array of ``shape``; its header checked before a byte of it is read (no pickles, no
    allocation beyond what the file holds)."""
    with zf.open(member) as f:
        version = np.lib.format.read_magic(f)
        if version not in ((1, 0), (2, 0), (3, 0)):
            raise ValueError(f"npy version {version}")
        header = np.lib.format.read_array_header_1_0(f) if version == (1, 0) \
            else np.lib.format.read_array_header_2_0(f)
        got_shape, fortran, dtype = header
        if list(got_shape) != list(shape):
            raise CheckpointError(f"{where} has shape {list(got_shape)}, its meta says {list(shape)}; the file is corrupt")
        if dtype != np.dtype(np.float32):
            raise CheckpointError(f"{where} is of the wrong dtype ({dtype}, not float32); the file is corrupt or was not"
                                  " written by `xrl train`")
        count = int(np.prod(shape, dtype=np.int64))
        raw = f.read(count * 4)
        if len(raw) != count * 4:
            raise EOFError(f"{where} is cut short")
    return np.frombuffer(raw, dtype=np.float32).reshape(shape, order="F" if fortran else "C").copy()


def _read_states(path: Path, meta: dict) -> dict[int, dict[str, np.ndarray]]:
    corrupt = f"{path}: the checkpoints could not be read whole; the file is corrupt: copy it again from the training run"
    _check_meta(path, meta)
    ids = [int(i) for i in meta["ids"]]
    params = {str(k): [int(x) for x in v] for k, v in meta["params"].items()}
    per_checkpoint = sum(4 * int(np.prod(s, dtype=np.int64)) for s in params.values())
    if per_checkpoint * len(ids) > MAX_CHECKPOINT_BYTES:
        raise CheckpointError(f"{path}: its meta names {len(ids)} checkpoints of {per_checkpoint} bytes each, more than"
                              f" the {MAX_CHECKPOINT_BYTES // 2**30} GiB xrl reads; this is not a training run's file")
    states: dict[int, dict[str, np.ndarray]] = {}
    try:
        with zipfile.ZipFile(path) as zf:
            names = set(zf.namelist())
            if len(ids) * len(params) + 1 != len(names):
                raise CheckpointError(f"{path} holds {len(names) - 1} arrays, but its meta names {len(ids)} checkpoints"
                                      f" of {len(params)} parameters; the file is corrupt or hand-edited: copy it again"
                                      " from the training run")
            expected = {f"{META_ENTRY}.npy"} | {f"c{i}/{name}.npy" for i in ids for name in params}
            extra = sorted(names - expected)
            if extra:
                raise CheckpointError(f"{path} holds {len(extra)} entries its meta does not name (e.g. {extra[0][:80]!r});"
                                      " the file is corrupt or hand-edited: copy it again from the training run")
            missing = sorted(expected - names)
            if missing:
                raise CheckpointError(f"{path} lacks {missing[0][:-4]!r} (and {len(missing) - 1} more) that its meta"
                                      " names; the file is corrupt: copy it again from the training run")
            for i in ids:
                for name, shape in params.items():
                    info = zf.getinfo(f"c{i}/{name}.npy")
                    if info.file_size > 4 * int(np.prod(shape, dtype=np.int64)) + 64 * 1024:
                        raise CheckpointError(f"{path}: checkpoint {i}'s {name} inflates to {info.file_size} bytes, more"
                                              f" than its shape {shape} needs; the file is corrupt")
                    states.setdefault(i, {})[name] = _read_member(zf, f"c{i}/{name}.npy", shape,
                                                                  f"{path}: checkpoint {i}'s parameter {name}")
    except CheckpointError:
        raise
    except (KeyError, ValueError, TypeError, AttributeError, OSError, EOFError, zipfile.BadZipFile,
            zlib.error) as exc:
        raise CheckpointError(f"{corrupt} ({type(exc).__name__})") from None
    for i, state in states.items():
        bad = next((name for name, value in state.items() if not np.isfinite(value).all()), None)
        if bad is not None:
            raise CheckpointError(f"{path}: checkpoint {i}'s parameter {bad} holds NaN or infinite values; no policy"
                                  " acts with those: the file is corrupt or hand-edited, copy it again from the training run")
        if weights_sha256(state) != str(meta["sha256"][str(i)]):
            raise CheckpointError(f"{path}: checkpoint {i} does not match its checksum; the file is corrupt:"
                                  " copy it again from the training run")
    return states


def acting_shapes(policy) -> dict[str, tuple[int, ...]]:
    """The names and shapes of what :func:`policy_state` takes from ``policy`` (without copying weights)."""
    return {k: tuple(v.shape) for k, v in policy.state_dict().items() if not k.startswith(CRITIC_PREFIXES)}


def check_policy(store: CheckpointStore, policy, agent_name: str = "the agent") -> None:
    """Refuse checkpoints that do not hold exactly the acting parameters of ``policy``, each of its shape:
    a checkpoint lacking one would leave the loaded agent's weight in place while the output names the
    checkpoint."""
    want = acting_shapes(policy)
    have = {k: tuple(v) for k, v in store.meta["params"].items()}
    fix = f"pass the agent of the run that wrote them (--agent) or that run's own {FILE_NAME} (--checkpoints FILE)"
    def more(names: list) -> str:
        return f" (and {len(names) - 1} more)" if len(names) > 1 else ""

    missing = [k for k in want if k not in have]
    if missing:
        raise CheckpointError(f"{store.path} lacks the parameter {missing[0]}{more(missing)} that {agent_name}'s"
                              f" policy has, so its checkpoints cannot be played; {fix}")
    extra = [k for k in have if k not in want]
    if extra:
        raise CheckpointError(f"{store.path} has the parameter {extra[0]}{more(extra)} that {agent_name}'s policy"
                              f" lacks; {fix}")
    wrong = [k for k in want if have[k] != want[k]]
    if wrong:
        k = wrong[0]
        raise CheckpointError(f"{store.path}: its parameter {k} is of shape {list(have[k])}, {agent_name}'s is"
                              f" {list(want[k])}; {fix}")


def _check_structure(path: Path) -> None:
    """The npz's zip structure checked whole (:func:`xrl_core.foundations.bounded_zip.read_directory`: directory records
    against local headers), so zipfile reads the entries the checks below see; a file that is no zip at all is
    left to the reader, which says so."""
    try:
        with open(path, "rb") as f:
            if f.read(4) != b"PK\x03\x04":
                return
            bounded_zip.read_directory(f, max_entries=10_000_000)
    except bounded_zip.ZipStructureError as exc:
        raise CheckpointError(f"{path} is a truncated or corrupt checkpoint file: it {exc}; copy it again from the"
                              " training run") from None
    except OSError:
        return


def open_checkpoints(path: str | os.PathLike, env_id: str | None = None, run_id: str | None = None) -> CheckpointStore:
    """Open and check a checkpoint file (format, env, run); refuse anything else whole."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint file {path} does not exist; pass the run's checkpoints.npz with"
                              " --checkpoints FILE, or branch with the loaded agent (--policy final)")
    _check_structure(path)
    try:
        with zipfile.ZipFile(path) as zf:
            info = zf.getinfo(f"{META_ENTRY}.npy")
            if info.file_size > MAX_META_BYTES:
                raise CheckpointError(f"{path}: its meta entry inflates to {info.file_size} bytes; an xrl checkpoint"
                                      " file's is a few kilobytes: this is not one")
            with zf.open(info) as f:
                version = np.lib.format.read_magic(f)
                shape, _, dtype = (np.lib.format.read_array_header_1_0(f) if version == (1, 0)
                                   else np.lib.format.read_array_header_2_0(f))
                if dtype != np.dtype(np.uint8) or len(shape) != 1:
                    raise ValueError("the meta entry is not bytes")
                meta = json.loads(f.read(MAX_META_BYTES).decode())
    except CheckpointError:
        raise
    except Exception as exc:  # not a zip, no meta entry, a pickled entry, bad JSON
        raise CheckpointError(f"{path} is not an xrl checkpoint file ({type(exc).__name__}); pass the"
                              f" {FILE_NAME} written by `xrl train`") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise CheckpointError(f"{path} is not an xrl checkpoint file; pass the {FILE_NAME} written by `xrl train`")
    if not _is_int(meta.get("version")) or meta["version"] < 1:
        raise CheckpointError(f"{path}: its format version {str(meta.get('version'))[:40]!r} is not a version number;"
                              " the file is corrupt: copy it again from the training run")
    if meta["version"] > VERSION:
        raise CheckpointError(f"{path} uses checkpoint format version {meta.get('version')}, newer than this xrl"
                              f" reads ({VERSION}); upgrade xrl")
    if env_id is not None and meta.get("env_id") != env_id:
        raise CheckpointError(f"{path} holds checkpoints of {meta.get('env_id')}, not {env_id}; pass the"
                              " checkpoints of the run that recorded the dataset")
    if run_id is not None and meta.get("run_id") != run_id:
        raise CheckpointError(f"{path} belongs to training run {meta.get('run_id')}, but the dataset was recorded"
                              f" by run {run_id}; pass that run's {FILE_NAME} (--checkpoints FILE)")
    return CheckpointStore(path=path, meta=meta, states=_read_states(path, meta))
