"""The one place an import waits until it is used: the heavy dependencies and the optional extras.

Every other import of xrl_core and the dashboard sits at the top of its module, so the import graph a
reader sees (and ``tests/test_import_layers.py`` holds) is the whole graph. Two kinds of dependency wait:

- **heavy**: importing them costs the CLI's start and the dashboard's first page measurable time on
  these 2-core machines (``python -X importtime``): torch 1.4 s, stable-baselines3 1.5 s (torch
  included), scipy.stats 0.8 s (scipy.special 0.2 s), pandas 0.4 s, altair 0.3 s. Most commands and pages
  never need them: the first page reads stored rankings, not the agent.
- **optional**: extras a user may not have installed (``xrl[ray]``, ``xrl[minari]`` with h5py,
  ``xrl[mujoco]``, and gymnasium's MuJoCo envs, which import it; the video and chart exporters). Importing them when used lets every other command
  work without them, and the caller turns the ImportError into one line that names the extra.

``lazy_import(name)`` is ``importlib.import_module(name)`` for those names only: asking it for anything
else is a programming error, so a new lazy import is a decision written into :data:`LAZY`.
Two processes are exempt: ``engines/lean_env.py`` and ``engines/lookahead_worker.py`` are exec'd as lean
walkers and import what they need when they need it (that is their speed).
"""

from __future__ import annotations

import importlib
from types import ModuleType

# Two of xrl's own modules import a heavy dependency at module level and are heavy themselves:
# xrl_core.training.run (its callback subclasses stable-baselines3's BaseCallback) and xrl_core.explain.charts
# (altair charts of pandas frames; the CLI's report is the only core module that draws them).
HEAVY = frozenset({"torch", "stable_baselines3", "sb3_contrib", "scipy", "pandas", "altair", "xrl_core.training.run",
                   "xrl_core.explain.charts"})
OPTIONAL = frozenset({"ray", "minari", "h5py", "mujoco", "gymnasium.envs.mujoco", "imageio_ffmpeg", "vl_convert",
                      "pygame", "rl_zoo3", "playwright"})
LAZY = HEAVY | OPTIONAL


def is_lazy(name: str) -> bool:
    """Whether ``name`` is one of :data:`LAZY` or a submodule of one."""
    return any(name == n or name.startswith(n + ".") for n in LAZY)


def lazy_import(name: str) -> ModuleType:
    """The module ``name`` (a heavy or optional dependency, or one of their submodules), imported now."""
    if not is_lazy(name):
        raise ValueError(f"{name!r} is not a heavy or optional dependency; import it at the top of the module "
                         f"(or add it to xrl_core.foundations.lazy.LAZY with the reason)")
    return importlib.import_module(name)
