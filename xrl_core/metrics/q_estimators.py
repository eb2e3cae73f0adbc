"""Q-estimators: Q(o_t, k) over the env's actions (or action grid), behind one interface.

- ``tabular`` (the paper's): a Q-table over binned observations filled from the critic;
- ``lookahead``: exact one-step branching from the real state of every step;
- ``native``: the agent's own Q (DQN's Q-network, SAC's and TD3's critics at the grid points).

An estimator is made with :func:`make_q_estimator`, fitted once with the agent and the dataset's
agent outputs, then asked for ``q_trajectory(traj, v_t)``. Its resolved parameters, gamma and what
it was fitted on are in :meth:`QEstimator.record`, which every result carries.
"""

from __future__ import annotations

import itertools
import os
from abc import ABC
from pathlib import Path
from typing import ClassVar

import numpy as np

from xrl_core.envs.spec import EnvSpec, get_env_spec
from xrl_core.foundations.errors import (
    InvalidParameterError,
    UnsupportedSpaceError,
)
from xrl_core.metrics.agent_outputs import (  # noqa: F401  (AgentOutputs and the rest: part of this module's API)
    DEFAULT_GAMMA,
    AgentOutputs,
    action_indices,
    agent_gamma,
    check_finite,
    compute_agent_outputs,
    load_npz,
)
from xrl_core.metrics.lookahead_pool import fork_branches, restore_branches
from xrl_core.foundations.params import ParamSpec, resolve_params
from xrl_core.foundations.registry import Registry
from xrl_core.data.trajectory import Trajectory
from xrl_core.agents.kinds import q_network_algorithms
from xrl_core.engines.executors import chunk_count
from xrl_core.foundations.cache import cache_dir, cache_enabled, cached_file, content_key, verified_file
from xrl_core.metrics.lookahead_pool import branch_range_task

GAMMA_PARAM = ParamSpec("gamma", "optional_float", None, min=0.0, max=1.0,
                        help="discount for r + gamma V(o') and the Bellman term (default: the agent's own gamma, else 0.99)")


class QEstimator(ABC):
    """Q(o_t, k) for every step of a trajectory, over the env's K actions or grid points."""

    name: ClassVar[str]
    PARAMS: ClassVar[tuple[ParamSpec, ...]]
    #: Q depends on the observation alone, so a whole dataset is estimated in one batched call.
    obs_only: ClassVar[bool] = True
    #: The estimator plays env branches (work a backend can spread), not only the agent's networks.
    branches: ClassVar[bool] = False
    #: Where an estimator that branches runs its branches (:mod:`xrl_core.engines.executors`); None: locally.
    executor = None

    def __init__(self, params: dict | None = None) -> None:
        self.params = resolve_params(self.PARAMS, params, f"Q-estimator {self.name!r}")
        self.gamma: float = DEFAULT_GAMMA if self.params.get("gamma") is None else float(self.params["gamma"])
        self.spec: EnvSpec | None = None
        self.agent = None
        self._fitted_on: dict = {}

    def fit(self, agent, dataset=None, outputs: AgentOutputs | None = None) -> "QEstimator":
        """Bind the agent (and, for ``tabular``, learn from the dataset)."""
        self.agent = agent
        self.spec = get_env_spec(agent.spec.id)
        if self.params.get("gamma") is None:
            self.gamma = agent_gamma(agent)
        return self

    def q_observations(self, obs: np.ndarray, v_obs: np.ndarray) -> np.ndarray:
        """Q for a batch of observations (obs-only estimators), shape (N, K)."""
        raise NotImplementedError(f"the {self.name} estimator needs the trajectory, not observations alone")

    def q_trajectory(self, traj: Trajectory, v_t: np.ndarray, progress=None) -> np.ndarray:
        """Q(o_t, k) for t = 0..T-1, shape (T, K); ``v_t`` is V(o_0..o_T)."""
        self._require_fit()
        return self.q_observations(traj.observations[:-1], np.asarray(v_t)[:-1])

    def record(self) -> dict:
        """Everything a result depends on: name, resolved parameters, gamma, fitting data."""
        return {"name": self.name, "params": {**self.params, "gamma": self.gamma}, **self._fitted_on}

    def _require_fit(self) -> None:
        if self.agent is None:
            raise RuntimeError(f"call fit() on the {self.name} Q-estimator before asking it for Q")


Q_ESTIMATORS: Registry[type[QEstimator]] = Registry("Q-estimator")


def register_q_estimator(cls: type[QEstimator]) -> type[QEstimator]:
    Q_ESTIMATORS.register(cls.name, cls)
    return cls


def make_q_estimator(name: str, params: dict | None = None) -> QEstimator:
    """An unfitted estimator by name; unknown names list the valid ones."""
    return Q_ESTIMATORS[name](params)


# -- tabular ----------------------------------------------------------------------------------
UNSEEN_RULES = ("mean_seen", "v", "zero")


def td_targets(spec, trajs, values: np.ndarray, rows: np.ndarray, gamma: float) -> tuple[np.ndarray, np.ndarray]:
    """The taken action (or grid) index and the target r + gamma * V(s') of every transition of ``trajs``,
    in order: ``values`` holds V of every state of ``trajs`` stacked, ``rows`` the row of each transition's
    s (so s' is the next row); after a terminal step the target is r alone. Shared by the in-memory fit
    and the streamed one (xrl_core.metrics.streaming), which must add the same numbers."""
    actions = np.concatenate([action_indices(spec, t.actions) for t in trajs])
    rewards = np.concatenate([np.asarray(t.rewards, np.float64) for t in trajs])
    terminal = np.zeros(len(rows), bool)
    ends = np.cumsum([t.length for t in trajs]) - 1
    done = np.array([t.terminated and t.length > 0 for t in trajs])
    terminal[ends[done]] = True
    return actions, rewards + gamma * (~terminal) * values[rows + 1]


@register_q_estimator
class TabularQ(QEstimator):
    """The paper's Q-table over binned observations, filled from the critic.

    Each observation dimension j is cut into ``bins`` equal bins over [lo_j, hi_j], the
    ``percentile_low`` and ``percentile_high`` percentiles of the dataset's observations (or
    ``obs_range`` given to the constructor); values outside fall into the edge bins, and a
    dimension whose range has zero width is widened to [lo_j - 1/2, lo_j + 1/2]. Every dataset
    transition (o, a, r, o') adds the target ``r + gamma * (1 - terminated) * V(o')`` to cell
    (bin(o), a); Q-hat is the mean target of the cell. Truncated transitions bootstrap V(o').

    A (cell, action) pair no transition reached is filled by ``unseen``:
    ``mean_seen`` (default) the mean Q-hat of the cell's seen actions, so unseen actions add no
    spread to dQ; ``v`` the critic's V(o) of the observation asked about; ``zero`` 0, as a
    zero-initialized Q-table. A cell never seen at all (possible for observations outside the
    dataset, e.g. counterfactual branches) gets V(o) for every action under ``mean_seen`` and
    ``v`` (so dQ = 0 there), and 0 under ``zero``.
    """

    name = "tabular"
    PARAMS = (
        ParamSpec("bins", "int", 10, min=1, max=100, help="bins per observation dimension"),
        ParamSpec("percentile_low", "float", 1.0, min=0.0, max=49.0, help="lower end of each dimension's range, as a percentile of the dataset",
                  below="percentile_high"),
        ParamSpec("percentile_high", "float", 99.0, min=51.0, max=100.0, help="upper end of each dimension's range, as a percentile of the dataset"),
        ParamSpec("unseen", "choice", "mean_seen", choices=UNSEEN_RULES, help="Q of an action never taken in a cell"),
        GAMMA_PARAM,
    )

    def __init__(self, params: dict | None = None, obs_range: tuple | None = None) -> None:
        super().__init__(params)
        self.obs_range = obs_range
        self.low: np.ndarray | None = None
        self.high: np.ndarray | None = None
        self.cells: np.ndarray | None = None  # sorted cell ids seen in the dataset
        self.table: np.ndarray | None = None  # (n_cells, K) Q-hat with the unseen rule applied
        self.counts: np.ndarray | None = None  # (n_cells, K) transitions per (cell, action)

    def fit(self, agent, dataset=None, outputs: AgentOutputs | None = None) -> "TabularQ":
        super().fit(agent)
        if dataset is None:
            raise InvalidParameterError("the tabular Q-estimator is fitted on a dataset; give one")
        trajs = list(dataset.trajectories) if hasattr(dataset, "trajectories") else list(dataset)
        if outputs is None:
            outputs = compute_agent_outputs(agent, trajs)
        if not trajs or outputs.transition_rows.size == 0:
            raise InvalidParameterError("the tabular Q-estimator needs a dataset with at least one transition")
        obs = outputs.observations
        self._set_range(obs)
        K = self.spec.n_actions
        rows = outputs.transition_rows
        actions, target = td_targets(self.spec, trajs, outputs.values, rows, self.gamma)

        ids = self.cell_ids(obs[rows])
        self.cells, inverse = np.unique(ids, return_inverse=True)
        flat = inverse.reshape(-1) * K + actions
        n = len(self.cells) * K
        sums = np.bincount(flat, weights=target, minlength=n).reshape(-1, K)
        counts = np.bincount(flat, minlength=n).reshape(-1, K)
        fitted_on = {
            "dataset": dataset.content_key() if hasattr(dataset, "content_key") else None,
            "dataset_path": str(getattr(dataset, "path", None)) if getattr(dataset, "path", None) else None,
            "transitions": int(len(rows)),
        }
        return self.fit_table(self.cells, sums, counts, fitted_on)

    def fit_table(self, cells: np.ndarray, sums: np.ndarray, counts: np.ndarray, fitted_on: dict) -> "TabularQ":
        """Finish a fit from the per-(cell, action) target sums and counts (``cells`` sorted, rows of
        ``sums``); :meth:`fit` and the streamed fit (:mod:`xrl_core.metrics.streaming`) end here."""
        self.cells = cells
        self.counts = counts
        seen = counts > 0
        q = np.divide(sums, counts, out=np.zeros_like(sums), where=seen)
        rule = self.params["unseen"]
        if rule == "mean_seen":
            cell_mean = q.sum(axis=1) / seen.sum(axis=1)
            q = np.where(seen, q, cell_mean[:, None])
        elif rule == "zero":
            q = np.where(seen, q, 0.0)
        self.table = q
        self._seen = seen
        self._fitted_on = {
            "fitted_on": {
                **fitted_on,
                "cells": int(len(self.cells)),
                "seen_cell_actions": float(seen.mean()),
            },
            "range": {"low": self.low.tolist(), "high": self.high.tolist()},
        }
        return self

    def _set_range(self, obs: np.ndarray) -> None:
        if self.obs_range is not None:
            self.set_range(None, None, obs.shape[1])
        else:
            self.set_range(np.percentile(obs, self.params["percentile_low"], axis=0),
                           np.percentile(obs, self.params["percentile_high"], axis=0), obs.shape[1])

    def set_range(self, p_low, p_high, d: int) -> None:
        """The bins' range from the dataset's percentiles ``p_low``, ``p_high`` (unused with ``obs_range``)."""
        if self.obs_range is not None:
            low, high = (np.asarray(x, np.float64).reshape(-1) for x in self.obs_range)
            if low.shape != (d,) or high.shape != (d,) or np.any(~(low < high)):
                raise InvalidParameterError(f"obs_range needs low < high for each of the {d} observation dimensions")
        else:
            low = np.asarray(p_low).astype(np.float64)
            high = np.asarray(p_high).astype(np.float64)
            flat = ~(high - low > 1e-9)
            low[flat] -= 0.5
            high[flat] += 0.5
        self.low, self.high = low, high
        bins = self.params["bins"]
        if d * np.log2(max(bins, 2)) >= 62:
            most = max(b for b in range(2, max(bins, 2) + 1) if d * np.log2(b) < 62) if d < 62 else 1
            raise InvalidParameterError(f"{bins} bins over {d} dimensions is too many cells; use fewer bins"
                                        + (f" (at most {most}: --q-param bins={most})" if most >= 2 else ""))

    def cell_ids(self, obs: np.ndarray) -> np.ndarray:
        """The Q-table cell of each observation, shape (N,)."""
        bins = self.params["bins"]
        obs = np.asarray(obs, np.float64)
        z = np.floor((obs - self.low) / (self.high - self.low) * bins)
        z = np.clip(z, 0, bins - 1).astype(np.int64)
        return np.ravel_multi_index(tuple(z.T), (bins,) * obs.shape[1])

    def q_observations(self, obs: np.ndarray, v_obs: np.ndarray) -> np.ndarray:
        self._require_fit()
        obs = np.asarray(obs)
        K = self.spec.n_actions
        if len(obs) == 0:
            return np.zeros((0, K))
        v_obs = np.asarray(v_obs, np.float64).reshape(-1)
        ids = self.cell_ids(obs)
        pos = np.minimum(np.searchsorted(self.cells, ids), len(self.cells) - 1)
        found = self.cells[pos] == ids
        q = np.empty((len(obs), K))
        q[found] = self.table[pos[found]]
        rule = self.params["unseen"]
        if rule == "zero":
            q[~found] = 0.0
            return q
        unseen = np.ones((len(obs), K), bool)
        unseen[found] = ~self._seen[pos[found]] if rule == "v" else False
        return np.where(unseen, v_obs[:, None], q)

    def record(self) -> dict:
        out = super().record()
        if self.obs_range is not None:
            out["params"]["obs_range"] = [np.asarray(x).tolist() for x in self.obs_range]
        return out


# -- native -----------------------------------------------------------------------------------
@register_q_estimator
class NativeQ(QEstimator):
    """The agent's own Q: a DQN's Q-network, SAC's or TD3's critics at the grid points.

    gamma is used only by the ``bellman`` term. SAC's Q is the minimum over its twin critics, TD3's its first critic: the Q each actor is
    trained to maximize (see :mod:`xrl_core.agents.kinds`).
    """

    name = "native"
    PARAMS = (GAMMA_PARAM,)

    def fit(self, agent, dataset=None, outputs: AgentOutputs | None = None) -> "NativeQ":
        algo = getattr(agent, "algorithm", None)
        has_q = getattr(agent, "has_q", None)
        if not (has_q if isinstance(has_q, bool) else algo in q_network_algorithms()):
            raise UnsupportedSpaceError(
                f"the 'native' Q-estimator reads the agent's own Q-network ({', '.join(q_network_algorithms())}),"
                f" but this agent is {algo or 'none of these'}; use --q-estimator tabular or lookahead"
            )
        return super().fit(agent)

    def q_observations(self, obs: np.ndarray, v_obs: np.ndarray) -> np.ndarray:
        self._require_fit()
        if len(obs) == 0:
            return np.zeros((0, self.spec.n_actions))
        q = np.asarray(self.agent.q_values(np.asarray(obs, np.float32)), np.float64)
        check_finite(q, "Q(o, .)")
        return q


# -- lookahead --------------------------------------------------------------------------------
ROUTE_CHOICES = ("auto", "fork", "restore")


@register_q_estimator
class LookaheadQ(QEstimator):
    """Exact one-step lookahead: Q(o_t, k) = r + gamma * (1 - terminated) * V(o') for every action k.

    From the exact state of step t each action is tried once. For a discrete action set the taken
    action's branch is the recorded step itself (r_t, o_{t+1}); for a continuous env every grid
    action is stepped, since the recorded action is not a grid point. A branch truncated by the
    time limit bootstraps V(o'); a terminated one gives r. All V(o') of a trajectory are one
    batched agent call.

    Routes: ``fork`` (a lean worker process walks the trajectory and forks one child per action at
    each step; Box2D worlds cannot be copied otherwise), ``restore`` (xrl_core.envs.replay's exact-state
    route per branch: Acrobot sets its state directly, other envs replay the action prefix, which
    is O(T^2)). ``auto`` picks ``restore`` where the env has a direct state route (Acrobot), else
    ``fork`` where ``os.fork`` exists, else ``restore``. Every route checks the state
    against the recorded observation. The branch steps (r, o', terminated) depend on the env only,
    so they are cached on disk per trajectory.
    """

    last_branch_cpu_s = 0.0  # CPU seconds the fork route's walkers spent on the last trajectory (benchmarks)

    name = "lookahead"
    obs_only = False
    branches = True
    PARAMS = (
        GAMMA_PARAM,
        ParamSpec("route", "choice", "auto", choices=ROUTE_CHOICES, help="how the exact state of each step is reached"),
        ParamSpec("workers", "int", 0, min=0, max=64, help="branching processes for the fork route (0: one per core, at most 2)"),
    )

    def q_trajectory(self, traj: Trajectory, v_t: np.ndarray, progress=None) -> np.ndarray:
        self._require_fit()
        spec = self.spec
        T, K = traj.length, spec.n_actions
        v_t = np.asarray(v_t, np.float64)
        if T == 0:
            return np.zeros((0, K))
        rewards, next_obs, terminated = self.branches(traj, progress=progress)
        # Replies arrive as read-only buffers; torch wants a writable array.
        flat_next = np.array(next_obs, dtype=np.float32).reshape(T * K, -1)
        v_next = np.asarray(self.agent.values(flat_next), np.float64).reshape(T, K)
        q = rewards + self.gamma * (~terminated) * v_next
        if not spec.is_continuous:
            # The taken action's branch is the recorded step; its V(o_{t+1}) is already known.
            a = action_indices(spec, traj.actions)
            last_terminal = np.zeros(T, bool)
            last_terminal[-1] = bool(traj.terminated)
            q[np.arange(T), a] = np.asarray(traj.rewards, np.float64) + self.gamma * (~last_terminal) * v_t[1:]
        check_finite(q, "lookahead Q")
        return q

    def branches(self, traj: Trajectory, progress=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(rewards (T, K), next observations (T, K, d), terminated (T, K)) of every one-step branch."""
        spec = self.spec
        key = self._branch_key(traj)
        if not cache_enabled():
            return self._branch_all(traj, progress)

        def produce(tmp: Path) -> None:
            r, o, term = self._branch_all(traj, progress)
            np.savez(tmp, rewards=r, next_obs=o, terminated=term)

        loaded = load_npz(cached_file("lookahead", key, ".npz", produce), ("rewards", "next_obs", "terminated"))
        T, K = traj.length, spec.n_actions
        if (loaded is None or loaded[0].shape != (T, K) or loaded[1].shape[:2] != (T, K)
                or loaded[1].shape[2:] != np.asarray(traj.observations).shape[1:] or loaded[2].shape != (T, K)
                or loaded[2].dtype != np.bool_ or not np.all(np.isfinite(loaded[0])) or not np.all(np.isfinite(loaded[1]))):
            return self._branch_all(traj, progress)
        return loaded

    def _branch_key(self, traj: Trajectory) -> str:
        grid = self.spec.action_grid if self.spec.is_continuous else None
        return content_key("lookahead-branches", self.spec.id, traj.require_seed("a lookahead Q-estimator"),
                           np.asarray(traj.actions), np.asarray(traj.observations), grid)

    def is_cached(self, traj: Trajectory) -> bool:
        """Whether the branches of ``traj`` are in the disk cache already (a cost estimate leaves them out)."""
        if not cache_enabled() or traj.length == 0:
            return traj.length == 0
        path = cache_dir() / "lookahead" / f"{self._branch_key(traj)}.npz"
        return path.exists() and verified_file(path, "lookahead", self._branch_key(traj))

    def route(self) -> str:
        """The route the branches take here (``auto`` resolved): ``fork`` or ``restore``."""
        return self._route()

    def _route(self) -> str:
        route = self.params["route"]
        if route == "auto":
            # A direct state route (Acrobot) costs less per branch than a fork; replay costs O(t).
            if self.spec.state_route != "replay" or not hasattr(os, "fork"):
                return "restore"
            return "fork"
        if route == "fork" and not hasattr(os, "fork"):
            raise InvalidParameterError("the fork route needs os.fork, which this platform lacks; use route=restore")
        return route

    def _skip(self, traj: Trajectory) -> np.ndarray:
        if self.spec.is_continuous:
            return np.full(traj.length, -1, np.int64)
        return action_indices(self.spec, traj.actions)

    def _branch_all(self, traj: Trajectory, progress=None):
        route = self._route()
        if self.executor is not None and self.executor.remote:
            return self._branch_remote(traj, route, progress)
        if route == "fork":
            *out, self.last_branch_cpu_s = fork_branches(self.spec, traj, self._skip(traj), self.params["workers"])
            if progress is not None:
                progress(traj.length, traj.length)
            return tuple(out)
        return restore_branches(self.spec, traj, self._skip(traj), progress)

    def _branch_remote(self, traj: Trajectory, route: str, progress=None):
        """Step ranges of the trajectory as executor tasks (each worker runs its own walker): same arrays."""
        T = traj.length
        bounds = np.linspace(0, T, chunk_count(self.executor, T) + 1).astype(int)
        tasks = [(int(a), int(b)) for a, b in itertools.pairwise(bounds) if b > a]
        parts = self.executor.map(branch_range_task, tasks, shared=(self.spec, traj, self._skip(traj), route),
                                  sizes=[b - a for a, b in tasks], progress=progress)
        return tuple(np.concatenate([p[i] for p in parts]) for i in range(3))
