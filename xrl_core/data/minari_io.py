"""Minari datasets in and out, without JAX: episodes become Minari ``EpisodeBuffer``s and back.

Export (:func:`export_minari`) writes a Minari dataset folder (``DIR/data/metadata.json`` plus the
storage: ``hdf5``, Minari's default, or ``arrow``) through Minari's own storage classes, so any
Minari reader opens it. Each episode keeps its reset seed where Minari keeps it (the episode
metadata's ``seed``), and xrl's facts ride along: the dataset metadata's ``xrl`` entry holds the env
id, the dataset kind, the agent's sha256, the checkpoints entry and ``extra``; each episode's
metadata ``xrl`` entry (a JSON string, which both storages hold) its xrl episode id, training
timestep, policy and checkpoints.

Import (:func:`import_minari`) takes a Minari dataset folder, or a dataset id looked up in the local
Minari store only (``MINARI_DATASETS_PATH``, else ``~/.minari/datasets``; nothing is downloaded).
Everything is read as untrusted: the metadata is parsed here as JSON, never through Minari's
fallback that builds the recorded env (its ``entry_point`` would import code from the file); the
spaces must be a flat ``Box`` of observations and ``Discrete`` or ``Box`` actions that fit an env
xrl supports; the episodes must have the shapes and values xrl's own loader demands. An episode
whose metadata has no seed is imported with an unknown seed: it ranks, but replay, branching and
rendering refuse it (:class:`~xrl_core.foundations.errors.NotReplayableError`).

A round trip xrl -> Minari -> xrl returns the same episodes bit for bit (``Dataset.content_key``).
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import re
import secrets
import shutil
from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym
import numpy as np

from xrl_core import __version__
from xrl_core.data.dataset import Dataset, check_values, env_space_facts
from xrl_core.data.trajectory import FROZEN_POLICY, Trajectory
from xrl_core.envs.spec import get_env_spec, make_env
from xrl_core.foundations import bounded_json
from xrl_core.foundations.errors import (
    DatasetError,
    InvalidParameterError,
    MissingDependencyError,
    OutputPathError,
    XRLError,
)
from xrl_core.foundations.io import _alive, make_parent, probe_writable
from xrl_core.foundations.lazy import lazy_import
from xrl_core.foundations.progress import ProgressFn

try:
    import fcntl
except ImportError:  # no flock (not POSIX): the callers fall back as they say
    fcntl = None

EXPORT_FORMATS = ("hdf5", "arrow")  # Minari's storages that xrl writes (hdf5, its default, first); import also reads "parquet"
READ_FORMATS = ("arrow", "hdf5", "parquet")
XRL_KEY = "xrl"  # in Minari's dataset metadata and in each episode's metadata
MAPPING_VERSION = 1  # of what xrl writes under XRL_KEY
METADATA_LIMIT = 64 * 1024 * 1024  # a metadata.json larger than this is no dataset's
EPISODE_METADATA_LIMIT = 1024 * 1024  # an episode's own metadata (its seed, xrl's facts): a few hundred bytes
MAX_EPISODES = 1_000_000
SEED_MAX = 2**63 - 1
# Minari's dataset ids: (namespace/)name-vN, with word characters, dashes and slashes only.
_ID_PART = re.compile(r"[^-_\w]+")


def _minari():
    try:
        minari = lazy_import("minari")
    except ImportError:
        raise MissingDependencyError("Minari datasets need the minari package: pip install 'xrl[minari]'") from None
    return minari


def minari_root() -> Path:
    """The local Minari store, where dataset ids are looked up (Minari's own rule, without creating it)."""
    root = os.environ.get("MINARI_DATASETS_PATH")
    return Path(root) if root else Path.home() / ".minari" / "datasets"


def default_dataset_id(dataset: Dataset) -> str:
    """``xrl/<env id>/<file stem>-v0``: a valid Minari id naming where the episodes came from."""
    stem = Path(dataset.path).stem if dataset.path is not None else dataset.kind
    name = _ID_PART.sub("_", stem).strip("_-") or "dataset"
    return f"xrl/{_ID_PART.sub('_', dataset.env_id)}/{name}-v0"


def export_dataset_id(dataset: Dataset, out: str | os.PathLike, dataset_id: str | None = None) -> str:
    """The id the export writes into the dataset's metadata. A folder inside the local Minari store is
    found by Minari under its path there (``<root>/xrl/Acrobot-v1/frozen-v0`` is ``xrl/Acrobot-v1/frozen-v0``)
    and listed as misconfigured when the metadata says otherwise, so there the id is the folder's path:
    an ``--dataset-id`` that differs is refused. Elsewhere: ``dataset_id``, else :func:`default_dataset_id`."""
    try:
        in_store = Path(os.path.abspath(out)).relative_to(Path(os.path.abspath(minari_root()))).as_posix()
    except ValueError:
        in_store = None
    if in_store in (None, "."):
        return check_dataset_id(dataset_id or default_dataset_id(dataset))
    if dataset_id is not None and dataset_id != in_store:
        raise InvalidParameterError(
            f"--out {out} lies in the local Minari store ({minari_root()}), where Minari finds a dataset by its folder"
            f" ({in_store!r}), but --dataset-id is {dataset_id!r}; drop --dataset-id, or write to"
            f" {minari_root() / dataset_id}")
    try:
        return check_dataset_id(in_store)
    except InvalidParameterError:
        raise InvalidParameterError(
            f"--out {out} lies in the local Minari store ({minari_root()}), where a folder's path is its dataset id,"
            f" but {in_store!r} is not an id; name the folder (namespace/)name-vN, e.g."
            f" {minari_root() / default_dataset_id(dataset)}") from None


def check_dataset_id(dataset_id: str) -> str:
    _minari()
    parse_dataset_id = lazy_import("minari.dataset.minari_dataset").parse_dataset_id

    try:
        parse_dataset_id(dataset_id)
    except (ValueError, TypeError):
        raise InvalidParameterError(f"--dataset-id {dataset_id!r} is not a Minari dataset id; use the form"
                                    " (namespace/)name-vN, e.g. xrl/CartPole-v1/frozen-v0") from None
    return dataset_id


# -- export ------------------------------------------------------------------------------------
def check_export_dir(out: str | os.PathLike) -> Path:
    """``--out DIR`` of the export: a folder that does not exist yet (or is empty), in a writable parent."""
    out = Path(out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise OutputPathError(f"--out {out} already exists and is not an empty folder; Minari datasets are"
                              " folders written whole: choose a new path")
    parent = out.parent if str(out.parent) else Path(".")

    make_parent(parent, out)
    probe_writable(parent, out)
    return out


def _spaces(env_id: str):
    env = make_env(env_id)
    try:
        return env.observation_space, env.action_space, env.spec
    finally:
        env.close()


def _episode_buffer(index: int, traj: Trajectory, continuous: bool):
    EpisodeBuffer = lazy_import("minari.data_collector.episode_buffer").EpisodeBuffer

    T = traj.length
    ends = [False] * T
    terminations, truncations = list(ends), list(ends)
    terminations[-1], truncations[-1] = bool(traj.terminated), bool(traj.truncated)
    actions = np.asarray(traj.actions, np.float32).reshape(T, -1) if continuous else np.asarray(traj.actions, np.int64)
    return EpisodeBuffer(id=index, seed=None if traj.seed is None else int(traj.seed),
                         observations=np.asarray(traj.observations, np.float32), actions=actions,
                         rewards=[float(r) for r in np.asarray(traj.rewards, np.float64)],
                         terminations=terminations, truncations=truncations, infos={})


def _episode_facts(traj: Trajectory) -> str:
    return json.dumps({"episode_id": int(traj.episode_id), "collected_at_timestep": int(traj.collected_at_timestep),
                       "policy": str(traj.policy), "checkpoint_ids": [int(i) for i in traj.checkpoint_ids],
                       "checkpoint_starts": [int(i) for i in traj.checkpoint_starts]})


def export_minari(dataset: Dataset, out: str | os.PathLike, dataset_id: str | None = None,
                  data_format: str = "hdf5", progress: ProgressFn | None = None) -> Path:
    """Write ``dataset`` as a Minari dataset folder ``out`` (atomically: a temp folder renamed into place)."""
    if data_format not in EXPORT_FORMATS:
        raise InvalidParameterError(f"--format {data_format!r}: xrl writes Minari's {' or '.join(EXPORT_FORMATS)} storage")
    minari = _minari()
    if data_format == "hdf5":
        try:
            h5py = lazy_import("h5py")
        except ImportError:
            raise MissingDependencyError("Minari's hdf5 storage needs h5py: pip install 'xrl[minari]', or use"
                                         " --format arrow") from None
    MinariStorage = lazy_import("minari.dataset.minari_storage").MinariStorage

    dataset_id = export_dataset_id(dataset, out, dataset_id)
    out = check_export_dir(out)
    if not dataset.trajectories:
        raise DatasetError("refusing to export an empty dataset: collect at least one episode")
    spec = get_env_spec(dataset.env_id)
    obs_space, act_space, env_spec = _spaces(dataset.env_id)
    parent = out.resolve().parent  # absolute: Minari joins the storage's own path to paths it globbed under it
    remove_stale_exports(parent, out.name)
    check_export_space(dataset, out)
    tmp, lock = _temp_folder(parent, out.name)
    try:
        storage = MinariStorage.new(tmp / "data", observation_space=obs_space, action_space=act_space,
                                    env_spec=env_spec, data_format=data_format)
        storage.update_metadata({
            "dataset_id": dataset_id,
            "minari_version": minari.__version__,
            "algorithm_name": str(dataset.extra.get("algorithm", "unknown")) if isinstance(dataset.extra, dict) else "unknown",
            "description": f"{len(dataset)} episodes of {dataset.env_id} exported by xrl {__version__} from a"
                           f" {dataset.kind} dataset; reset seeds in each episode's metadata",
            XRL_KEY: {"mapping_version": MAPPING_VERSION, "env_id": dataset.env_id, "kind": dataset.kind,
                      "agent_sha256": dataset.agent_sha256, "checkpoints": dataset.checkpoints,
                      "extra": dataset.extra, "xrl_version": __version__,
                      "source_schema_version": dataset.metadata.get("schema_version"),
                      "content_key": dataset.content_key()},
        })
        n = len(dataset)

        def buffers():
            for i, traj in enumerate(dataset.trajectories):
                yield _episode_buffer(i, traj, spec.is_continuous)
                if progress is not None:
                    progress(i + 1, n)

        storage.update_episodes(buffers())
        storage.update_episode_metadata([{XRL_KEY: _episode_facts(t)} for t in dataset.trajectories], range(n))
        if out.exists():
            out.rmdir()  # empty (checked above): the rename needs the name free
        os.replace(tmp, out)
    except OSError as exc:
        _remove_temp(tmp, lock)
        raise OutputPathError(_write_failure(out, exc)) from None
    except BaseException:
        _remove_temp(tmp, lock)
        raise
    _remove_temp(None, lock)
    return out


# -- the export's temp folder: space checked first, removed on failure, found again after a kill -9 ---------
_LOCK_SUFFIX = ".xrl-export-lock"
_TEMP_FOLDER = re.compile(r"^\.(?P<name>.+)\.(?P<pid>\d+)\.(?P<token>[A-Za-z0-9_]{8})\.tmp$")
# HDF5 needs about 15 KB per episode beside the arrays (groups, chunk indices), the arrow storage about 1 KB;
# the arrays themselves are written once, uncompressed (float32 observations and actions, float64 rewards).
EXPORT_BYTES_PER_EPISODE = 32 * 1024
EXPORT_BYTES_SLACK = 4 * 1024 * 1024


def export_size_bound(dataset: Dataset) -> int:
    """An upper bound of the bytes an export of ``dataset`` writes (measured: at most 0.6 of it, both storages)."""
    steps = sum(t.length for t in dataset.trajectories)
    obs = sum(t.observations.shape[0] * max(t.observations.shape[1], 1) for t in dataset.trajectories)
    actions = sum(int(np.asarray(t.actions).size) for t in dataset.trajectories)
    return 2 * (4 * obs + 8 * actions + 8 * steps + 2 * steps) + EXPORT_BYTES_PER_EPISODE * len(dataset) + \
        EXPORT_BYTES_SLACK


def check_export_space(dataset: Dataset, out: str | os.PathLike) -> None:
    """Refuse an export its disk cannot hold before anything is written: HDF5 does not raise on a full disk,
    it prints errors from its destructors and may crash the process."""
    out = Path(out)
    needed = export_size_bound(dataset)
    try:
        free = shutil.disk_usage(out.resolve().parent).free
    except OSError:
        return  # unknown (a filesystem that does not say): the writer's own errors are caught
    if free < needed:
        raise OutputPathError(f"--out {out}: its disk has {free / 2**20:.1f} MB free and the export needs up to"
                              f" {needed / 2**20:.1f} MB; free some space or choose another --out")


def _write_failure(out: Path, exc: OSError) -> str:
    reason = exc.strerror or str(exc) or type(exc).__name__
    if exc.errno in (errno.ENOSPC, errno.EDQUOT):
        return (f"--out {out}: the disk filled up while the Minari dataset was written ({reason}); nothing was"
                " kept: free some space or choose another --out")
    return f"--out {out}: the Minari dataset could not be written ({reason}); nothing was kept: choose another --out"


def _temp_folder(parent: Path, name: str) -> tuple[Path, object]:
    """A new temp folder beside the export, with the permissions an ordinary folder gets (``os.mkdir`` applies
    the umask; ``mkdtemp`` would leave 0700 on the finished export), and a lock held while it is written."""
    stem = f".{name}.{os.getpid()}."
    for _ in range(16):
        token = secrets.token_hex(4)
        tmp = parent / f"{stem}{token}.tmp"
        lock = _hold_lock(parent / f"{stem}{token}{_LOCK_SUFFIX}")  # first: a folder with no lock is an orphan
        try:
            os.mkdir(tmp, 0o777)
        except FileExistsError:
            _remove_temp(None, lock)
            continue
        except OSError as exc:
            _remove_temp(None, lock)
            raise OutputPathError(_write_failure(parent / name, exc)) from None
        return tmp, lock
    raise OutputPathError(f"--out {parent / name}: no free temp name beside it; remove the .{name}.*.tmp folders")


def _hold_lock(path: Path):
    """An open file holding an exclusive lock on ``path`` (None where the OS has no flock)."""
    if fcntl is None:  # no flock: stale folders are told by their writer's pid alone
        return None
    try:
        f = open(path, "a+b")  # noqa: SIM115 - held open for the export
    except OSError as exc:
        raise OutputPathError(_write_failure(path.parent / path.name.removesuffix(_LOCK_SUFFIX), exc)) from None
    fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    return f


def _remove_temp(tmp: Path | None, lock) -> None:
    if tmp is not None:
        shutil.rmtree(tmp, ignore_errors=True)
    if lock is not None:
        with contextlib.suppress(OSError):
            os.unlink(lock.name)
        lock.close()


def _writer_gone(lock_path: Path, pid: int) -> bool:
    """Whether the export that made a temp folder is over: its lock is free (the process is gone, even after
    kill -9), or, without a lock file (older xrl, or no flock), its pid is no running process."""
    if lock_path.exists():
        if fcntl is not None:
            try:
                with open(lock_path, "rb") as f:
                    fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
                    return True
            except OSError:  # held: the export runs; or unreadable: leave it
                return False

    return not _alive(pid)


def remove_stale_exports(parent: Path, name: str | None = None) -> int:
    """Remove the temp folders of exports into ``parent`` whose writer is gone (killed mid-export); ``name``
    also clears that export's folders from before lock files. Returns how many were removed."""
    removed = 0
    try:
        entries = list(os.scandir(parent))
    except OSError:
        return 0
    for entry in entries:
        m = _TEMP_FOLDER.match(entry.name)
        if m is None or not entry.is_dir(follow_symlinks=False):
            continue
        lock_path = Path(parent) / f"{entry.name.removesuffix('.tmp')}{_LOCK_SUFFIX}"
        if not lock_path.exists() and m.group("name") != name:
            continue  # another tool's folder, or an older export of another name: not ours to judge
        if _writer_gone(lock_path, int(m.group("pid"))):
            shutil.rmtree(entry.path, ignore_errors=True)
            with contextlib.suppress(OSError):
                lock_path.unlink()
            removed += not os.path.exists(entry.path)
    return removed


# -- import ------------------------------------------------------------------------------------
def resolve_minari_source(source: str | os.PathLike) -> Path:
    """The ``data`` folder of a Minari dataset given as its folder (or its ``data`` folder) or as a local id."""
    path = Path(source)
    if path.exists():
        if not path.is_dir():
            raise DatasetError(f"{path} is a file; a Minari dataset is a folder (the one holding data/metadata.json)"
                               " or a dataset id")
        for data in (path / "data", path):
            if (data / "metadata.json").is_file():
                return data
        raise DatasetError(f"{path} holds no Minari dataset (no data/metadata.json); give the dataset's folder")
    text = str(source)
    _minari()
    DATASET_ID_RE = lazy_import("minari.dataset.minari_dataset").DATASET_ID_RE

    if not DATASET_ID_RE.fullmatch(text) or text.startswith(("/", ".")):
        raise DatasetError(f"{text}: no such folder, and not a Minari dataset id ((namespace/)name-vN); give the"
                           " dataset's folder or the id of a dataset in the local Minari store")
    data = minari_root() / text / "data"
    if not (data / "metadata.json").is_file():
        raise DatasetError(f"Minari dataset {text!r} is not in the local Minari store ({minari_root()}) and xrl never"
                           " downloads: pass the dataset's folder instead, or set MINARI_DATASETS_PATH to the store"
                           " that holds it")
    return data


def find_minari_dataset(root: str | os.PathLike, max_depth: int = 6) -> Path:
    """The one Minari dataset inside an unpacked folder (e.g. an uploaded zip): the folder holding
    ``data/metadata.json`` (or ``root`` itself when it is a ``data`` folder)."""
    root = Path(root)
    if (root / "metadata.json").is_file() or (root / "data" / "metadata.json").is_file():
        return root
    found = []
    for dirpath, dirnames, filenames in os.walk(root):
        depth = len(Path(dirpath).relative_to(root).parts)
        if depth >= max_depth:
            dirnames[:] = []
        if Path(dirpath).name == "data" and "metadata.json" in filenames:
            found.append(Path(dirpath).parent)
            dirnames[:] = []
    if not found:
        raise DatasetError("the zip holds no Minari dataset (no data/metadata.json); zip the dataset's folder, the one"
                           " that holds data/")
    if len(found) > 1:
        raise DatasetError(f"the zip holds {len(found)} Minari datasets; zip one dataset's folder")
    return found[0]


@dataclass(frozen=True)
class MinariFacts:
    """What the metadata of a Minari dataset says, checked before any episode is read."""

    data_path: Path
    dataset_id: str
    data_format: str
    total_episodes: int
    env_id: str
    observation_space: object
    action_space: object
    jpeg_encoding: bool
    xrl: dict  # xrl's own entry; {} for a dataset xrl did not write


def _read_json(path: Path, what: str) -> object:
    try:
        size = path.stat().st_size
    except OSError:
        raise DatasetError(f"{path}: the {what} is missing; the Minari dataset is incomplete") from None
    if size > METADATA_LIMIT:
        raise DatasetError(f"{path}: the {what} is {size / 2**20:.0f} MB, more than any dataset's; the file is corrupt")
    try:
        return bounded_json.loads(path.read_bytes(), max_bytes=METADATA_LIMIT)
    except bounded_json.JSONBoundError as exc:
        raise DatasetError(f"{path}: the {what} is refused: {exc}; the Minari dataset is corrupt or hostile") from None
    except (ValueError, UnicodeDecodeError):
        raise DatasetError(f"{path}: the {what} is not valid JSON; the Minari dataset is corrupt or truncated") from None


def _check_json_file(path: Path, what: str, limit: int) -> None:
    """Refuse a JSON file that another reader (Minari's) would parse, unless its size and depth are bounded."""
    try:
        if not path.is_file():
            return  # missing: the reader that needs it refuses the dataset
        size = path.stat().st_size
        if size > limit:
            raise DatasetError(f"{path}: the {what} is {size:,} bytes, more than the {limit:,} any dataset's holds;"
                               " the Minari dataset is corrupt or hostile")
        bounded_json.check_bounds(path.read_bytes(), max_bytes=limit)
    except bounded_json.JSONBoundError as exc:
        raise DatasetError(f"{path}: the {what} is refused: {exc}; the Minari dataset is corrupt or hostile") from None
    except OSError as exc:
        raise DatasetError(f"{path}: the {what} cannot be read ({type(exc).__name__}); the Minari dataset is"
                           " incomplete") from None


def _space(meta: dict, key: str, where: Path):
    deserialize_space = lazy_import("minari.serialization").deserialize_space

    raw = meta.get(key)
    if not isinstance(raw, str):
        raise DatasetError(f"{where}: the metadata has no {key}; xrl reads datasets whose metadata names their spaces"
                           " (Minari 0.4 or later)")
    try:
        bounded_json.check_bounds(raw)
    except bounded_json.JSONBoundError as exc:
        raise DatasetError(f"{where}: the metadata's {key} is refused: {exc}; the dataset is corrupt or hostile") from None
    try:
        return deserialize_space(raw)
    except Exception:  # noqa: BLE001 - any failure of a reader of untrusted bytes is one refusal
        raise DatasetError(f"{where}: the metadata's {key} is not a space Minari knows; the dataset is corrupt") from None


def _recorded_env(meta: dict, where: Path) -> tuple[str | None, dict]:
    """The env id and make kwargs the dataset was recorded on, read as plain JSON (no env is built)."""
    raw = meta.get("env_spec")
    if raw is None:
        return None, {}
    try:
        spec = bounded_json.loads(raw) if isinstance(raw, str) else None
    except bounded_json.JSONBoundError as exc:
        raise DatasetError(f"{where}: the metadata's env_spec is refused: {exc}; the dataset is corrupt or hostile") from None
    except ValueError:
        spec = None
    if not isinstance(spec, dict) or not isinstance(spec.get("id"), str):
        raise DatasetError(f"{where}: the metadata's env_spec is malformed; the dataset is corrupt")
    kwargs = spec.get("kwargs") or {}
    return spec["id"], kwargs if isinstance(kwargs, dict) else {}


MAX_HDF5_FILES = 64


def check_hdf5_self_contained(data: Path) -> None:
    """Refuse an HDF5 file that reaches outside itself before anything reads its arrays.

    HDF5 follows external links, external raw storage and virtual datasets into other files by
    path, so an uploaded dataset could make the server read any file it can open. Minari writes none
    of them; a file holding one is refused with its name and the object that holds it.
    """
    h5py = lazy_import("h5py")

    files = sorted(p for p in data.rglob("*") if p.suffix.lower() in (".hdf5", ".h5") and p.is_file())
    if len(files) > MAX_HDF5_FILES:
        raise DatasetError(f"{data} holds {len(files)} HDF5 files; a Minari dataset holds one")
    for path in files:
        problem: list[str] = []

        def link(name: str, info, problem=problem) -> bool | None:
            if info.type not in (h5py.h5l.TYPE_HARD, h5py.h5l.TYPE_SOFT):
                problem.append(f"an external or user-defined link at {name!r}")
                return True  # stop visiting
            return None

        def item(name: str, obj, problem=problem) -> bool | None:
            if isinstance(obj, h5py.Dataset) and (obj.external or obj.is_virtual):
                problem.append(f"a dataset stored in other files at {name!r}")
                return True
            return None

        try:
            with h5py.File(path, "r") as f:
                f.id.links.visit(lambda name: link(name.decode(errors="replace"), f.id.links.get_info(name)))
                if not problem:
                    f.visititems(item)
        except Exception as exc:  # noqa: BLE001 - h5py raises OSError, RuntimeError, KeyError, ... on torn bytes
            raise DatasetError(f"{path.name} is not a readable HDF5 file ({type(exc).__name__}); the dataset is"
                               " corrupt") from None
        if problem:
            raise DatasetError(f"{path.name} holds {problem[0]}, which points into other files; xrl reads only"
                               " self-contained Minari datasets (re-export it with Minari)")


def read_minari_facts(source: str | os.PathLike, env_id: str | None = None) -> MinariFacts:
    """Read and check a Minari dataset's metadata: format, version, env, spaces; nothing of its episodes yet."""
    minari = _minari()
    data = resolve_minari_source(source)
    meta = _read_json(data / "metadata.json", "metadata")
    if not isinstance(meta, dict):
        raise DatasetError(f"{data}: metadata.json is not a JSON object; this is not a Minari dataset")
    version = meta.get("minari_version")
    if not isinstance(version, str):
        raise DatasetError(f"{data}: the metadata has no minari_version; this is not a Minari dataset")
    if version not in minari.supported_dataset_versions:
        raise DatasetError(f"{data} was written by Minari {version}, which the installed minari {minari.__version__}"
                           " does not read; install a minari that does (pip install -U minari)")
    data_format = meta.get("data_format")
    if data_format not in READ_FORMATS:
        raise DatasetError(f"{data}: unknown Minari data_format {data_format!r}; xrl reads {', '.join(READ_FORMATS)}")
    if data_format == "hdf5":
        try:
            h5py = lazy_import("h5py")
        except ImportError:
            raise MissingDependencyError("this Minari dataset is stored as hdf5, which needs h5py: pip install"
                                         " 'xrl[minari]'") from None
        check_hdf5_self_contained(data)
    total = meta.get("total_episodes")
    if not isinstance(total, int) or isinstance(total, bool) or total < 0 or total > MAX_EPISODES:
        raise DatasetError(f"{data}: the metadata's total_episodes is {total!r}; the dataset is corrupt")
    if total == 0:
        raise DatasetError(f"{data} holds no episodes")
    obs_space, act_space = _space(meta, "observation_space", data), _space(meta, "action_space", data)
    xrl = meta.get(XRL_KEY) or {}
    if not isinstance(xrl, dict):
        raise DatasetError(f"{data}: the metadata's {XRL_KEY} entry is not an object; the dataset is corrupt")
    recorded, kwargs = _recorded_env(meta, data)
    file_env = xrl.get("env_id") if isinstance(xrl.get("env_id"), str) else recorded
    if recorded is not None and file_env != recorded:
        # Read on its xrl entry alone, an env_spec edited to another env passed unseen (issue 30).
        raise DatasetError(f"{data}: its metadata names two envs ({XRL_KEY}: {file_env}, env_spec: {recorded});"
                           " the dataset is corrupt or edited: export it again")
    if env_id is None and file_env is None:
        raise DatasetError(f"{data}: the dataset does not say which env it was recorded on (no env_spec); pass --env ID")
    if env_id is not None and file_env is not None and env_id != file_env:
        raise DatasetError(f"{data} holds episodes of {file_env}, not {env_id}; drop --env or pass --env {file_env}")
    env_id = env_id or file_env
    _check_env(data, env_id, kwargs, obs_space, act_space)
    dataset_id = meta.get("dataset_id") if isinstance(meta.get("dataset_id"), str) else data.parent.name
    return MinariFacts(data, dataset_id, data_format, total, env_id, obs_space, act_space,
                       bool(meta.get("jpeg_encoding", True)), xrl)


def _check_env(data: Path, env_id: str, kwargs: dict, obs_space, act_space) -> None:
    """The env must be one xrl supports, made the same way, and the dataset's spaces must be its spaces."""
    try:
        spec = get_env_spec(env_id)
    except XRLError as exc:
        raise DatasetError(f"{data} holds episodes of {env_id}, which xrl does not support here ({exc})") from None
    # The recorded spec's kwargs are the registry's plus the ones make() was given; xrl's the same way.
    def plain(d: dict) -> dict:
        return json.loads(json.dumps({k: v for k, v in d.items() if k != "render_mode"}, default=str))

    made_with, xrl_makes = plain(kwargs), plain({**(gym.spec(env_id).kwargs or {}), **spec.make_kwargs})
    if made_with != xrl_makes:
        raise DatasetError(f"{data}: {env_id} was made with {made_with} for this dataset, xrl makes it with"
                           f" {xrl_makes}; the episodes are not of the env xrl replays")
    if not isinstance(obs_space, gym.spaces.Box) or len(obs_space.shape) != 1:
        raise DatasetError(f"{data}: its observations are {obs_space}; xrl reads flat Box observations (a vector per"
                           " step), not Dict, Tuple, image or discrete ones")

    facts = env_space_facts(env_id)
    if obs_space.shape[0] != facts.obs_dim:
        raise DatasetError(f"{data}: observations have {obs_space.shape[0]} values, {env_id} has {facts.obs_dim}")
    if spec.is_continuous:
        if not isinstance(act_space, gym.spaces.Box) or act_space.shape != (facts.action_dim,):
            raise DatasetError(f"{data}: its actions are {act_space}; {env_id} takes Box actions of shape"
                               f" ({facts.action_dim},)")
    elif not isinstance(act_space, gym.spaces.Discrete) or int(act_space.n) != spec.n_actions or int(act_space.start) != 0:
        raise DatasetError(f"{data}: its actions are {act_space}; {env_id} takes Discrete({spec.n_actions}) actions")


def _storage(facts: MinariFacts):
    get_minari_storage = lazy_import("minari.dataset._storages").get_minari_storage

    try:
        return get_minari_storage(facts.data_format)(facts.data_path, facts.observation_space, facts.action_space,
                                                      jpeg_encoding=facts.jpeg_encoding)
    except Exception as exc:  # noqa: BLE001 - any failure of a reader of untrusted bytes is one refusal
        raise DatasetError(f"{facts.data_path}: its {facts.data_format} data cannot be opened ({type(exc).__name__});"
                           " the Minari dataset is incomplete or corrupt") from None


def _seed(meta: dict, where: str):
    seed = meta.get("seed")
    if seed is None:
        return None
    if isinstance(seed, (bool, np.bool_)) or not isinstance(seed, (int, np.integer)) or not 0 <= int(seed) <= SEED_MAX:
        raise DatasetError(f"{where}: its seed {seed!r} is not a reset seed (a whole number from 0 to 2**63-1);"
                           " the dataset is corrupt")
    return int(seed)


def _xrl_episode(meta: dict, where: str) -> dict:
    raw = meta.get(XRL_KEY)
    if raw is None:
        return {}
    try:
        facts = bounded_json.loads(raw) if isinstance(raw, (str, bytes)) else None
    except bounded_json.JSONBoundError as exc:
        raise DatasetError(f"{where}: its {XRL_KEY} metadata is refused: {exc}; the dataset is corrupt or hostile") from None
    except ValueError:
        facts = None
    ints = ("episode_id", "collected_at_timestep")
    if not (isinstance(facts, dict)
            and all(isinstance(facts.get(k), int) and not isinstance(facts.get(k), bool) for k in ints)
            and isinstance(facts.get("policy"), str)
            and all(isinstance(facts.get(k), list) and all(isinstance(x, int) and not isinstance(x, bool)
                                                          for x in facts[k])
                    for k in ("checkpoint_ids", "checkpoint_starts"))):
        raise DatasetError(f"{where}: its {XRL_KEY} metadata is malformed; the dataset is corrupt")
    return facts


def _array(value, dtype, shape_tail: tuple, what: str, where: str) -> np.ndarray:
    try:
        arr = np.asarray(value)
    except Exception:  # noqa: BLE001 - any failure of a reader of untrusted bytes is one refusal
        arr = None
    if arr is None or arr.dtype == object or arr.dtype.kind not in "biuf" or arr.ndim != 1 + len(shape_tail) or \
            tuple(arr.shape[1:]) != shape_tail:
        got = "nothing" if arr is None else f"shape {arr.shape} of {arr.dtype}"
        raise DatasetError(f"{where}: its {what} have {got}, expected (steps{''.join(f', {d}' for d in shape_tail)});"
                           " the dataset is corrupt")
    return arr.astype(dtype, copy=False)


def _flags(value, what: str, where: str) -> np.ndarray:
    """End flags as booleans, refusing what only a cast would make one (0.5, 2, NaN)."""
    raw = _array(value, np.float64, (), what, where)
    if not np.isin(raw, (0.0, 1.0)).all():
        raise DatasetError(f"{where}: its {what} hold values other than true/false (0/1); the dataset is corrupt")
    return raw.astype(np.bool_)


def _trajectory(ep: dict, meta: dict, index: int, spec, obs_dim: int, action_dim: int, source: str) -> Trajectory:
    where = f"{source}: episode {index}"
    obs = _array(ep.get("observations"), np.float32, (obs_dim,), "observations", where)
    if spec.is_continuous:
        acts = _array(ep.get("actions"), np.float32, (action_dim,), "actions", where)
    else:
        raw = _array(ep.get("actions"), np.float64, (), "actions", where)
        if not np.all(np.isfinite(raw)) or not np.all(raw == np.round(raw)):
            raise DatasetError(f"{where}: its actions are not whole numbers; {spec.id} takes discrete actions")
        acts = raw.astype(np.int64)
        if len(acts) and (acts.min() < 0 or acts.max() >= spec.n_actions):
            raise DatasetError(f"{where}: it has actions outside 0..{spec.n_actions - 1}")
    rewards = _array(ep.get("rewards"), np.float64, (), "rewards", where)
    term = _flags(ep.get("terminations"), "terminations", where)
    trunc = _flags(ep.get("truncations"), "truncations", where)
    T = len(acts)
    if T < 1:
        raise DatasetError(f"{where}: it has no steps; every episode takes at least one action")
    if len(obs) != T + 1 or len(rewards) != T or len(term) != T or len(trunc) != T:
        raise DatasetError(f"{where}: it has {len(obs)} observations, {T} actions, {len(rewards)} rewards and"
                           f" {len(term)}/{len(trunc)} end flags (expected T+1, T, T, T); the dataset is corrupt")
    if term[:-1].any() or trunc[:-1].any():
        raise DatasetError(f"{where}: it goes on after it ended (a termination or truncation before its last step);"
                           " xrl takes one episode per Minari episode")
    own = _xrl_episode(meta, where)
    try:
        return Trajectory(episode_id=int(own.get("episode_id", index)), seed=_seed(meta, where), observations=obs,
                          actions=acts, rewards=rewards, terminated=bool(term[-1]), truncated=bool(trunc[-1]),
                          collected_at_timestep=int(own.get("collected_at_timestep", FROZEN_POLICY)),
                          policy=str(own.get("policy", "unknown")),
                          checkpoint_ids=tuple(own.get("checkpoint_ids", ())),
                          checkpoint_starts=tuple(own.get("checkpoint_starts", ())))
    except ValueError as exc:
        raise DatasetError(f"{where}: {exc}; the dataset is corrupt") from None


def import_minari(source: str | os.PathLike, env_id: str | None = None, progress: ProgressFn | None = None) -> Dataset:
    """Read a Minari dataset (folder or local id) into an xrl :class:`Dataset`, refusing it whole if anything does not fit."""
    facts = read_minari_facts(source, env_id)
    spec = get_env_spec(facts.env_id)
    space = env_space_facts(facts.env_id)
    storage = _storage(facts)
    source_name = str(facts.data_path.parent)
    indices = range(facts.total_episodes)
    trajs = []
    if facts.data_format == "arrow":  # one metadata.json per episode, which Minari parses with plain json.load
        for i in indices:
            _check_json_file(facts.data_path / str(i) / "metadata.json", f"episode {i}'s metadata",
                             EPISODE_METADATA_LIMIT)
    try:
        metas = list(storage.get_episode_metadata(indices))
        for i, (ep, meta) in enumerate(zip(storage.get_episodes(indices), metas, strict=True)):
            if not isinstance(meta, dict) or not isinstance(ep, dict):
                raise DatasetError(f"{source_name}: episode {i} is malformed; the dataset is corrupt")
            trajs.append(_trajectory(ep, meta, i, spec, space.obs_dim, space.action_dim, source_name))
            if progress is not None:
                progress(i + 1, facts.total_episodes)
    except DatasetError:
        raise
    except Exception as exc:  # noqa: BLE001 - any failure of a reader of untrusted bytes is one refusal
        raise DatasetError(f"{source_name}: its {facts.data_format} data could not be read whole ({type(exc).__name__});"
                           " the Minari dataset is corrupt or truncated") from None
    if len({t.episode_id for t in trajs}) != len(trajs):
        raise DatasetError(f"{source_name}: episode ids repeat in its xrl metadata; the dataset is corrupt")
    _check_values(source_name, facts.env_id, spec, trajs)
    xrl = facts.xrl
    checkpoints = xrl.get("checkpoints")
    if not (checkpoints is None or (isinstance(checkpoints, dict) and isinstance(checkpoints.get("file"), str)
                                    and isinstance(checkpoints.get("run_id"), str)
                                    and Path(checkpoints["file"]).name == checkpoints["file"])):
        raise DatasetError(f"{source_name}: the checkpoints entry of its xrl metadata is malformed; the dataset is corrupt")
    extra = xrl.get("extra") if isinstance(xrl.get("extra"), dict) else {}
    kind = xrl.get("kind") if xrl.get("kind") in ("training", "frozen", "collected") else "collected"
    sha = xrl.get("agent_sha256") if isinstance(xrl.get("agent_sha256"), str) else None
    extra = {**extra, "minari": {"dataset_id": facts.dataset_id, "data_format": facts.data_format,
                                 "episodes_without_seed": sum(not t.replayable for t in trajs)}}
    return Dataset(env_id=facts.env_id, trajectories=trajs, kind=kind, agent_sha256=sha, extra=extra,
                   checkpoints=checkpoints)


def _check_values(source: str, env_id: str, spec, trajs: list[Trajectory]) -> None:
    """The checks xrl's Parquet loader makes (finite, inside the spaces), on the imported episodes."""
    def offsets(arrays):
        out = np.zeros(len(arrays) + 1, np.int64)
        out[1:] = np.cumsum([len(a) for a in arrays])
        return out

    obs = [t.observations for t in trajs]
    acts = [np.asarray(t.actions, np.float32).reshape(t.length, -1) if spec.is_continuous else t.actions for t in trajs]
    rews = [t.rewards for t in trajs]
    cols = {"episode_id": np.array([t.episode_id for t in trajs], np.int64), "seed": [t.seed for t in trajs],
            "return": np.array([t.episode_return for t in trajs]), "length": np.array([t.length for t in trajs])}
    with np.errstate(all="ignore"):
        check_values(source, env_id, spec, np.concatenate(obs), offsets(obs), np.concatenate(acts), offsets(acts),
                     np.concatenate(rews), offsets(rews), cols)
