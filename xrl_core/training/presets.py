"""Training PPO while recording the episodes it plays, so a dataset holds good and bad behaviour.

``train`` writes into ``out_dir``: ``agent.zip`` (the final agent), ``training.parquet`` (the
episodes recorded during training), ``frozen.parquet`` (the final agent, deterministic, on fresh
seeds) and ``manifest.json``. Ctrl-C stops training early and still writes the agent and the
episodes recorded so far, atomically.
"""

from __future__ import annotations

import json
import os
import shlex
import sys
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from xrl_core.agents.agent import load_agent
from xrl_core.agents.checkpoints import FILE_NAME
from xrl_core.data.dataset import Dataset, library_versions, save_dataset
from xrl_core.envs.spec import get_env_spec, make_env
from xrl_core.foundations.errors import InvalidParameterError, OutputPathError
from xrl_core.foundations.io import atomic_write_text, check_writable, file_sha256
from xrl_core.foundations.lazy import lazy_import
from xrl_core.foundations.staged_dir import staged_replacement
from xrl_core.training.collect import EVAL_SEED_BASE, FROZEN_SEED_BASE, EpisodeSink, make_recorder, run_episodes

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


RUN_FILES = ("agent.zip", "training.parquet", "checkpoints.npz", "frozen.parquet", "manifest.json")


def check_run_dir(out: str | os.PathLike, overwrite: bool = False) -> Path:
    """Refuse a ``--out`` folder that already holds a training run, before any training: replacing one
    silently would lose it (and mix its files with the new run's)."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise OutputPathError(f"--out {out} is a file; train writes a folder (agent.zip, datasets, manifest)")
    found = [name for name in RUN_FILES if (out / name).exists()]
    if found and not overwrite:
        raise OutputPathError(f"--out {out} already holds a training run ({', '.join(found)}); choose a new folder,"
                              " or pass --overwrite to replace that run")
    return out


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
    overwrite: bool = False,
) -> TrainResult:
    """Train PPO under ``preset`` and record the episodes that begin in every ``record_every``-th rollout.

    Writes ``agent.zip``, ``training.parquet``, ``checkpoints.npz`` (the weights of every rollout
    a recorded episode was played in), ``frozen.parquet`` and ``manifest.json`` into ``out_dir``.
    ``checkpoint_every`` steps the files written so far are saved (0: only at the end). A folder
    that already holds a run is refused unless ``overwrite``: the new run is then written into a folder
    beside it and swapped in whole at the end (xrl_core.foundations.staged_dir), so a run that fails or is killed
    leaves the old one intact, and none of the old run's files (e.g. an old ``frozen.parquet``) is left
    beside the new run's; other files in the folder are kept.
    """
    torch = lazy_import("torch")
    PPO = lazy_import("stable_baselines3").PPO
    Logger = lazy_import("stable_baselines3.common.logger").Logger
    DummyVecEnv = lazy_import("stable_baselines3.common.vec_env").DummyVecEnv
    run_module = lazy_import("xrl_core.training.run")  # imports SB3: its callback subclasses SB3's

    recipe = get_preset(preset)
    out = Path(out_dir)
    check_run_dir(out, overwrite)
    check_writable(out / "manifest.json")
    if overwrite and any((out / name).exists() for name in RUN_FILES):
        # The new run is written beside the old one and swapped in at the end: a run that fails or is
        # killed leaves the old run as it was (issue 30: --overwrite deleted it first).
        with staged_replacement(out, RUN_FILES) as stage:
            result = train(env_id, timesteps, seed, stage, record_every, frozen_episodes, eval_episodes, hyperparams,
                           progress, checkpoint_every, torch_threads, preset, eval_every, eval_checkpoint_episodes)
        return _moved(result, out)
    torch.set_num_threads(torch_threads)
    hp = recipe.hyperparams_for(env_id)
    hp.update(hyperparams or {})
    n_envs = int(hp.pop("n_envs"))
    sink = EpisodeSink(record_every=max(1, int(record_every)))
    venv = DummyVecEnv([_recorded_env(env_id, sink, seed * 1000 + i) for i in range(n_envs)])
    venv.seed(seed)
    model = PPO("MlpPolicy", venv, seed=seed, device="cpu", verbose=0, **hp)
    # A logger with no outputs: SB3's default makes a /tmp/SB3-<time> folder on every learn() and leaves it.
    model.set_logger(Logger(folder=None, output_formats=[]))
    run = run_module.TrainingRun(env_id, recipe.name, model, sink,
                      out, uuid.uuid4().hex, seed,
                      eval_every=recipe.eval_every if eval_every is None else int(eval_every),
                      eval_episodes=recipe.eval_episodes if eval_checkpoint_episodes is None else int(eval_checkpoint_episodes))
    started = time.time()
    interrupted = False
    try:
        run.model.learn(total_timesteps=timesteps, callback=run_module.RecordingCallback(run, timesteps, n_envs, checkpoint_every, progress))
    except KeyboardInterrupt:
        interrupted = True
    wall = time.time() - started
    run.write_files(complete=not interrupted)

    agent = load_agent(run.agent_path, env_id)
    evaluation = evaluate(agent, eval_episodes) if not interrupted else None
    frozen_path = None
    if frozen_episodes and not interrupted:
        frozen_path = save_dataset(frozen_dataset(agent, frozen_episodes), out / "frozen.parquet")
    manifest = _manifest(run, recipe, timesteps, interrupted, n_envs, hp, wall, evaluation, frozen_path)
    atomic_write_text(out / "manifest.json", json.dumps(manifest, indent=2) + "\n")
    return TrainResult(out, run.agent_path, run.training_path, frozen_path, manifest,
                       run.checkpoints_path if sink.episodes else None)


def _moved(result: TrainResult, out: Path) -> TrainResult:
    """``result`` with its paths in ``out``, where its folder was swapped."""
    def here(path):
        return None if path is None else out / Path(path).name

    return replace(result, out_dir=out, agent_path=here(result.agent_path), training_dataset=here(result.training_dataset),
                   frozen_dataset=here(result.frozen_dataset), checkpoints=here(result.checkpoints))


def _recorded_env(env_id: str, sink: EpisodeSink, seed: int):
    Monitor = lazy_import("stable_baselines3.common.monitor").Monitor

    return lambda: Monitor(make_recorder(make_env(env_id), sink, seed=seed))


def frozen_dataset(agent, episodes: int) -> Dataset:
    """The final agent, deterministic, on fresh seeds (FROZEN_SEED_BASE onwards)."""
    seeds = [FROZEN_SEED_BASE + i for i in range(episodes)]
    trajs = run_episodes(agent, agent.env_id, seeds, deterministic=True)
    return Dataset(env_id=agent.env_id, trajectories=trajs, kind="frozen", agent_sha256=agent.sha256,
                   extra={"policy": "deterministic", "first_seed": seeds[0]})


def _manifest(run, recipe: TrainPreset, timesteps: int, interrupted: bool, n_envs: int, hp: dict, wall: float,
              evaluation: dict | None, frozen_path: Path | None) -> dict:
    torch = lazy_import("torch")

    sink = run.sink
    return {
        "command": _command_line(),
        "env_id": run.env_id,
        "algorithm": "PPO",
        "preset": recipe.name,
        "preset_description": recipe.description,
        "timesteps_requested": timesteps,
        "timesteps_done": int(run.model.num_timesteps),
        "interrupted": interrupted,
        "seed": run.seed,
        "run_id": run.run_id,
        "n_envs": n_envs,
        "hyperparameters": hp,
        "record_every_rollouts": sink.record_every,
        "rollouts": sink.rollout + 1,
        "checkpoint_evaluation": {"every": run.eval_every, "episodes": run.eval_episodes, "deterministic": True},
        "episodes_played": sink.next_index,
        "episodes_recorded": len(sink.episodes),
        "checkpoints_saved": len(sink.needed),
        "wall_time_s": round(wall, 1),
        "final_evaluation": evaluation,
        "agent_sha256": file_sha256(run.agent_path),
        "versions": {**library_versions(), "torch": torch.__version__, "python": sys.version.split()[0]},
        "files": {"agent": "agent.zip", "training": "training.parquet",
                  "checkpoints": FILE_NAME if sink.episodes else None,
                  "frozen": frozen_path.name if frozen_path else None},
    }


def _command_line() -> str:
    argv = list(sys.argv)
    if argv and (argv[0].endswith(("xrl", os.path.join("cli", "main.py")))):
        argv[0] = "xrl"  # the console script, however it was launched
    return " ".join(shlex.quote(a) for a in argv)
