"""The in-memory dataset: many trajectories of one env, with file-level metadata."""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from pathlib import Path

import gymnasium
import numpy as np

from xrl_core import __version__
from xrl_core.data.trajectory import Trajectory
from xrl_core.foundations.errors import TrajectoryNotFoundError
from xrl_core.foundations.lazy import lazy_import


def library_versions() -> dict[str, str]:
    stable_baselines3 = lazy_import("stable_baselines3")

    return {
        "gymnasium_version": gymnasium.__version__,
        "sb3_version": stable_baselines3.__version__,
        "xrl_version": __version__,
    }


@dataclass
class Dataset:
    """Many trajectories of one env, with file-level metadata."""

    env_id: str
    trajectories: list[Trajectory]
    kind: str = "collected"
    agent_sha256: str | None = None
    extra: dict = field(default_factory=dict)
    metadata: dict = field(default_factory=dict)  # as read from a file; rebuilt on save
    path: Path | None = None
    checkpoints: dict | None = None  # {"file": name beside the dataset, "run_id": ...} of a training run

    @property
    def has_checkpoints(self) -> bool:
        return bool(self.checkpoints) and any(t.checkpoint_ids for t in self.trajectories)

    def __len__(self) -> int:
        return len(self.trajectories)

    def __iter__(self):
        return iter(self.trajectories)

    def __repr__(self) -> str:
        return f"Dataset(env_id={self.env_id!r}, kind={self.kind!r}, episodes={len(self)}, steps={self.total_steps})"

    @property
    def unreplayable_ids(self) -> list[int]:
        """Episodes without a recorded reset seed: they rank, but cannot be replayed, branched or rendered."""
        return [t.episode_id for t in self.trajectories if not t.replayable]

    @property
    def total_steps(self) -> int:
        return int(sum(t.length for t in self.trajectories))

    def by_id(self, episode_id: int) -> Trajectory:
        for traj in self.trajectories:
            if traj.episode_id == int(episode_id):
                return traj
        ids = [t.episode_id for t in self.trajectories]
        span = f"{min(ids)}..{max(ids)}" if ids else "none"
        raise TrajectoryNotFoundError(
            f"episode {episode_id} is not in this dataset ({len(ids)} episodes, ids {span});"
            " list them with `xrl rank` or `xrl info`"
        )

    def returns(self) -> np.ndarray:
        return np.array([t.episode_return for t in self.trajectories], dtype=np.float64)

    def lengths(self) -> np.ndarray:
        return np.array([t.length for t in self.trajectories], dtype=np.int64)

    def episode_columns(self) -> dict:
        """The per-episode scalars as columns (what :class:`~xrl_core.data.dataset.parquet.EpisodeFacts` holds)."""
        ts = self.trajectories
        return {
            "episode_id": np.array([t.episode_id for t in ts], dtype=np.int64),
            "seed": [t.seed for t in ts],
            "return": self.returns(),
            "length": self.lengths(),
            "terminated": np.array([t.terminated for t in ts], dtype=bool),
            "truncated": np.array([t.truncated for t in ts], dtype=bool),
            "collected_at_timestep": np.array([t.collected_at_timestep for t in ts], dtype=np.int64),
        }

    def content_key(self) -> str:
        """A hash of the episodes' content, for caches."""
        h = content_hasher(self.env_id)
        for t in self.trajectories:
            hash_trajectory(h, t)
        return h.hexdigest()[:16]


def content_hasher(env_id: str):
    """The running hash of :meth:`Dataset.content_key`; feed it every episode with :func:`hash_trajectory`
    (a streamed read hashes episode after episode and ends with the same key)."""
    return hashlib.sha256(b"dataset-v2:" + env_id.encode())


def hash_trajectory(h, t: Trajectory) -> None:
    # Every column that changes a result: a dataset whose rewards or end flags were edited is another one.
    # An unknown seed hashes as -1, which no recorded seed is (seeds are >= 0).
    h.update(np.int64([t.episode_id, -1 if t.seed is None else t.seed, t.length, t.collected_at_timestep,
                       int(t.terminated), int(t.truncated)]).tobytes())
    h.update(str(t.policy).encode() + b"\0")
    h.update(np.int64([*t.checkpoint_ids, -1, *t.checkpoint_starts]).tobytes())
    for column in (t.actions, t.observations, np.asarray(t.rewards, np.float64)):
        column = np.ascontiguousarray(column)
        h.update(str((column.dtype.str, column.shape)).encode())
        h.update(column.tobytes())
