"""Envs for processes that fork: as ``gym.make`` builds them, with as little else loaded as possible.

Shared by the two walkers that copy env states by forking (the lookahead Q-estimator's and the
rollout server's): every fork copies the walker's page tables, so its size sets the cost of a copy.
"""

from __future__ import annotations


def make_branch_env(env_id: str):
    """The env as ``gym.make`` builds it (entry point, kwargs, time limit), loaded lean when possible.

    Every fork copies this process's page tables, so its size sets the cost of a branch. Importing
    ``gymnasium.envs.box2d.lunar_lander`` normally runs the box2d package's ``__init__``, which
    imports CarRacing and with it pygame and SDL: about half the mappings of this process, for
    nothing. So the entry point's module file is loaded on its own, under a private name. Where
    that is not possible the env comes from ``make_env``. Either way the walker checks every
    observation against the recorded one, so a difference could not pass unnoticed.
    """
    import importlib.util
    from pathlib import Path

    import gymnasium as gym
    from gymnasium.wrappers import TimeLimit

    from xrl_core.envs.spec import ENVS, load_env_modules, make_env
    from xrl_core.foundations.plugins import load_listed_plugins

    # The user's plugins and env modules, passed down through XRL_PLUGINS and XRL_ENV_MODULES: either
    # may register the env.
    load_listed_plugins()
    load_env_modules()
    try:
        spec = gym.spec(env_id)
        module_name, _, attr = str(spec.entry_point).partition(":")
        top, *rest = module_name.split(".")
        root = Path(importlib.import_module(top).__file__).parent
        path = root.joinpath(*rest[:-1], rest[-1] + ".py") if rest else None
        if path is None or not path.is_file() or not attr:
            return make_env(env_id)
        loader_spec = importlib.util.spec_from_file_location(f"_xrl_branch_{rest[-1]}", path)
        module = importlib.util.module_from_spec(loader_spec)
        loader_spec.loader.exec_module(module)
        # A derived spec adds no kwargs; deriving it here would only cost the walker a probe.
        extra = ENVS[env_id].make_kwargs if env_id in ENVS else {}
        env = getattr(module, attr)(**{**spec.kwargs, **extra})
        return TimeLimit(env, spec.max_episode_steps) if spec.max_episode_steps else env
    except Exception:
        return make_env(env_id)
