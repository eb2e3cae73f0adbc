"""What the metrics need from the agent, computed once per dataset: V(o_t) and pi(.|o_t).

:class:`AgentOutputs` holds them for every step of every trajectory (cached on disk by content),
with the taken actions as indices into the env's action set or grid (:func:`action_indices`) and
the agent's discount (:func:`agent_gamma`).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from xrl_core.envs.spec import EnvSpec
from xrl_core.foundations.cache import cached_file
from xrl_core.foundations.errors import XRLError

DEFAULT_GAMMA = 0.99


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

    @functools.cached_property
    def v_range(self) -> tuple[float, float]:
        # Cached: every trajectory's inputs read it, and a pass over all V per trajectory made scoring
        # O(steps x episodes) (11 of 18 s on a 1M-step dataset).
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
        def produce(tmp: Path) -> None:
            v, p = compute()
            np.savez(tmp, values=v, probs=p)

        path = cached_file("agent_outputs", cache_key, ".npz", produce)
        loaded = load_npz(path, ("values", "probs"))
        if not _valid_outputs(loaded, len(obs), agent.spec.n_actions):  # torn, foreign or edited: recompute
            values, probs = compute()
        else:
            values, probs = loaded
    check_finite(values, "V(o)")
    check_finite(probs, "pi(.|o)")
    return AgentOutputs(observations=obs, values=values, probs=probs, offsets=offsets)


def _valid_outputs(loaded: tuple | None, n: int, n_actions: int) -> bool:
    """V of shape (n,) and pi of shape (n, K), float, finite, pi a distribution per row."""
    if loaded is None:
        return False
    values, probs = loaded
    if values.shape != (n,) or probs.shape != (n, n_actions) or values.dtype.kind != "f" or probs.dtype.kind != "f":
        return False
    if not (np.all(np.isfinite(values)) and np.all(np.isfinite(probs))):
        return False
    return bool(np.all(probs >= -1e-6) and np.allclose(probs.sum(axis=1), 1.0, atol=1e-4)) if n else True


def load_npz(path: Path, names: tuple[str, ...]) -> tuple | None:
    """The named arrays of a cached .npz, or None (and the file removed) if it cannot be read."""
    try:
        with np.load(path, allow_pickle=False) as z:
            return tuple(z[n] for n in names)
    except Exception:
        path.unlink(missing_ok=True)
        return None


def check_finite(x: np.ndarray, what: str) -> None:
    if x.size and not np.all(np.isfinite(x)):
        raise XRLError(f"the agent returned non-finite {what} for some observations; the agent file is broken"
                       " (retrain it or check its weights)")


# -- the interface ----------------------------------------------------------------------------
