"""The Parquet codec of datasets (schema in :mod:`xrl_core.data.dataset`): atomic writes with page checksums, reads that refuse a foreign, corrupt or future file whole."""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from xrl_core.data.dataset.checks import (
    check_arrow_schema,
    check_arrow_values,
    check_episode_scalars,
    check_values,
    env_space_facts,
    get_env_obs_dim,
)
from xrl_core.data.dataset.container import Dataset, library_versions
from xrl_core.data.trajectory import Trajectory
from xrl_core.envs.spec import get_env_spec
from xrl_core.foundations.bounded_json import JSONBoundError, loads as bounded_loads
from xrl_core.foundations.errors import DatasetError
from xrl_core.foundations.io import atomic_path, check_writable

SCHEMA_VERSION = 3  # the newest this reads; a file is written as version 2 when it can be (every seed known)


SEEDLESS_VERSION = 3  # the first version whose seed column may be null (an episode imported without its seed)


METADATA_KEY = b"xrl"


COLUMNS = (
    "episode_id",
    "seed",
    "observations",
    "actions",
    "rewards",
    "terminated",
    "truncated",
    "return",
    "length",
    "collected_at_timestep",
)


def _nested_float_lists(arrays: Sequence[np.ndarray], dtype):
    inner_dim = arrays[0].shape[1] if arrays and arrays[0].ndim == 2 else None
    offsets = np.zeros(len(arrays) + 1, dtype=np.int32)
    offsets[1:] = np.cumsum([len(a) for a in arrays])
    if inner_dim is None:
        flat = np.concatenate(arrays).astype(dtype) if arrays else np.zeros(0, dtype)
        return pa.ListArray.from_arrays(pa.array(offsets), pa.array(flat))
    flat = np.concatenate(arrays).astype(dtype) if arrays else np.zeros((0, 1), dtype)
    rows = pa.FixedSizeListArray.from_arrays(pa.array(flat.reshape(-1)), inner_dim)
    # Plain list<list<>> for readers that do not know fixed-size lists.
    rows = rows.cast(pa.list_(pa.from_numpy_dtype(np.dtype(dtype))))
    return pa.ListArray.from_arrays(pa.array(offsets), rows)


# Steps per row group: a few MB of observations per group, so streaming holds little, while the
# bundled datasets (~100k-500k steps) keep only a handful of groups.
ROW_GROUP_STEPS = 65536


def row_group_bounds(lengths: Sequence[int], steps: int | None = None) -> list[tuple[int, int]]:
    """Episode ranges [start, stop) of the row groups: each closes once it holds ``steps`` observation
    rows (default :data:`ROW_GROUP_STEPS`)."""
    steps = ROW_GROUP_STEPS if steps is None else steps
    bounds, start, held = [], 0, 0
    for i, length in enumerate(lengths):
        held += int(length) + 1
        if held >= steps:
            bounds.append((start, i + 1))
            start, held = i + 1, 0
    if start < len(lengths):
        bounds.append((start, len(lengths)))
    return bounds


def save_dataset(dataset: Dataset, path: str | os.PathLike) -> Path:
    """Write ``dataset`` to ``path`` atomically (temp file, then rename)."""
    spec = get_env_spec(dataset.env_id)
    path = check_writable(path)
    trajs = dataset.trajectories
    if not trajs:
        raise DatasetError("refusing to write an empty dataset: collect at least one episode")
    obs_dim = int(trajs[0].observations.shape[1])
    ids = [t.episode_id for t in trajs]
    if len(set(ids)) != len(ids):
        raise DatasetError("episode ids must be unique within a dataset")
    if spec.is_continuous:
        actions = _nested_float_lists([np.asarray(t.actions, np.float32).reshape(t.length, -1) for t in trajs], np.float32)
        action_dim = int(np.asarray(trajs[0].actions).reshape(trajs[0].length, -1).shape[1])
    else:
        actions = _nested_float_lists([np.asarray(t.actions, np.int64) for t in trajs], np.int64)
        action_dim = 1
    table = pa.table(
        {
            "episode_id": pa.array(ids, pa.int64()),
            "seed": pa.array([t.seed for t in trajs], pa.int64()),
            "observations": _nested_float_lists([t.observations for t in trajs], np.float32),
            "actions": actions,
            "rewards": _nested_float_lists([np.asarray(t.rewards, np.float64) for t in trajs], np.float64),
            "terminated": pa.array([bool(t.terminated) for t in trajs], pa.bool_()),
            "truncated": pa.array([bool(t.truncated) for t in trajs], pa.bool_()),
            "return": pa.array([t.episode_return for t in trajs], pa.float64()),
            "length": pa.array([t.length for t in trajs], pa.int64()),
            "collected_at_timestep": pa.array([t.collected_at_timestep for t in trajs], pa.int64()),
            "policy": pa.array([t.policy for t in trajs], pa.string()),
            "checkpoint_ids": pa.array([list(t.checkpoint_ids) for t in trajs], pa.list_(pa.int64())),
            "checkpoint_starts": pa.array([list(t.checkpoint_starts) for t in trajs], pa.list_(pa.int64())),
        }
    )
    meta = {
        "schema_version": SEEDLESS_VERSION if any(t.seed is None for t in trajs) else 2,
        "env_id": dataset.env_id,
        "kind": dataset.kind,
        "obs_dim": obs_dim,
        "action_kind": spec.action_kind,
        "action_dim": action_dim,
        "agent_sha256": dataset.agent_sha256,
        "checkpoints": dataset.checkpoints,
        **library_versions(),
        "extra": dataset.extra,
    }
    table = table.replace_schema_metadata({METADATA_KEY: json.dumps(meta).encode()})
    with atomic_path(path) as tmp:
        # Byte-stream-split encoding packs float columns about 12% smaller under zstd.
        floats = ["observations.list.element.list.element", "rewards.list.element"]
        if spec.is_continuous:
            floats.append("actions.list.element.list.element")
        # Page checksums (CRC32) let load_dataset refuse a file whose bytes changed on disk or in transit;
        # without them most flipped bytes in a data page decode to silently different observations.
        # Row groups of about ROW_GROUP_STEPS steps let a streamed read (xrl_core.data.dataset.stream) hold one
        # group at a time; any Parquet reader reads a file of several groups as one table.
        with pq.ParquetWriter(tmp, table.schema, compression="zstd", compression_level=9,
                              use_compliant_nested_type=True, use_byte_stream_split=floats,
                              use_dictionary=["policy"], write_page_checksum=True) as writer:
            for start, stop in row_group_bounds([t.length for t in trajs]):
                writer.write_table(table.slice(start, stop - start), row_group_size=stop - start)
    dataset.metadata = meta
    dataset.path = path
    return path


def _np(arr) -> np.ndarray:
    """An Arrow array (or chunked array) as numpy, as ``to_numpy(zero_copy_only=False)`` gives it, but
    without calling it: pyarrow's ``to_numpy`` imports pandas, 0.35 s of the dashboard's first page.
    Numeric arrays without nulls are viewed in place; booleans and strings go through Python lists."""
    if isinstance(arr, pa.ChunkedArray):
        arr = arr.chunk(0) if arr.num_chunks == 1 else arr.combine_chunks()
    dtype = _NUMERIC.get(str(arr.type))
    if dtype is not None and arr.null_count == 0:
        dtype = np.dtype(dtype)
        return np.frombuffer(arr.buffers()[1], dtype=dtype, count=len(arr), offset=arr.offset * dtype.itemsize)
    if pa.types.is_boolean(arr.type) and arr.null_count == 0:
        return np.array(arr.to_pylist(), dtype=bool)
    if pa.types.is_string(arr.type) or pa.types.is_large_string(arr.type):
        out = np.empty(len(arr), dtype=object)
        out[:] = arr.to_pylist()
        return out
    return arr.to_numpy(zero_copy_only=False)


_NUMERIC = {"int8": "i1", "int16": "i2", "int32": "i4", "int64": "i8", "uint8": "u1", "uint16": "u2",  # native order, as Arrow
            "uint32": "u4", "uint64": "u8", "float": "f4", "double": "f8", "halffloat": "f2"}


def _split_lists(col, n_rows: int) -> tuple[np.ndarray, np.ndarray]:
    """Values and row offsets of a list<...> column (chunks combined)."""
    arr = col.combine_chunks() if isinstance(col, pa.ChunkedArray) else col
    offsets = _np(arr.offsets)
    # The values the offsets cover (a slice, for a batch of a streamed read); offsets then count from its start.
    return _flat(arr, offsets), offsets - offsets[0]


def _flat(arr, offsets: np.ndarray | None = None):
    """``arr.flatten()`` of a list array without nulls, without pyarrow.compute (whose import flatten()
    costs 0.12 s): the child values its offsets cover."""
    if arr.null_count:  # a corrupt file: the checks that follow refuse it, as they did after flatten()
        return arr.flatten()
    if offsets is None:
        offsets = _np(arr.offsets)
    return arr.values.slice(int(offsets[0]), int(offsets[-1] - offsets[0]))


def read_metadata(path: str | os.PathLike) -> dict:
    """The ``xrl`` file metadata, refusing files that are not xrl datasets."""
    path = Path(path)
    if not path.exists():
        raise DatasetError(f"dataset {path} does not exist; check the path or run `xrl collect`")
    if path.is_dir():
        raise DatasetError(f"dataset {path} is a folder; give the .parquet file")
    try:
        schema = pq.read_schema(path)
    except Exception as exc:  # pyarrow raises several types for a bad file
        raise DatasetError(
            f"{path} is not a readable Parquet file ({type(exc).__name__}); it may be corrupt or truncated."
            " Re-collect it with `xrl collect`"
        ) from None
    raw = (schema.metadata or {}).get(METADATA_KEY)
    if raw is None:
        raise DatasetError(
            f"{path} is a Parquet file but not an xrl dataset (no 'xrl' metadata); write datasets with `xrl collect`"
        )
    try:
        meta = bounded_loads(raw)
    except JSONBoundError as exc:
        raise DatasetError(f"{path}: the xrl metadata is refused: {exc}; the file is corrupt or was not written by"
                           " xrl") from None
    except ValueError:
        raise DatasetError(f"{path}: the xrl metadata is not valid JSON; the file is corrupt") from None
    if not isinstance(meta, dict):
        raise DatasetError(f"{path}: the xrl metadata is a JSON {type(meta).__name__}, not an object; the file is"
                           " corrupt or was not written by xrl")
    version = meta.get("schema_version")
    if not isinstance(version, int) or isinstance(version, bool):
        raise DatasetError(f"{path}: the xrl metadata has no schema_version; the file is corrupt")
    for key, kind in (("env_id", str), ("obs_dim", int), ("action_dim", int), ("extra", dict)):
        if key in meta and meta[key] is not None and not isinstance(meta[key], kind):
            raise DatasetError(f"{path}: the xrl metadata's {key} is not of type {kind.__name__}; the file is corrupt")
    if version > SCHEMA_VERSION:
        raise DatasetError(
            f"{path} uses dataset schema version {version}, newer than this xrl reads ({SCHEMA_VERSION});"
            " upgrade xrl (pip install -U xrl) to read it"
        )
    if version < 1:
        raise DatasetError(f"{path}: unknown dataset schema version {version}")
    return meta


def _checked_header(path: Path, env_id: str | None) -> tuple[dict, str]:
    """The file's xrl metadata and env, refused unless it is an xrl dataset of a supported env (``env_id`` if given)."""
    meta = read_metadata(path)
    file_env = meta.get("env_id")
    if env_id is not None and file_env != env_id:
        raise DatasetError(
            f"{path} holds episodes of {file_env}, not {env_id}; pass a dataset for {env_id} or use --env {file_env}"
        )
    try:
        get_env_spec(file_env)
    except Exception:
        raise DatasetError(f"{path} is for env {file_env!r}, which this xrl does not support") from None
    return meta, file_env


EPISODE_FACT_COLUMNS = ("episode_id", "seed", "return", "length", "terminated", "truncated", "collected_at_timestep")


@dataclass
class EpisodeFacts:
    """The per-episode scalars of a dataset file, read without its observations, actions or rewards.

    What a page needs to describe a dataset (its size, returns, outcomes, origin) in milliseconds;
    everything that uses the steps reads the file whole with :func:`load_dataset`, which checks them.
    """

    env_id: str
    kind: str
    metadata: dict
    path: Path
    columns: dict  # name -> numpy array, one value per episode (seed: a list, None where unknown)

    def __len__(self) -> int:
        return len(self.columns["episode_id"])

    @property
    def agent_sha256(self) -> str | None:
        return self.metadata.get("agent_sha256")

    @property
    def total_steps(self) -> int:
        return int(self.columns["length"].sum())

    @property
    def unreplayable_ids(self) -> list[int]:
        return [int(i) for i, seed in zip(self.columns["episode_id"], self.columns["seed"]) if seed is None]

    def returns(self) -> np.ndarray:
        return self.columns["return"]

    def lengths(self) -> np.ndarray:
        return self.columns["length"]

    def episode_columns(self) -> dict:
        return self.columns


def read_episode_facts(path: str | os.PathLike, env_id: str | None = None) -> EpisodeFacts:
    """:class:`EpisodeFacts` of a dataset file: its header checked as :func:`load_dataset` checks it, and
    the scalar columns (ids unique, lengths non-negative, returns finite)."""
    path = Path(path)
    meta, file_env = _checked_header(path, env_id)
    try:
        with pq.ParquetFile(path, page_checksum_verification=True) as pf:
            names = set(pf.schema_arrow.names)
            missing = [c for c in EPISODE_FACT_COLUMNS if c not in names]
            if missing:
                raise DatasetError(f"{path} lacks the columns {missing}; it was not written by xrl schema {SCHEMA_VERSION}")
            # Every column's type, though only the scalars are read: a file is refused by every reader, or by none.
            check_arrow_schema(path, pf.schema_arrow, get_env_spec(file_env).is_continuous, int(meta["schema_version"]))
            table = pf.read(columns=list(EPISODE_FACT_COLUMNS))
    except DatasetError:
        raise
    except Exception as exc:
        raise DatasetError(f"{path} could not be read whole ({type(exc).__name__}); it is corrupt or truncated") from None
    if table.num_rows == 0:
        raise DatasetError(f"{path} holds no episodes; collect some with `xrl collect`")
    check_arrow(path, table, meta, file_env)
    cols = _scalar_columns(path, table, meta)
    if len(np.unique(cols["episode_id"])) != len(cols["episode_id"]):
        raise DatasetError(f"{path}: episode ids repeat; the file is corrupt")
    check_episode_scalars(path, file_env, get_env_spec(file_env), cols)
    return EpisodeFacts(file_env, meta.get("kind", "collected"), meta, path, cols)


def check_arrow(path: Path, table, meta: dict, file_env: str) -> None:
    """Refuse columns of the wrong Arrow type, nulls and integers beyond int64, before any value is converted."""
    version = int(meta["schema_version"])
    check_arrow_schema(path, table.schema, get_env_spec(file_env).is_continuous, version)
    check_arrow_values(path, table)


def _scalar_columns(path: Path, table, meta: dict) -> dict:
    """The per-episode scalar columns of ``table`` (checked by :func:`check_arrow`) as numpy (seed: a list,
    None where unknown)."""
    version = int(meta["schema_version"])
    cols = {c: _np(table.column(c)) for c in EPISODE_FACT_COLUMNS if c != "seed" and c in table.column_names}
    for c in ("episode_id", "length", "collected_at_timestep"):
        cols[c] = cols[c].astype(np.int64, copy=False)  # in int64 range: check_arrow_values refused what is not
    cols["return"] = cols["return"].astype(np.float64, copy=False)
    seeds = table.column("seed").to_pylist()
    if version < SEEDLESS_VERSION and None in seeds:
        raise DatasetError(f"{path}: some episode has no seed, which schema version {version} does not allow;"
                           " the file is corrupt")
    cols["seed"] = seeds
    return cols


def load_dataset(path: str | os.PathLike, env_id: str | None = None) -> Dataset:
    """Read and validate a dataset; refuse it whole if anything does not fit.

    ``env_id``, if given, must match the env the dataset was collected on.
    """

    path = Path(path)
    meta, file_env = _checked_header(path, env_id)
    try:
        # ParquetFile, not read_table: read_table goes through pyarrow.dataset, whose import (with pandas)
        # costs the dashboard's first page 0.6 s. Checksums are a no-op for files written without them.
        with pq.ParquetFile(path, page_checksum_verification=True) as pf:
            table = pf.read()
    except Exception as exc:
        raise DatasetError(f"{path} could not be read whole ({type(exc).__name__}); it is corrupt or truncated") from None
    missing = [c for c in COLUMNS if c not in table.column_names]
    if missing:
        raise DatasetError(f"{path} lacks the columns {missing}; it was not written by xrl schema {SCHEMA_VERSION}")

    n = table.num_rows
    if n == 0:
        raise DatasetError(f"{path} holds no episodes; collect some with `xrl collect`")
    trajectories = decode_episodes(path, table, meta, file_env)
    if len({t.episode_id for t in trajectories}) != n:
        raise DatasetError(f"{path}: episode ids repeat; the file is corrupt")
    return Dataset(
        env_id=file_env,
        trajectories=trajectories,
        kind=meta.get("kind", "collected"),
        agent_sha256=meta.get("agent_sha256"),
        extra=meta.get("extra", {}),
        metadata=meta,
        path=path,
        checkpoints=_checkpoint_meta(path, meta.get("checkpoints")),
    )


def decode_episodes(path: Path, table, meta: dict, file_env: str) -> list[Trajectory]:
    """The episodes of ``table`` (all rows of a file, or one batch of rows), every value checked.

    Shared by :func:`load_dataset` and the streaming reader (:mod:`xrl_core.data.dataset.stream`), so a
    streamed episode is the very object a whole-file read makes. Ids are checked unique by the caller.
    """
    spec = get_env_spec(file_env)
    version = int(meta["schema_version"])
    n = table.num_rows
    obs_dim = int(meta.get("obs_dim", 0))
    expected_obs = get_env_obs_dim(file_env)
    if obs_dim != expected_obs:
        raise DatasetError(f"{path}: observations have {obs_dim} values, {file_env} has {expected_obs}")
    check_arrow(path, table, meta, file_env)
    try:
        rows_values, ep_offsets = _split_lists(table.column("observations"), n)
        obs_flat = _np(_flat(rows_values)).astype(np.float32, copy=False)
        row_offsets = _np(rows_values.offsets)
        if not np.all(np.diff(row_offsets) == obs_dim):
            raise DatasetError(f"{path}: some observation rows do not have {obs_dim} values")
        obs_all = obs_flat.reshape(-1, obs_dim)
        act_values, act_offsets = _split_lists(table.column("actions"), n)
        if spec.is_continuous:
            action_dim = int(meta.get("action_dim", 0))
            space = env_space_facts(file_env)
            if action_dim != space.action_dim:
                raise DatasetError(f"{path}: actions have {action_dim} values, {file_env} takes {space.action_dim}")
            if not np.all(np.diff(_np(act_values.offsets)) == action_dim):
                raise DatasetError(f"{path}: some action rows do not have {action_dim} values (ragged rows);"
                                   " the file is corrupt")
            act_all = _np(_flat(act_values)).astype(np.float32).reshape(-1, action_dim)
        else:
            act_all = _np(act_values).astype(np.int64)
        rew_values, rew_offsets = _split_lists(table.column("rewards"), n)
        rew_all = _np(rew_values).astype(np.float64)
        cols = _scalar_columns(path, table, meta)
        policies = table.column("policy").to_pylist() if "policy" in table.column_names else ["unknown"] * n
        if version >= 2:
            ckpt_ids = table.column("checkpoint_ids").to_pylist()
            ckpt_starts = table.column("checkpoint_starts").to_pylist()
        else:
            ckpt_ids = ckpt_starts = [[]] * n
    except DatasetError:
        raise
    except Exception as exc:
        raise DatasetError(f"{path}: columns have unexpected types ({exc}); the file is not an xrl dataset") from None
    check_values(path, file_env, spec, obs_all, ep_offsets, act_all, act_offsets, rew_all, rew_offsets, cols)

    trajectories = []
    for i in range(n):
        obs = obs_all[ep_offsets[i] : ep_offsets[i + 1]]
        acts = act_all[act_offsets[i] : act_offsets[i + 1]]
        rews = rew_all[rew_offsets[i] : rew_offsets[i + 1]]
        ep = int(cols["episode_id"][i])
        length = int(cols["length"][i])
        if len(acts) != length or len(rews) != length or len(obs) != length + 1:
            raise DatasetError(
                f"{path}: episode {ep} has {len(obs)} observations, {len(acts)} actions, {len(rews)} rewards"
                f" but length {length} (expected length+1, length, length); the file is corrupt"
            )
        if not np.isclose(float(np.sum(rews)), float(cols["return"][i]), rtol=1e-9, atol=1e-6):
            raise DatasetError(f"{path}: episode {ep}'s return does not equal the sum of its rewards; the file is corrupt")
        if not spec.is_continuous and len(acts) and (acts.min() < 0 or acts.max() >= spec.n_actions):
            raise DatasetError(f"{path}: episode {ep} has actions outside 0..{spec.n_actions - 1}")
        try:
            traj = Trajectory(
                episode_id=ep,
                seed=None if cols["seed"][i] is None else int(cols["seed"][i]),
                observations=obs,
                actions=acts,
                rewards=rews,
                terminated=bool(cols["terminated"][i]),
                truncated=bool(cols["truncated"][i]),
                collected_at_timestep=int(cols["collected_at_timestep"][i]),
                policy=str(policies[i] or "unknown"),
                checkpoint_ids=tuple(int(x) for x in ckpt_ids[i] or ()),
                checkpoint_starts=tuple(int(x) for x in ckpt_starts[i] or ()),
            )
        except (ValueError, TypeError) as exc:
            raise DatasetError(f"{path}: {exc}; the file is corrupt") from None
        trajectories.append(traj)
    return trajectories


def _checkpoint_meta(path: Path, value) -> dict | None:
    if value is None:
        return None
    if not (isinstance(value, dict) and isinstance(value.get("file"), str) and isinstance(value.get("run_id"), str)
            and Path(value["file"]).name == value["file"]):
        raise DatasetError(f"{path}: the checkpoints entry of its metadata is malformed; the file is corrupt")
    return {"file": value["file"], "run_id": value["run_id"]}
