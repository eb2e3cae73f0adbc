"""Loading stable-baselines3 agents and batched access to what the metrics need.

An :class:`Agent` wraps an SB3 model for one env and answers, for a batch of observations:
actions (deterministic or sampled with a numpy ``Generator``), ``V(o)``, ``pi(.|o)`` over the env's
action set or action grid, and, for DQN, its Q-values.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np

from xrl_core.agent_zip import (
    _constant_zero,
    check_weights,
    decode_data,
    is_serialized,
    read_zip_data,
)
from xrl_core.envs import EnvSpec, get_env_spec, make_env
from xrl_core.errors import AgentLoadError, SpaceMismatchError, UnsupportedSpaceError
from xrl_core.io import file_sha256
from xrl_core.registry import Registry

ALGORITHMS: Registry[str] = Registry("algorithm")
for _name in ("PPO", "A2C", "DQN"):
    ALGORITHMS.register(_name, _name)


class Policy(Protocol):
    """Anything that maps a batch of observations to env actions."""

    def act(self, obs: np.ndarray, deterministic: bool = True, rng: np.random.Generator | None = None) -> np.ndarray: ...


# Schedules are pickled closures; a zip from another Python or SB3 version may not unpickle them.
# They only matter for further training, so they are replaced by constants.
CUSTOM_OBJECTS = {"learning_rate": 0.0, "lr_schedule": _constant_zero, "clip_range": _constant_zero, "clip_range_vf": None}


def detect_algorithm(data: dict) -> str:
    """PPO, A2C or DQN, from the hyperparameters a zip stores."""
    policy = json.dumps(data.get("policy_class", ""))
    if "dqn" in policy.lower() or "exploration_final_eps" in data:
        return "DQN"
    if "clip_range" in data or "n_epochs" in data:
        return "PPO"
    if "gae_lambda" in data:
        return "A2C"
    raise AgentLoadError("cannot tell the algorithm of this agent; pass it explicitly (--algo PPO|A2C|DQN)")


def _space_summary(space) -> str:
    import gymnasium as gym

    if isinstance(space, gym.spaces.Discrete):
        return f"Discrete({space.n})"
    if isinstance(space, gym.spaces.Box):
        return f"Box(shape={space.shape})"
    return type(space).__name__


def check_spaces(model_obs, model_act, env, env_id: str) -> None:
    import gymnasium as gym

    env_obs, env_act = env.observation_space, env.action_space
    if not isinstance(model_act, (gym.spaces.Discrete, gym.spaces.Box)):
        raise UnsupportedSpaceError(
            f"the agent's action space {_space_summary(model_act)} is not supported; use Discrete or Box actions"
        )
    if getattr(model_obs, "shape", None) != env_obs.shape:
        raise SpaceMismatchError(
            f"the agent observes {_space_summary(model_obs)} but {env_id} gives {_space_summary(env_obs)};"
            f" this agent was trained for another env; pass the env it was trained on"
        )
    same_act = type(model_act) is type(env_act) and (
        (isinstance(env_act, gym.spaces.Discrete) and model_act.n == env_act.n)
        or (isinstance(env_act, gym.spaces.Box) and model_act.shape == env_act.shape)
    )
    if not same_act:
        raise SpaceMismatchError(
            f"the agent acts in {_space_summary(model_act)} but {env_id} takes {_space_summary(env_act)};"
            " this agent was trained for another env (LunarLander-v3 is discrete, LunarLanderContinuous-v3 continuous)"
        )


class InferenceOnlyOptimizer:
    """Stands in for the policy's optimizer: xrl never trains a loaded agent.

    Building the real one (Adam) imports ``torch._dynamo``, which costs over a second and a half
    on every load, most of a cold dashboard start.
    """

    def __init__(self, params=None, lr: float = 0.0, **kwargs) -> None:
        self.param_groups: list = []

    def state_dict(self) -> dict:
        return {}

    def load_state_dict(self, state_dict, strict: bool = True) -> None:
        pass  # the saved optimizer state only matters for further training

    def zero_grad(self, set_to_none: bool = True) -> None:
        pass

    def step(self, closure=None):
        raise RuntimeError("agents loaded by xrl are for inference only; load with stable_baselines3 to train")


def _inference_kwargs(policy_kwargs) -> dict:
    policy_kwargs = dict(policy_kwargs or {})
    policy_kwargs["optimizer_class"] = InferenceOnlyOptimizer
    policy_kwargs.pop("optimizer_kwargs", None)
    return policy_kwargs


def _trusted_objects(path: Path) -> dict:
    """``custom_objects`` for a trusted file: SB3 unpickles it; constant schedules, the stand-in optimizer."""
    from stable_baselines3.common.save_util import load_from_zip_file

    data, _, _ = load_from_zip_file(path, device="cpu", custom_objects=CUSTOM_OBJECTS, load_data=True)
    return {**CUSTOM_OBJECTS, "policy_kwargs": _inference_kwargs((data or {}).get("policy_kwargs"))}


def _restricted_objects(path: Path, data: dict) -> dict:
    """``custom_objects`` holding every pickled entry, decoded by the allow-list (so SB3 unpickles nothing)."""
    decoded = decode_data(path, data)
    kwargs = decoded.get("policy_kwargs", data.get("policy_kwargs"))
    if kwargs is not None and not isinstance(kwargs, dict):
        raise AgentLoadError(f"{path}: its policy_kwargs entry is not a dict; this is not a stable-baselines3 agent")
    missing = [k for k in ("observation_space", "action_space", "policy_class") if k not in data]
    if missing:
        raise AgentLoadError(f"{path} lacks {', '.join(missing)}; it is not a stable-baselines3 agent")
    leftover = [k for k, v in data.items() if is_serialized(v) and k not in decoded]
    if leftover:  # never reached: decode_data covers every pickled entry; SB3 would unpickle these
        raise AgentLoadError(f"{path}: entries {leftover} were not decoded")
    return {**decoded, **CUSTOM_OBJECTS, "policy_kwargs": _inference_kwargs(kwargs)}


@dataclass
class Agent:
    """An SB3 model bound to one supported env."""

    model: object
    spec: EnvSpec
    algorithm: str
    path: Path | None = None
    sha256: str | None = None

    @property
    def env_id(self) -> str:
        return self.spec.id

    @property
    def has_critic(self) -> bool:
        return self.algorithm in ("PPO", "A2C")

    def __repr__(self) -> str:
        return f"Agent({self.algorithm}, env={self.env_id!r}, path={str(self.path)!r})"

    # -- torch helpers -------------------------------------------------------------------------
    def _obs_tensor(self, obs: np.ndarray):
        import torch

        obs = np.asarray(obs, dtype=np.float32)
        if obs.ndim == 1:
            obs = obs[None]
        if not obs.flags.writeable:  # a read-only view (e.g. of a dataset): torch wants memory it may write
            obs = obs.copy()
        return torch.as_tensor(obs, device=self.model.policy.device)

    def _distribution(self, obs_t):
        return self.model.policy.get_distribution(obs_t)

    # -- public batched API --------------------------------------------------------------------
    def act(
        self,
        obs: np.ndarray,
        deterministic: bool = True,
        rng: np.random.Generator | None = None,
        noise: np.ndarray | None = None,
    ) -> np.ndarray:
        """Env actions for a batch: (N,) ints for discrete envs, (N, dim) float32 (clipped) for continuous.

        Sampling uses ``noise`` if given (uniforms of shape (N,) for discrete actions, standard
        normals of shape (N, dim) for continuous ones), else draws it from ``rng``. Passing noise
        drawn per episode makes a sampled episode independent of what else is in the batch.
        """
        import torch

        with torch.no_grad():
            obs_t = self._obs_tensor(obs)
            if self.algorithm == "DQN":
                q = self.model.q_net(obs_t).cpu().numpy()
                actions = q.argmax(axis=1)
                if not deterministic:
                    # epsilon-greedy with the agent's final exploration rate; one uniform per row
                    # decides both whether to explore and which action to take.
                    if noise is None:
                        noise = (rng or np.random.default_rng()).random(len(actions))
                    u = np.asarray(noise, dtype=np.float64)
                    eps = float(getattr(self.model, "exploration_final_eps", 0.05))
                    random_action = np.minimum((u / max(eps, 1e-12) * q.shape[1]).astype(np.int64), q.shape[1] - 1)
                    actions = np.where(u < eps, random_action, actions)
                return actions.astype(np.int64)
            dist = self._distribution(obs_t)
            if self.spec.is_continuous:
                mean = dist.distribution.mean.cpu().numpy()
                if deterministic:
                    actions = mean
                else:
                    std = dist.distribution.stddev.cpu().numpy()
                    if noise is None:
                        noise = (rng or np.random.default_rng()).standard_normal(mean.shape)
                    actions = mean + std * np.asarray(noise).reshape(mean.shape)
                low, high = self.model.action_space.low, self.model.action_space.high
                return np.clip(actions, low, high).astype(np.float32)
            probs = dist.distribution.probs.cpu().numpy().astype(np.float64)
            if deterministic:
                return probs.argmax(axis=1).astype(np.int64)
            if noise is None:
                noise = (rng or np.random.default_rng()).random(len(probs))
            u = np.asarray(noise, dtype=np.float64).reshape(-1, 1)
            cum = np.cumsum(probs / probs.sum(axis=1, keepdims=True), axis=1)
            return np.minimum((u > cum).sum(axis=1), probs.shape[1] - 1).astype(np.int64)

    def values(self, obs: np.ndarray) -> np.ndarray:
        """V(o) for a batch, shape (N,). For DQN, V(o) = max_a Q(o, a)."""
        import torch

        with torch.no_grad():
            obs_t = self._obs_tensor(obs)
            if self.algorithm == "DQN":
                return self.model.q_net(obs_t).max(dim=1).values.cpu().numpy().astype(np.float64)
            return self.model.policy.predict_values(obs_t).flatten().cpu().numpy().astype(np.float64)

    def action_probs(self, obs: np.ndarray) -> np.ndarray:
        """pi(.|o) over the env's actions, or over the action grid (density at grid points, normalized).

        Shape (N, K). A DQN's greedy policy gives one-hot rows.
        """
        import torch

        with torch.no_grad():
            obs_t = self._obs_tensor(obs)
            n = obs_t.shape[0]
            if self.algorithm == "DQN":
                q = self.model.q_net(obs_t).cpu().numpy()
                out = np.zeros_like(q, dtype=np.float64)
                out[np.arange(n), q.argmax(axis=1)] = 1.0
                return out
            dist = self._distribution(obs_t)
            if not self.spec.is_continuous:
                return dist.distribution.probs.cpu().numpy().astype(np.float64)
            grid = torch.as_tensor(self.spec.action_grid, device=obs_t.device)
            logps = []
            for k in range(grid.shape[0]):
                a = grid[k].expand(n, -1)
                logps.append(dist.log_prob(a).cpu().numpy().astype(np.float64))
            logp = np.stack(logps, axis=1)
            logp -= logp.max(axis=1, keepdims=True)
            p = np.exp(logp)
            return p / p.sum(axis=1, keepdims=True)

    def q_values(self, obs: np.ndarray) -> np.ndarray:
        """A DQN's own Q(o, .), shape (N, K)."""
        import torch

        if self.algorithm != "DQN":
            raise UnsupportedSpaceError(
                f"the {self.algorithm} agent has no Q-network; use the 'tabular' or 'lookahead' Q-estimator"
            )
        with torch.no_grad():
            return self.model.q_net(self._obs_tensor(obs)).cpu().numpy().astype(np.float64)


def load_agent(path: str | os.PathLike, env_id: str, algorithm: str | None = None, trust: bool = False) -> Agent:
    """Load an SB3 zip for ``env_id``; the algorithm is read from the file unless given.

    By default nothing in the file is executed: pickled entries go through the allow-list of
    :mod:`xrl_core.agent_zip` and a file that needs more is refused (:class:`UntrustedAgentError`).
    ``trust=True`` runs SB3's own loader, which unpickles whatever the file holds.
    """
    import stable_baselines3 as sb3

    spec = get_env_spec(env_id)
    path = Path(path)
    data = read_zip_data(path)
    algo = ALGORITHMS[algorithm.upper()] if algorithm else detect_algorithm(data)
    cls = getattr(sb3, algo)
    env = make_env(env_id)
    try:
        if trust:
            custom_objects = _trusted_objects(path)
        else:
            custom_objects = _restricted_objects(path, data)
            # Refuse another env's agent before building anything from it.
            check_spaces(custom_objects["observation_space"], custom_objects["action_space"], env, env_id)
            check_weights(path)
        try:
            model = cls.load(path, device="cpu", custom_objects=custom_objects)
        except Exception as exc:
            raise AgentLoadError(
                f"{path} could not be loaded as {algo} ({type(exc).__name__}: {str(exc)[:200]});"
                " if it is another algorithm pass --algo"
            ) from None
        check_spaces(model.observation_space, model.action_space, env, env_id)
    finally:
        env.close()
    return Agent(model=model, spec=spec, algorithm=algo, path=path, sha256=file_sha256(path))
