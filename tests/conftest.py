"""Shared fixtures: an isolated cache per test session and tiny real agents trained on the spot."""

from __future__ import annotations

import os

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

import pytest

from xrl_core.envs.spec import ENVS


@pytest.fixture(autouse=True)
def _isolated_cache(tmp_path_factory, monkeypatch):
    """Point the disk cache at a temp dir so tests never see each other's (or a user's) results."""
    monkeypatch.setenv("XRL_CACHE_DIR", str(tmp_path_factory.getbasetemp() / "xrl_cache"))


@pytest.fixture(autouse=True)
def _plugins_stay_in_their_test(monkeypatch):
    """What one test loads as a plugin (or names in XRL_PLUGINS / XRL_ENV_MODULES) is forgotten after it:
    load_plugins writes every module it loaded into XRL_PLUGINS for the processes xrl starts, and a module
    a test made in its temp dir cannot be imported by a later test's walker."""
    from xrl_core.foundations import plugins

    monkeypatch.setattr(plugins, "_loaded", list(plugins._loaded))
    for name in (plugins.ENV_VAR, "XRL_ENV_MODULES"):
        if name in os.environ:
            monkeypatch.setenv(name, os.environ[name])
        else:
            monkeypatch.delenv(name, raising=False)


# Every test of the hostile-input suites (test_hostile_*.py, test_fuzz_*.py) under a memory bound, beside
# pytest-timeout's time limit: a case that makes xrl allocate without end fails its test with MemoryError (or
# torch's "can't allocate memory") instead of taking the machine down. RLIMIT_DATA counts the private writable
# memory a process maps (heap and anonymous mmaps, what numpy, torch and zlib allocate), not address space
# merely reserved (torch and glibc reserve gigabytes), so the bound is what the test may use beyond what the
# process already holds when it starts. Child processes the test starts inherit it.
HOSTILE_MEMORY_MB = int(os.environ.get("XRL_HOSTILE_MEMORY_MB", "1536"))


def _private_data_bytes() -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmData:"):
                return int(line.split()[1]) * 1024
    return 0


@pytest.fixture(autouse=True)
def _hostile_memory_bound(request):
    name = getattr(request.module, "__name__", "").rsplit(".", 1)[-1]
    try:
        import resource
    except ImportError:  # not on this platform: the time limit still holds
        resource = None
    if not name.startswith(("test_hostile_", "test_fuzz_")) or resource is None or HOSTILE_MEMORY_MB <= 0 \
            or not os.path.exists("/proc/self/status"):
        yield
        return
    soft, hard = resource.getrlimit(resource.RLIMIT_DATA)
    limit = _private_data_bytes() + HOSTILE_MEMORY_MB * 2**20
    if hard != resource.RLIM_INFINITY:
        limit = min(limit, hard)
    if soft != resource.RLIM_INFINITY:
        limit = min(limit, soft)
    resource.setrlimit(resource.RLIMIT_DATA, (limit, hard))
    try:
        yield limit
    finally:
        resource.setrlimit(resource.RLIMIT_DATA, (soft, hard))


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
    from xrl_core.training.presets import train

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
