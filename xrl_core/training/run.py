"""One training run in progress: the model, the episodes it records, the weights that acted, its files.

:func:`xrl_core.training.presets.train` builds a :class:`TrainingRun` and hands SB3 a
:class:`RecordingCallback`; this module imports stable-baselines3, so it is imported only to train.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback

from xrl_core.agents.agent import Agent
from xrl_core.agents.checkpoints import FILE_NAME, policy_state, save_checkpoints
from xrl_core.data.dataset import Dataset, save_dataset
from xrl_core.envs.spec import get_env_spec
from xrl_core.foundations.io import atomic_path, file_sha256
from xrl_core.training.collect import TRAIN_SEED_LIMIT, EpisodeSink, run_episodes


def save_model_atomic(model, path: Path) -> None:
    with atomic_path(path) as tmp:
        zipped = tmp.with_suffix(".zip")
        model.save(zipped)
        os.replace(zipped, tmp)


@dataclass
class TrainingRun:
    """What a run keeps between SB3's callbacks, and the files it writes from them."""

    env_id: str
    preset: str
    model: object  # the stable-baselines3 PPO being trained
    sink: EpisodeSink
    out: Path
    run_id: str
    seed: int
    eval_every: int = 0
    eval_episodes: int = 0
    weights: dict[int, tuple[int, dict]] = field(default_factory=dict)  # rollout -> (timestep, acting weights)

    def __post_init__(self) -> None:
        self.seed_rng = np.random.default_rng([self.seed, 7])

    @property
    def agent_path(self) -> Path:
        return self.out / "agent.zip"

    @property
    def training_path(self) -> Path:
        return self.out / "training.parquet"

    @property
    def checkpoints_path(self) -> Path:
        return self.out / FILE_NAME

    def rollout_started(self, num_timesteps: int) -> None:
        """The weights stay fixed while a rollout is collected: they are the policy that acts in it."""
        sink = self.sink
        sink.rollout += 1
        self.weights[sink.rollout] = (int(num_timesteps), policy_state(self.model.policy))
        # Keep only the weights a recorded episode has used or may still use: those of recorded
        # rollouts (episodes begin there) and those an open recorded episode has played in.
        in_use = sink.in_use()
        for old in [r for r in self.weights if r < sink.rollout - 1 and r % sink.record_every and r not in in_use]:
            del self.weights[old]

    def record_checkpoint_episodes(self) -> None:
        """The deterministic policy of this checkpoint, on fresh training-range seeds: the sampled
        rollouts alone rarely show how well the agent can already do (LunarLander's stochastic
        policy hovers long after its mode lands)."""
        seeds = [int(s) for s in self.seed_rng.integers(0, TRAIN_SEED_LIMIT, self.eval_episodes)]
        agent = Agent(model=self.model, spec=get_env_spec(self.env_id), algorithm="PPO")
        for traj in run_episodes(agent, self.env_id, seeds, deterministic=True, collected_at_timestep=self.sink.timestep,
                                 checkpoint_id=self.sink.rollout):
            self.sink.add(replace(traj, episode_id=self.sink.claim()))

    def write_files(self, complete: bool) -> None:
        """The agent, the needed checkpoints and the recorded episodes so far, each written atomically."""
        save_model_atomic(self.model, self.agent_path)
        if self.sink.episodes:
            needed = {i: self.weights[i] for i in sorted(self.sink.needed) if i in self.weights}
            save_checkpoints(self.checkpoints_path, self.env_id, "PPO", self.run_id, needed)
            save_dataset(self.training_dataset(complete), self.training_path)

    def training_dataset(self, complete: bool) -> Dataset:
        sink = self.sink
        return Dataset(
            env_id=self.env_id,
            trajectories=sorted(sink.episodes, key=lambda t: t.episode_id),
            kind="training",
            agent_sha256=file_sha256(self.agent_path) if self.agent_path.exists() else None,
            extra={"record_every_rollouts": sink.record_every, "complete": complete, "timesteps": sink.timestep,
                   "preset": self.preset},
            checkpoints={"file": FILE_NAME, "run_id": self.run_id},
        )


class RecordingCallback(BaseCallback):
    """SB3's hooks into a :class:`TrainingRun`: weights at each rollout, the clock, periodic files."""

    def __init__(self, run: TrainingRun, timesteps: int, n_envs: int, checkpoint_every: int,
                 progress: Callable[[int, int], None] | None = None) -> None:
        super().__init__()
        self.run, self.timesteps, self.n_envs = run, timesteps, n_envs
        self.checkpoint_every, self.progress = checkpoint_every, progress
        self.total = timesteps

    def _on_training_start(self) -> None:
        # PPO runs whole rollouts, so it steps up to the next multiple of one rollout: the bar's true total.
        rollout = int(getattr(self.model, "n_steps", 1)) * self.n_envs
        self.total = -(-self.timesteps // rollout) * rollout

    def _on_rollout_start(self) -> None:
        self.run.rollout_started(self.num_timesteps)

    def _on_step(self) -> bool:
        run, now = self.run, self.num_timesteps
        run.sink.timestep = now
        if self.progress:
            self.progress(now, self.total)
        if run.eval_every and run.eval_episodes and now % run.eval_every < self.n_envs:
            run.record_checkpoint_episodes()
        if self.checkpoint_every and now % self.checkpoint_every < self.n_envs:
            run.write_files(complete=False)
        return True
