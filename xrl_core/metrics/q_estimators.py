"""Q-estimators: Q(o_t, k) over the env's actions (or action grid), behind one interface.

- ``tabular`` (the paper's): a Q-table over binned observations filled from the critic;
- ``lookahead``: exact one-step branching from the real state of every step;
- ``native``: a DQN's own Q-network.

An estimator is made with :func:`make_q_estimator`, fitted once with the agent and the dataset's
agent outputs, then asked for ``q_trajectory(traj, v_t)``. Its resolved parameters, gamma and what
it was fitted on are in :meth:`QEstimator.record`, which every result carries.
"""

from __future__ import annotations

import atexit
import os
import subprocess
import sys
import threading
from abc import ABC
from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar

import numpy as np

from xrl_core.envs import EnvSpec, get_env_spec
from xrl_core.errors import (
    InvalidParameterError,
    ReplayMismatchError,
    UnsupportedSpaceError,
    XRLError,
)
from xrl_core.metrics.params import ParamSpec, resolve_params
from xrl_core.registry import Registry
from xrl_core.trajectory import Trajectory

DEFAULT_GAMMA = 0.99
GAMMA_PARAM = ParamSpec("gamma", "optional_float", None, min=0.0, max=1.0,
                        help="discount for r + gamma V(o') and the Bellman term (default: the agent's own gamma, else 0.99)")


def agent_gamma(agent) -> float:
    """The discount the agent's critic was trained with, else :data:`DEFAULT_GAMMA`."""
    gamma = getattr(getattr(agent, "model", None), "gamma", None)
    return float(gamma) if isinstance(gamma, (int, float)) and 0.0 <= gamma <= 1.0 else DEFAULT_GAMMA


def action_indices(spec: EnvSpec, actions) -> np.ndarray:
    """Index of each taken action in the action set, or of the nearest grid point, shape (T,).

    Vectorized :meth:`EnvSpec.grid_index` (Euclidean distance, first index on a tie).
    """
    if not spec.is_continuous:
        return np.asarray(actions, dtype=np.int64).reshape(-1)
    a = np.asarray(actions, dtype=np.float64)
    grid = spec.action_grid.astype(np.float64)
    a = a.reshape(len(a), grid.shape[1]) if a.size else np.zeros((0, grid.shape[1]))
    dist = ((a[:, None, :] - grid[None, :, :]) ** 2).sum(axis=2)
    return dist.argmin(axis=1).astype(np.int64) if len(a) else np.zeros(0, np.int64)


# -- what the agent says about every observation of a dataset ---------------------------------
@dataclass(frozen=True, eq=False)
class AgentOutputs:
    """V and pi for all observations of a dataset, concatenated trajectory after trajectory.

    Rows ``offsets[i]..offsets[i+1]-1`` are o_0..o_T of trajectory i.
    """

    observations: np.ndarray = field(repr=False)  # (N_obs, d)
    values: np.ndarray = field(repr=False)  # (N_obs,)
    probs: np.ndarray = field(repr=False)  # (N_obs, K)
    offsets: np.ndarray = field(repr=False)  # (n_trajectories + 1,)

    def rows(self, i: int) -> slice:
        return slice(int(self.offsets[i]), int(self.offsets[i + 1]))

    @property
    def transition_rows(self) -> np.ndarray:
        """Row of o_t for every transition (o_t, a_t, r_t, o_{t+1}) of the dataset."""
        mask = np.ones(len(self.values), bool)
        mask[self.offsets[1:] - 1] = False
        return np.flatnonzero(mask)

    @property
    def v_range(self) -> tuple[float, float]:
        if len(self.values) == 0:
            return (0.0, 0.0)
        return (float(self.values.min()), float(self.values.max()))


def compute_agent_outputs(agent, trajectories, cache_key: str | None = None, batch: int = 65536) -> AgentOutputs:
    """One batched pass of the agent over every observation; cached on disk when ``cache_key`` is given."""
    trajectories = list(trajectories)
    offsets = np.zeros(len(trajectories) + 1, np.int64)
    offsets[1:] = np.cumsum([len(t.observations) for t in trajectories])
    if trajectories:
        obs = np.concatenate([t.observations for t in trajectories]).astype(np.float32, copy=False)
    else:
        obs = np.zeros((0, 1), np.float32)

    def compute() -> tuple[np.ndarray, np.ndarray]:
        vs, ps = [], []
        for i in range(0, len(obs), batch):
            vs.append(np.asarray(agent.values(obs[i:i + batch]), np.float64).reshape(-1))
            ps.append(np.asarray(agent.action_probs(obs[i:i + batch]), np.float64))
        if not vs:
            return np.zeros(0), np.zeros((0, agent.spec.n_actions))
        return np.concatenate(vs), np.concatenate(ps)

    if cache_key is None:
        values, probs = compute()
    else:
        from xrl_core.cache import cached_file

        def produce(tmp: Path) -> None:
            v, p = compute()
            np.savez(tmp, values=v, probs=p)

        path = cached_file("agent_outputs", cache_key, ".npz", produce)
        loaded = _load_npz(path, ("values", "probs"))
        if loaded is None or len(loaded[0]) != len(obs):  # torn or foreign: recompute, never trust it
            values, probs = compute()
        else:
            values, probs = loaded
    _check_finite(values, "V(o)")
    _check_finite(probs, "pi(.|o)")
    return AgentOutputs(observations=obs, values=values, probs=probs, offsets=offsets)


def _load_npz(path: Path, names: tuple[str, ...]) -> tuple | None:
    """The named arrays of a cached .npz, or None (and the file removed) if it cannot be read."""
    try:
        with np.load(path) as z:
            return tuple(z[n] for n in names)
    except Exception:
        path.unlink(missing_ok=True)
        return None


def _check_finite(x: np.ndarray, what: str) -> None:
    if x.size and not np.all(np.isfinite(x)):
        raise XRLError(f"the agent returned non-finite {what} for some observations; the agent file is broken"
                       " (retrain it or check its weights)")


# -- the interface ----------------------------------------------------------------------------
class QEstimator(ABC):
    """Q(o_t, k) for every step of a trajectory, over the env's K actions or grid points."""

    name: ClassVar[str]
    PARAMS: ClassVar[tuple[ParamSpec, ...]]
    #: Q depends on the observation alone, so a whole dataset is estimated in one batched call.
    obs_only: ClassVar[bool] = True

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
        ParamSpec("percentile_low", "float", 1.0, min=0.0, max=49.0, help="lower end of each dimension's range, as a percentile of the dataset"),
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
        actions = np.concatenate([action_indices(self.spec, t.actions) for t in trajs])
        rewards = np.concatenate([np.asarray(t.rewards, np.float64) for t in trajs])
        terminal = np.zeros(len(rows), bool)
        ends = np.cumsum([t.length for t in trajs]) - 1
        done = np.array([t.terminated and t.length > 0 for t in trajs])
        terminal[ends[done]] = True
        target = rewards + self.gamma * (~terminal) * outputs.values[rows + 1]

        ids = self.cell_ids(obs[rows])
        self.cells, inverse = np.unique(ids, return_inverse=True)
        flat = inverse.reshape(-1) * K + actions
        n = len(self.cells) * K
        sums = np.bincount(flat, weights=target, minlength=n).reshape(-1, K)
        counts = np.bincount(flat, minlength=n).reshape(-1, K)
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
                "dataset": dataset.content_key() if hasattr(dataset, "content_key") else None,
                "dataset_path": str(getattr(dataset, "path", None)) if getattr(dataset, "path", None) else None,
                "transitions": int(len(rows)),
                "cells": int(len(self.cells)),
                "seen_cell_actions": float(seen.mean()),
            },
            "range": {"low": self.low.tolist(), "high": self.high.tolist()},
        }
        return self

    def _set_range(self, obs: np.ndarray) -> None:
        if self.obs_range is not None:
            low, high = (np.asarray(x, np.float64).reshape(-1) for x in self.obs_range)
            if low.shape != (obs.shape[1],) or high.shape != (obs.shape[1],) or np.any(~(low < high)):
                raise InvalidParameterError(f"obs_range needs low < high for each of the {obs.shape[1]} observation dimensions")
        else:
            low = np.percentile(obs, self.params["percentile_low"], axis=0).astype(np.float64)
            high = np.percentile(obs, self.params["percentile_high"], axis=0).astype(np.float64)
            flat = ~(high - low > 1e-9)
            low[flat] -= 0.5
            high[flat] += 0.5
        self.low, self.high = low, high
        bins, d = self.params["bins"], obs.shape[1]
        if d * np.log2(max(bins, 2)) >= 62:
            raise InvalidParameterError(f"{bins} bins over {d} dimensions is too many cells; use fewer bins")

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
    """The agent's own Q-network (DQN). gamma is used only by the ``bellman`` term."""

    name = "native"
    PARAMS = (GAMMA_PARAM,)

    def fit(self, agent, dataset=None, outputs: AgentOutputs | None = None) -> "NativeQ":
        algo = getattr(agent, "algorithm", None)
        if algo != "DQN":
            raise UnsupportedSpaceError(
                f"the 'native' Q-estimator reads a DQN's Q-network, but this agent is {algo or 'not a DQN'};"
                " use --q-estimator tabular or lookahead"
            )
        return super().fit(agent)

    def q_observations(self, obs: np.ndarray, v_obs: np.ndarray) -> np.ndarray:
        self._require_fit()
        if len(obs) == 0:
            return np.zeros((0, self.spec.n_actions))
        q = np.asarray(self.agent.q_values(np.asarray(obs, np.float32)), np.float64)
        _check_finite(q, "Q(o, .)")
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
    each step; Box2D worlds cannot be copied otherwise), ``restore`` (xrl_core.replay's exact-state
    route per branch: Acrobot sets its state directly, other envs replay the action prefix, which
    is O(T^2)). ``auto`` picks ``restore`` where the env has a direct state route (Acrobot), else
    ``fork`` where ``os.fork`` exists, else ``restore``. Every route checks the state
    against the recorded observation. The branch steps (r, o', terminated) depend on the env only,
    so they are cached on disk per trajectory.
    """

    name = "lookahead"
    obs_only = False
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
        _check_finite(q, "lookahead Q")
        return q

    def branches(self, traj: Trajectory, progress=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(rewards (T, K), next observations (T, K, d), terminated (T, K)) of every one-step branch."""
        from xrl_core.cache import cache_enabled, cached_file, content_key

        spec = self.spec
        grid = spec.action_grid if spec.is_continuous else None
        key = content_key("lookahead-branches", spec.id, int(traj.seed), np.asarray(traj.actions),
                          np.asarray(traj.observations), grid)
        if not cache_enabled():
            return self._branch_all(traj, progress)

        def produce(tmp: Path) -> None:
            r, o, term = self._branch_all(traj, progress)
            np.savez(tmp, rewards=r, next_obs=o, terminated=term)

        loaded = _load_npz(cached_file("lookahead", key, ".npz", produce), ("rewards", "next_obs", "terminated"))
        if loaded is None or loaded[0].shape != (traj.length, spec.n_actions):
            return self._branch_all(traj, progress)
        return loaded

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
        if self._route() == "fork":
            out = _fork_branches(self.spec, traj, self._skip(traj), self.params["workers"])
            if progress is not None:
                progress(traj.length, traj.length)
            return out
        return _restore_branches(self.spec, traj, self._skip(traj), progress)


def _branch_env_actions(spec: EnvSpec) -> list:
    return [spec.env_action(k) for k in range(spec.n_actions)]


def _restore_branches(spec: EnvSpec, traj: Trajectory, skip: np.ndarray, progress=None):
    from xrl_core.replay import restore_state

    T, K, d = traj.length, spec.n_actions, traj.observations.shape[1]
    rewards = np.zeros((T, K))
    next_obs = np.zeros((T, K, d), np.float32)
    terminated = np.zeros((T, K), bool)
    actions = _branch_env_actions(spec)
    for t in range(T):
        for k in range(K):
            if k == skip[t]:
                continue
            env, _ = restore_state(traj, t, spec.id)
            try:
                o2, r, term, _trunc, _ = env.step(actions[k])
            finally:
                env.close()
            rewards[t, k], next_obs[t, k], terminated[t, k] = r, o2, term
        if progress is not None:
            progress(t + 1, T)
    return rewards, next_obs, terminated


# -- the pool of lean branching processes -------------------------------------------------------
class _Worker:
    def __init__(self) -> None:
        root = str(Path(__file__).resolve().parents[2])
        env = dict(os.environ)
        env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        # The walker does no linear algebra; BLAS threads would only make each fork heavier.
        env.update(OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
        self.proc = subprocess.Popen(
            [sys.executable, str(Path(__file__).with_name("lookahead_worker.py"))],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, env=env,
        )

    def alive(self) -> bool:
        return self.proc.poll() is None

    def close(self) -> None:
        try:
            self.proc.stdin.close()
            self.proc.wait(timeout=5)
        except Exception:
            self.proc.kill()


_POOL: list[_Worker] = []
LAST_BRANCH_CPU_S = 0.0  # CPU seconds the branching processes spent on the last fork request (benchmarks)
_POOL_LOCK = threading.Lock()
_REQUEST_LOCK = threading.Lock()


def _workers(n: int) -> list[_Worker]:
    with _POOL_LOCK:
        _POOL[:] = [w for w in _POOL if w.alive()]
        while len(_POOL) < n:
            _POOL.append(_Worker())
        return _POOL[:n]


@atexit.register
def close_workers() -> None:
    """Stop the branching processes (they also stop by themselves when this process exits)."""
    with _POOL_LOCK:
        for w in _POOL:
            w.close()
        _POOL.clear()


def _fork_branches(spec: EnvSpec, traj: Trajectory, skip: np.ndarray, workers: int = 0):
    from xrl_core.metrics.lookahead_worker import read_message, write_message

    T = traj.length
    n = workers or min(2, os.cpu_count() or 1)
    n = max(1, min(n, T))
    bounds = np.linspace(0, T, n + 1).astype(int)
    base = {
        "env_id": spec.id,
        "seed": int(traj.seed),
        "observations": np.asarray(traj.observations, np.float32),
        "actions": [spec.env_action(a) if not spec.is_continuous else np.asarray(a, np.float32) for a in traj.actions],
        "branch_actions": _branch_env_actions(spec),
        "skip": skip,
    }
    # One request at a time: two callers sharing the workers' pipes would mix their replies.
    with _REQUEST_LOCK:
        pool = _workers(n)
        try:
            for w, start, stop in zip(pool, bounds[:-1], bounds[1:]):
                write_message(w.proc.stdin, {**base, "start": int(start), "stop": int(stop)})
            replies = [read_message(w.proc.stdout) for w in pool]
        except (BrokenPipeError, EOFError, OSError) as exc:
            replies = None
            failure = exc
    if replies is None:
        close_workers()
        raise XRLError(f"the lookahead branching process stopped unexpectedly ({failure}); retry, or use route=restore") from None
    parts = []
    for reply in replies:
        if reply is None:
            close_workers()
            raise XRLError("the lookahead branching process exited; retry, or use route=restore")
        if "error" in reply:
            raise XRLError(f"lookahead branching failed: {reply['error']}")
        if "mismatch" in reply:
            raise ReplayMismatchError(
                f"fork route: replaying episode {traj.episode_id} of {spec.id} reached a different observation"
                f" than recorded at step {reply['mismatch']}; the dataset was recorded with another env version"
            )
        parts.append(reply)
    global LAST_BRANCH_CPU_S
    LAST_BRANCH_CPU_S = float(sum(p.get("cpu_s", 0.0) for p in parts))
    rewards = np.concatenate([p["rewards"] for p in parts])
    next_obs = np.concatenate([p["next_obs"] for p in parts])
    terminated = np.concatenate([p["terminated"] for p in parts])
    return rewards, next_obs, terminated
