"""The one stepping loop of xrl: live rollouts advance together, one batched policy call per tick.

Lean on purpose (numpy only): the tree engine's forked copies, in a walker process without torch,
step through this same loop with another action source (:mod:`xrl_core.engines.walker`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from xrl_core.engines.spec import BranchSpec, forced_env_action
from xrl_core.foundations.progress import ProgressFn

BATCH = 256


@dataclass(eq=False)
class LiveRollout:
    """One rollout while it plays: its env, the action source that acts in it (anything with the
    agents' ``act(obs, deterministic, noise)``), what it has done so far.

    ``forced`` maps the absolute steps still to come where an action index is forced; ``t`` is the
    absolute step the rollout is at (``spec.step`` plus the steps it took)."""

    index: int
    spec: BranchSpec
    policy: object
    env: object
    obs: np.ndarray
    forced: dict
    rng: np.random.Generator | None
    acts: list = field(default_factory=list)
    rews: list = field(default_factory=list)
    obs_l: list = field(default_factory=list)
    next_action: object = None
    deadline: float = float("inf")  # the step ``env``'s time limit truncates at, where the caller unwrapped it
    t: int = field(init=False)
    stop: float = field(init=False)  # the step it stops at (``spec.stop`` or the deadline), else infinity

    def __post_init__(self) -> None:
        self.t = self.spec.step + len(self.acts)
        self.stop = min(self.spec.stop_at, self.deadline)

    def record(self, action, reward: float, obs) -> None:
        """One step taken: what it did, and the step it is at now."""
        self.acts.append(action)
        self.rews.append(reward)
        self.obs_l.append(obs)
        self.obs = obs
        self.t += 1


def pad_rows(x: np.ndarray, rows: int) -> np.ndarray:
    """Pad a batch to a fixed number of rows.

    A matrix product's rounding can depend on the batch size, which would make a branch depend on
    how many other branches are live; with a fixed size every tick runs the same kernel.
    """
    if len(x) >= rows:
        return x
    pad = np.zeros((rows - len(x),) + x.shape[1:], dtype=x.dtype)
    return np.concatenate([x, pad])


def act_rows(policy, obs: np.ndarray, noise: np.ndarray | None, rows: int, continuous: bool) -> list:
    """``policy``'s env action for each row of ``obs`` (at most ``rows``), computed in a batch padded
    to ``rows`` rows, greedy or with the rows' own ``noise``: plain ints for discrete actions (the
    env's action check is cheaper for them), float rows for continuous ones. The one way the
    engines compute actions: the tree engine answers its copies' questions with it too."""
    padded = None if noise is None else pad_rows(np.asarray(noise), rows)
    acts = policy.act(pad_rows(obs, rows), deterministic=noise is None, noise=padded)[: len(obs)]
    return list(acts) if continuous else acts.tolist()


def _choose_actions(rows: list[LiveRollout], spec_env, stochastic: bool, batch: int, pad: bool) -> None:
    """One batched call per action source for the rows it plays this tick (padded to ``batch`` rows
    unless ``pad`` is False); each row's noise from its own generator."""
    groups: dict[int, list[LiveRollout]] = {}
    for b in rows:
        groups.setdefault(id(b.policy), []).append(b)
    for group in groups.values():
        for start in range(0, len(group), batch):
            chunk = group[start:start + batch]
            noise = None
            if stochastic:
                if spec_env.is_continuous:
                    dim = spec_env.action_grid.shape[1]
                    noise = np.stack([b.rng.standard_normal(dim) for b in chunk])
                else:
                    noise = np.array([b.rng.random() for b in chunk])
            chosen = act_rows(chunk[0].policy, np.stack([b.obs for b in chunk]), noise,
                              batch if pad else len(chunk), spec_env.is_continuous)
            for b, a in zip(chunk, chosen):
                b.next_action = a


def lockstep(items: Sequence, start, spec_env, stochastic: bool, batch: int, progress: ProgressFn | None = None,
             pad: bool = True) -> list[tuple[LiveRollout, bool, bool]]:
    """Play every item to its end, at most ``batch`` live at once; ``(row, terminated, truncated)`` per
    item, in the order they ended.

    ``start(item)`` gives the item's :class:`LiveRollout`; ``spec_env`` needs ``is_continuous``,
    ``action_grid`` and ``env_action(k)``. Each tick, the rows the policy plays get one batched call per
    action source, then every row steps its env. The engines pad their batches (a branch does not
    depend on the others live; a tree copy's numpy source needs no padding, ``pad=False``), and so
    does collection not (``xrl_core.training.collect.run_episodes``: the bundled datasets were played so).
    """
    out: list[tuple[LiveRollout, bool, bool]] = []
    pending = list(items)[::-1]
    live: list[LiveRollout] = []
    try:
        while pending or live:
            while pending and len(live) < batch:
                live.append(start(pending.pop()))
            policy_rows = [b for b in live if not b.forced or b.t not in b.forced]
            if policy_rows:
                _choose_actions(policy_rows, spec_env, stochastic, batch, pad)
            still = []
            for b in live:
                k = b.forced.pop(b.t, None) if b.forced else None
                action = b.next_action if k is None else forced_env_action(spec_env, k)
                obs, reward, terminated, truncated, _ = b.env.step(action)
                b.record(action, float(reward), obs)
                if terminated or truncated or b.t >= b.stop:
                    b.env.close()
                    out.append((b, bool(terminated), bool(truncated) or b.t >= b.deadline))
                    if progress:
                        progress(len(out), len(items))
                else:
                    still.append(b)
            live = still
    finally:
        for b in live:  # an error mid-run: close what is still open
            b.env.close()
    return out
