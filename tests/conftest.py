"""Shared fixtures: an isolated cache per test session and tiny real agents trained on the spot."""

from __future__ import annotations

import os

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

import pytest

from xrl_core.envs import ENVS


@pytest.fixture(autouse=True)
def _isolated_cache(tmp_path_factory, monkeypatch):
    """Point the disk cache at a temp dir so tests never see each other's (or a user's) results."""
    monkeypatch.setenv("XRL_CACHE_DIR", str(tmp_path_factory.getbasetemp() / "xrl_cache"))


@pytest.fixture(autouse=True)
def _plugins_stay_in_their_test(monkeypatch):
    """What one test loads as a plugin (or names in XRL_PLUGINS / XRL_ENV_MODULES) is forgotten after it:
    load_plugins writes every module it loaded into XRL_PLUGINS for the processes xrl starts, and a module
    a test made in its temp dir cannot be imported by a later test's walker."""
    from xrl_core import plugins

    monkeypatch.setattr(plugins, "_loaded", list(plugins._loaded))
    for name in (plugins.ENV_VAR, "XRL_ENV_MODULES"):
        if name in os.environ:
            monkeypatch.setenv(name, os.environ[name])
        else:
            monkeypatch.delenv(name, raising=False)


@pytest.fixture(scope="session", autouse=True)
def _sb3_logs_in_tmp(tmp_path_factory):
    """Agents trained by the tests with SB3 directly log into the session's temp dir, not /tmp/SB3-<time>."""
    os.environ["SB3_LOGDIR"] = str(tmp_path_factory.getbasetemp() / "sb3_logs")


_TINY = {}


@pytest.fixture(scope="session")
def tiny_run(tmp_path_factory):
    """``tiny_run(env_id)``: a real PPO trained for 2048 steps, with its training and frozen datasets.

    Trained once per env per session; returns the ``TrainResult`` (agent_path, training_dataset,
    frozen_dataset, manifest).
    """
    from xrl_core.training import train

    def make(env_id: str):
        if env_id not in _TINY:
            out = tmp_path_factory.mktemp(env_id.replace("-", "_"))
            _TINY[env_id] = train(env_id, timesteps=2048, seed=0, out_dir=out, record_every=1,
                                  frozen_episodes=4, eval_episodes=2, hyperparams={"n_steps": 512, "n_epochs": 1},
                                  checkpoint_every=0)
        return _TINY[env_id]

    return make


@pytest.fixture(scope="session")
def tiny_assets(tiny_run, tmp_path_factory):
    """``tiny_assets(env_id)``: an assets root laid out like ``assets/`` (``<env id>/agent.zip,
    training.parquet, checkpoints.npz, frozen.parquet, manifest.json``) from :func:`tiny_run`."""
    import shutil

    root = tmp_path_factory.mktemp("tiny_assets")

    def make(env_id: str):
        folder = root / env_id
        if not folder.exists():
            run = tiny_run(env_id)
            folder.mkdir()
            for name in ("agent.zip", "training.parquet", "checkpoints.npz", "frozen.parquet", "manifest.json"):
                if (run.out_dir / name).exists():
                    shutil.copy(run.out_dir / name, folder / name)
        return root

    return make


ENV_IDS = ENVS.names()
