"""The inline engine: each branch restores its state through the env's exact-state route (prefix
replay, or a direct route such as Acrobot's, :mod:`xrl_core.envs.replay`), then plays in :func:`lockstep`."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from xrl_core.engines.lockstep import BATCH, LiveRollout, lockstep
from xrl_core.engines.spec import BranchRollout, BranchSpec, noise_seed
from xrl_core.foundations.progress import ProgressFn
from xrl_core.envs.replay import restore_state
from xrl_core.data.trajectory import Trajectory


class StepPolicies:
    """The default: one policy for every branch (``policies.for_step(t)`` elsewhere: who plays a
    branch starting at step t)."""

    def __init__(self, agent) -> None:
        self.agent = agent

    def for_step(self, t: int):
        return self.agent


def run_inline(agent, traj: Trajectory, items: Sequence[tuple[int, BranchSpec]], policies, stochastic: bool,
               seed: int, progress: ProgressFn | None = None, batch: int = BATCH) -> list[tuple[int, BranchRollout]]:
    """Run ``(index, spec)`` branch items of ``traj`` in lockstep, at most ``batch`` live at once."""
    policies = policies or StepPolicies(agent)

    def start(item) -> LiveRollout:
        index, spec = item
        env, obs = restore_state(traj, spec.step, agent.spec.id)
        return LiveRollout(index, spec, policies.for_step(spec.step), env, obs, dict(spec.forced),
                           np.random.default_rng(noise_seed(seed, spec)) if stochastic else None)

    return [(b.index, BranchRollout.of(b.spec, b.acts, b.rews, b.obs_l, terminated, truncated))
            for b, terminated, truncated in lockstep(items, start, agent.spec, stochastic, batch, progress)]
