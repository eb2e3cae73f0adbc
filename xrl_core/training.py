"""Training PPO while recording the episodes it plays, so a dataset holds good and bad behaviour.

``train`` writes into ``out_dir``: ``agent.zip`` (the final agent), ``training.parquet`` (the
episodes recorded during training), ``frozen.parquet`` (the final agent, deterministic, on fresh
seeds) and ``manifest.json``. Ctrl-C stops training early and still writes the agent and the
episodes recorded so far, atomically.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shlex
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from xrl_core.collect import (
    EVAL_SEED_BASE,
    FROZEN_SEED_BASE,
    TRAIN_SEED_LIMIT,
    EpisodeSink,
    make_recorder,
    run_episodes,
)
from xrl_core.dataset import Dataset, library_versions, save_dataset
from xrl_core.envs import get_env_spec, make_env
from xrl_core.io import atomic_path, atomic_write_text, check_writable, file_sha256

PAPER_DEFAULTS = dict(n_steps=2048, batch_size=64, gamma=0.99, gae_lambda=0.95, n_epochs=10, learning_rate=3e-4,
                      ent_coef=0.0, clip_range=0.2)


@dataclass(frozen=True)
class TrainPreset:
    """How to train and what to record.

    ``paper``: what the authors' saved agents show, SB3's PPO defaults on one env, the training
    rollouts themselves recorded (sampled actions). ``zoo``: the RL Baselines3 Zoo's tuned PPO
    values (16 envs), plus ``eval_episodes`` episodes of the deterministic policy every
    ``eval_every`` steps, which show what the policy's mode can already do.
    """

    name: str
    description: str
    hyperparams: dict  # the defaults; an env's spec may replace them (EnvSpec.train_hyperparams[name])
    eval_every: int = 0
    eval_episodes: int = 0

    def hyperparams_for(self, env_id: str) -> dict:
        return dict(get_env_spec(env_id).train_hyperparams.get(self.name, self.hyperparams))


PRESETS: dict[str, TrainPreset] = {
    "paper": TrainPreset(
        "paper", "SB3 PPO defaults, 1 env, sampled training rollouts recorded (the paper's recipe)",
        hyperparams=dict(n_envs=1, **PAPER_DEFAULTS)),
    "zoo": TrainPreset(
        "zoo", "RL Zoo tuned PPO, 16 envs, plus 8 deterministic episodes every 50k steps",
        hyperparams=dict(n_envs=16, n_steps=256, batch_size=64, gamma=0.99, gae_lambda=0.95, n_epochs=4,
                         learning_rate=3e-4, ent_coef=0.0),
        eval_every=50_000, eval_episodes=8),
}
DEFAULT_PRESET = "paper"


def get_preset(name: str) -> TrainPreset:
    from xrl_core.errors import InvalidParameterError

    if name not in PRESETS:
        raise InvalidParameterError(f"unknown training preset {name!r}; choose one of {', '.join(PRESETS)}")
    return PRESETS[name]


@dataclass
class TrainResult:
    out_dir: Path
    agent_path: Path
    training_dataset: Path
    frozen_dataset: Path | None
    manifest: dict = field(default_factory=dict)
    checkpoints: Path | None = None


def evaluate(agent, episodes: int = 20, seed_base: int = EVAL_SEED_BASE) -> dict:
    """Mean return of deterministic episodes on seeds training never used."""
    seeds = [seed_base + i for i in range(episodes)]
    trajs = run_episodes(agent, agent.env_id, seeds, deterministic=True)
    returns = np.array([t.episode_return for t in trajs])
    lengths = np.array([t.length for t in trajs])
    spec = agent.spec
    return {
        "episodes": episodes,
        "seeds": f"{seeds[0]}..{seeds[-1]}",
        "deterministic": True,
        "mean_return": float(returns.mean()),
        "std_return": float(returns.std()),
        "min_return": float(returns.min()),
        "mean_length": float(lengths.mean()),
        "success_rate": float(np.mean([spec.is_success(t.episode_return, t.terminated) for t in trajs])),
    }


def _save_model_atomic(model, path: Path) -> None:
    with atomic_path(path) as tmp:
        zipped = tmp.with_suffix(".zip")
        model.save(zipped)
        os.replace(zipped, tmp)


def train(
    env_id: str,
    timesteps: int,
    seed: int,
    out_dir: str | os.PathLike,
    record_every: int = 1,
    frozen_episodes: int = 100,
    eval_episodes: int = 20,
    hyperparams: dict | None = None,
    progress: Callable[[int, int], None] | None = None,
    checkpoint_every: int = 100_000,
    torch_threads: int = 1,
    preset: str = DEFAULT_PRESET,
    eval_every: int | None = None,
    eval_checkpoint_episodes: int | None = None,
) -> TrainResult:
    """Train PPO under ``preset`` and record the episodes that begin in every ``record_every``-th rollout.

    Writes ``agent.zip``, ``training.parquet``, ``checkpoints.npz`` (the weights of every rollout
    a recorded episode was played in), ``frozen.parquet`` and ``manifest.json`` into ``out_dir``.
    ``checkpoint_every`` steps the files written so far are saved (0: only at the end).
    """
    import uuid

    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.vec_env import DummyVecEnv

    from xrl_core.agents import Agent, load_agent
    from xrl_core.checkpoints import FILE_NAME, policy_state, save_checkpoints

    spec = get_env_spec(env_id)
    recipe = get_preset(preset)
    eval_every = recipe.eval_every if eval_every is None else int(eval_every)
    eval_checkpoint_episodes = recipe.eval_episodes if eval_checkpoint_episodes is None else int(eval_checkpoint_episodes)
    out = Path(out_dir)
    check_writable(out / "manifest.json")
    torch.set_num_threads(torch_threads)
    hp = recipe.hyperparams_for(env_id)
    hp.update(hyperparams or {})
    n_envs = int(hp.pop("n_envs"))
    sink = EpisodeSink(record_every=max(1, int(record_every)))
    run_id = uuid.uuid4().hex

    def factory(i: int):
        return lambda: Monitor(make_recorder(make_env(env_id), sink, seed=seed * 1000 + i))

    venv = DummyVecEnv([factory(i) for i in range(n_envs)])
    venv.seed(seed)
    model = PPO("MlpPolicy", venv, seed=seed, device="cpu", verbose=0, **hp)
    agent_path = out / "agent.zip"
    training_path = out / "training.parquet"
    checkpoints_path = out / FILE_NAME
    weights: dict[int, tuple[int, dict]] = {}  # every rollout's weights; only the needed ones are written

    def write_files(complete: bool) -> None:
        _save_model_atomic(model, agent_path)
        if sink.episodes:
            needed = {i: weights[i] for i in sorted(sink.needed) if i in weights}
            save_checkpoints(checkpoints_path, env_id, "PPO", run_id, needed)
            save_dataset(_training_dataset(env_id, sink, agent_path, complete, run_id, recipe.name), training_path)

    seed_rng = np.random.default_rng([seed, 7])

    def record_checkpoint_episodes() -> None:
        # The deterministic policy of this checkpoint, on fresh training-range seeds: the sampled
        # rollouts alone rarely show how well the agent can already do (LunarLander's stochastic
        # policy hovers long after its mode lands).
        seeds = [int(s) for s in seed_rng.integers(0, TRAIN_SEED_LIMIT, eval_checkpoint_episodes)]
        agent = Agent(model=model, spec=spec, algorithm="PPO")
        for traj in run_episodes(agent, env_id, seeds, deterministic=True, collected_at_timestep=sink.timestep,
                                 checkpoint_id=sink.rollout):
            sink.add(dataclasses.replace(traj, episode_id=sink.claim()))

    class Clock(BaseCallback):
        def _on_rollout_start(self) -> None:
            # The weights stay fixed while a rollout is collected: they are the policy that acts in it.
            sink.rollout += 1
            weights[sink.rollout] = (int(self.num_timesteps), policy_state(self.model.policy))
            # Keep only the weights a recorded episode has used or may still use: those of recorded
            # rollouts (episodes begin there) and those an open recorded episode has played in.
            in_use = sink.in_use()
            for old in [r for r in weights if r < sink.rollout - 1 and r % sink.record_every and r not in in_use]:
                del weights[old]

        def _on_step(self) -> bool:
            sink.timestep = self.num_timesteps
            if progress:
                progress(self.num_timesteps, timesteps)
            if eval_every and eval_checkpoint_episodes and self.num_timesteps % eval_every < n_envs:
                record_checkpoint_episodes()
            if checkpoint_every and self.num_timesteps % checkpoint_every < n_envs:
                write_files(complete=False)
            return True

    started = time.time()
    interrupted = False
    try:
        model.learn(total_timesteps=timesteps, callback=Clock())
    except KeyboardInterrupt:
        interrupted = True
    wall = time.time() - started
    write_files(complete=not interrupted)

    agent = load_agent(agent_path, env_id)
    evaluation = evaluate(agent, eval_episodes) if not interrupted else None
    frozen_path = None
    if frozen_episodes and not interrupted:
        seeds = [FROZEN_SEED_BASE + i for i in range(frozen_episodes)]
        trajs = run_episodes(agent, env_id, seeds, deterministic=True)
        frozen = Dataset(env_id=env_id, trajectories=trajs, kind="frozen", agent_sha256=agent.sha256,
                         extra={"policy": "deterministic", "first_seed": seeds[0]})
        frozen_path = save_dataset(frozen, out / "frozen.parquet")
    manifest = {
        "command": _command_line(),
        "env_id": env_id,
        "algorithm": "PPO",
        "preset": recipe.name,
        "preset_description": recipe.description,
        "timesteps_requested": timesteps,
        "timesteps_done": int(model.num_timesteps),
        "interrupted": interrupted,
        "seed": seed,
        "run_id": run_id,
        "n_envs": n_envs,
        "hyperparameters": hp,
        "record_every_rollouts": sink.record_every,
        "rollouts": sink.rollout + 1,
        "checkpoint_evaluation": {"every": eval_every, "episodes": eval_checkpoint_episodes, "deterministic": True},
        "episodes_played": sink.next_index,
        "episodes_recorded": len(sink.episodes),
        "checkpoints_saved": len(sink.needed),
        "wall_time_s": round(wall, 1),
        "final_evaluation": evaluation,
        "agent_sha256": file_sha256(agent_path),
        "versions": {**library_versions(), "torch": torch.__version__, "python": sys.version.split()[0]},
        "files": {"agent": "agent.zip", "training": "training.parquet",
                  "checkpoints": FILE_NAME if sink.episodes else None,
                  "frozen": frozen_path.name if frozen_path else None},
    }
    atomic_write_text(out / "manifest.json", json.dumps(manifest, indent=2) + "\n")
    return TrainResult(out, agent_path, training_path, frozen_path, manifest, checkpoints_path if sink.episodes else None)


def _command_line() -> str:
    argv = list(sys.argv)
    if argv and (argv[0].endswith(("xrl", os.path.join("cli", "main.py")))):
        argv[0] = "xrl"  # the console script, however it was launched
    return " ".join(shlex.quote(a) for a in argv)


def _training_dataset(env_id: str, sink: EpisodeSink, agent_path: Path, complete: bool, run_id: str,
                      preset: str) -> Dataset:
    from xrl_core.checkpoints import FILE_NAME

    episodes = sorted(sink.episodes, key=lambda t: t.episode_id)
    return Dataset(
        env_id=env_id,
        trajectories=episodes,
        kind="training",
        agent_sha256=file_sha256(agent_path) if agent_path.exists() else None,
        extra={"record_every_rollouts": sink.record_every, "complete": complete, "timesteps": sink.timestep,
               "preset": preset},
        checkpoints={"file": FILE_NAME, "run_id": run_id},
    )
