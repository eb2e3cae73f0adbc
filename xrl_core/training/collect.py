"""Recording episodes: from a frozen agent (``collect``) or while an agent trains (``EpisodeRecorder``)."""

from __future__ import annotations

from dataclasses import dataclass, field

import gymnasium as gym
import numpy as np

from xrl_core.agents.agent import Agent, Policy
from xrl_core.data.dataset import Dataset
from xrl_core.data.trajectory import FROZEN_POLICY, Trajectory
from xrl_core.engines.lockstep import LiveRollout, lockstep
from xrl_core.engines.spec import BranchSpec
from xrl_core.envs.spec import get_env_spec, make_env
from xrl_core.foundations.progress import ProgressFn

# Seeds training draws for its episodes lie below TRAIN_SEED_LIMIT; evaluation and frozen
# collection use seeds at or above it, so they never repeat a training episode.
TRAIN_SEED_LIMIT = 2**30
EVAL_SEED_BASE = TRAIN_SEED_LIMIT
FROZEN_SEED_BASE = TRAIN_SEED_LIMIT + 10_000


def run_episodes(
    policy: Policy,
    env_id: str,
    seeds: list[int],
    deterministic: bool = True,
    rng_seed: int = 0,
    first_episode_id: int = 0,
    batch: int = 16,
    progress: ProgressFn | None = None,
    collected_at_timestep: int = FROZEN_POLICY,
    checkpoint_id: int | None = None,
) -> list[Trajectory]:
    """Play one episode per seed, ``batch`` envs in lockstep with one policy call per tick.

    The stepping loop is the counterfactual engine's (:func:`xrl_core.engines.lockstep`). A sampled
    episode draws its noise from its own generator (seeded by ``rng_seed``, its seed and its index),
    so it does not depend on the batch or on the other episodes. ``checkpoint_id`` names the training
    checkpoint ``policy`` is, if it is one.
    """
    first_obs: dict[int, np.ndarray] = {}

    def start(item) -> LiveRollout:
        i, seed = item
        env = make_env(env_id)
        obs, _ = env.reset(seed=int(seed))
        first_obs[i] = obs
        rng = None if deterministic else np.random.default_rng([int(rng_seed), int(seed), i])
        return LiveRollout(i, BranchSpec(0), policy, env, obs, {}, rng)

    items = [(i, int(s)) for i, s in enumerate(seeds)]
    ended = lockstep(items, start, get_env_spec(env_id), stochastic=not deterministic,
                     batch=max(1, min(batch, len(items))), progress=progress, pad=False)
    out: list[Trajectory | None] = [None] * len(seeds)
    for b, terminated, truncated in ended:
        i = b.index
        out[i] = Trajectory(
            episode_id=first_episode_id + i,
            seed=int(seeds[i]),
            observations=np.asarray([first_obs.pop(i), *b.obs_l], dtype=np.float32),
            actions=np.asarray(b.acts),
            rewards=np.asarray(b.rews, dtype=np.float64),
            terminated=terminated,
            truncated=truncated,
            collected_at_timestep=collected_at_timestep,
            policy="deterministic" if deterministic else "stochastic",
            checkpoint_ids=() if checkpoint_id is None else (int(checkpoint_id),),
            checkpoint_starts=() if checkpoint_id is None else (0,),
        )
    return [t for t in out if t is not None]


def collect(
    agent: Agent,
    episodes: int,
    seed: int = 0,
    stochastic: bool = False,
    progress: ProgressFn | None = None,
    kind: str = "collected",
) -> Dataset:
    """A dataset of ``episodes`` episodes of ``agent``; episode i is reset with seed ``seed + i``."""
    seeds = [seed + i for i in range(episodes)]
    trajs = run_episodes(agent, agent.env_id, seeds, deterministic=not stochastic, rng_seed=seed, progress=progress)
    return Dataset(
        env_id=agent.env_id,
        trajectories=trajs,
        kind=kind,
        agent_sha256=agent.sha256,
        extra={"policy": "stochastic" if stochastic else "deterministic", "first_seed": seed},
    )


@dataclass
class EpisodeSink:
    """Shared by every recorder of one training run: the clock, the rollout, the id counter, the episodes.

    Episodes are recorded when they begin in a recorded rollout (every ``record_every``-th), so
    only those rollouts' checkpoints (and the next one, for episodes that run across a rollout
    boundary) need saving; ``needed`` collects the checkpoint ids the recorded episodes name.
    """

    record_every: int = 1
    timestep: int = 0
    rollout: int = -1  # the training rollout being collected (the checkpoint id of the acting weights)
    next_index: int = 0
    episodes: list[Trajectory] = field(default_factory=list)
    needed: set[int] = field(default_factory=set)
    running: dict[int, list[int]] = field(default_factory=dict)  # recorder -> checkpoint ids of its open episode

    def in_use(self) -> set[int]:
        """Checkpoint ids a recorded episode has named or an open one has played so far."""
        return self.needed.union(*self.running.values())

    def claim(self) -> int:
        index = self.next_index
        self.next_index += 1
        return index

    @property
    def recording(self) -> bool:
        return self.rollout >= 0 and self.rollout % self.record_every == 0

    def add(self, traj: Trajectory) -> None:
        self.episodes.append(traj)
        self.needed.update(int(i) for i in traj.checkpoint_ids)


def make_recorder(env, sink: EpisodeSink, seed: int):
    """Wrap ``env`` so the episodes that begin in recorded rollouts are kept with an explicit reset seed.

    A reset without a seed (SB3's auto-reset) draws one from this recorder's own generator and
    passes it to the env, so each recorded episode replays from its seed and actions. Each step
    notes the rollout (checkpoint) whose weights chose its action.
    """
    class EpisodeRecorder(gym.Wrapper):
        def __init__(self, inner):
            super().__init__(inner)
            self._rng = np.random.default_rng(seed)
            self._buf = None

        def reset(self, *, seed=None, options=None):
            if seed is None:
                seed = int(self._rng.integers(0, TRAIN_SEED_LIMIT))
            obs, info = self.env.reset(seed=int(seed), options=options)
            # Whether to keep it is decided at its first step: SB3 resets inside the last step of
            # the previous episode, possibly one rollout before the first action is chosen.
            self._buf = {"index": sink.claim(), "seed": int(seed), "t0": sink.timestep, "obs": [obs], "act": [],
                         "rew": [], "ids": [], "starts": [], "keep": None}
            return obs, info

        def step(self, action):
            obs, reward, terminated, truncated, info = self.env.step(action)
            buf = self._buf
            if buf is not None and buf["keep"] is None:
                buf["keep"] = sink.recording
                buf["t0"] = sink.timestep
            if buf is not None and buf["keep"]:
                if not buf["ids"] or buf["ids"][-1] != sink.rollout:
                    buf["ids"].append(int(sink.rollout))
                    buf["starts"].append(len(buf["act"]))
                    sink.running[id(self)] = buf["ids"]
                buf["obs"].append(obs)
                buf["act"].append(np.array(action, copy=True))
                buf["rew"].append(float(reward))
                if terminated or truncated:
                    sink.add(
                        Trajectory(
                            episode_id=buf["index"],
                            seed=buf["seed"],
                            observations=np.asarray(buf["obs"], dtype=np.float32),
                            actions=np.asarray(buf["act"]),
                            rewards=np.asarray(buf["rew"], dtype=np.float64),
                            terminated=bool(terminated),
                            truncated=bool(truncated),
                            collected_at_timestep=int(buf["t0"]),
                            policy="stochastic",
                            checkpoint_ids=tuple(buf["ids"]),
                            checkpoint_starts=tuple(buf["starts"]),
                        )
                    )
            if terminated or truncated:
                self._buf = None
                sink.running.pop(id(self), None)
            return obs, reward, terminated, truncated, info

    return EpisodeRecorder(env)
