"""Small stand-ins for the metric tests: an agent with a known critic and hand-made trajectories."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from xrl_core.data.dataset import Dataset
from xrl_core.envs.spec import get_env_spec
from xrl_core.data.trajectory import Trajectory


class FakeAgent:
    """V(o) = value_scale * o[0] (or ``value_fn``); pi uniform unless ``probs_fn`` is given."""

    def __init__(self, env_id: str = "Acrobot-v1", gamma: float | None = 0.5, value_scale: float = 10.0,
                 value_fn=None, probs_fn=None, algorithm: str = "PPO", q_fn=None) -> None:
        self.spec = get_env_spec(env_id)
        self.env_id = env_id
        self.algorithm = algorithm
        self.model = SimpleNamespace(gamma=gamma) if gamma is not None else SimpleNamespace()
        self.sha256 = None
        self.value_scale = value_scale
        self.value_fn = value_fn
        self.probs_fn = probs_fn
        self.q_fn = q_fn
        self.value_calls = 0

    def values(self, obs):
        self.value_calls += 1
        obs = np.asarray(obs, np.float64).reshape(len(obs), -1)
        if self.value_fn is not None:
            return np.asarray(self.value_fn(obs), np.float64)
        return self.value_scale * obs[:, 0]

    def action_probs(self, obs):
        obs = np.asarray(obs, np.float64).reshape(len(obs), -1)
        if self.probs_fn is not None:
            return np.asarray(self.probs_fn(obs), np.float64)
        K = self.spec.n_actions
        return np.full((len(obs), K), 1.0 / K)

    def q_values(self, obs):
        from xrl_core.foundations.errors import UnsupportedSpaceError

        if self.q_fn is None:
            raise UnsupportedSpaceError("no Q-network")
        return np.asarray(self.q_fn(np.asarray(obs, np.float64)), np.float64)


def make_traj(episode_id: int, first_dims, actions, rewards, terminated=False, truncated=False, obs_dim: int = 6,
              fill: float = 0.25, seed: int = 0, collected_at_timestep: int = 0) -> Trajectory:
    """A trajectory whose observation dim 0 follows ``first_dims`` and every other dim is ``fill``."""
    obs = np.full((len(first_dims), obs_dim), fill, np.float32)
    obs[:, 0] = first_dims
    return Trajectory(episode_id=episode_id, seed=seed, observations=obs, actions=np.asarray(actions, np.int64),
                      rewards=np.asarray(rewards, np.float64), terminated=terminated, truncated=truncated,
                      collected_at_timestep=collected_at_timestep)


def tiny_dataset() -> Dataset:
    """Two Acrobot-shaped episodes whose Q-table is worked out by hand in test_q_estimators."""
    a = make_traj(0, [0.25, 0.75, 0.25], [0, 1], [1.0, 2.0], terminated=True)
    b = make_traj(1, [0.25, 0.25, 0.75], [0, 2], [3.0, -1.0], truncated=True)
    return Dataset(env_id="Acrobot-v1", trajectories=[a, b], kind="collected")


def real_prefix(env_id: str, steps: int, seed: int = 3, policy_seed: int = 0, episode_id: int = 0) -> Trajectory:
    """The first ``steps`` steps of a real episode under a random policy (neither flag set: a cut-off episode)."""
    from xrl_core.envs.spec import make_env

    spec = get_env_spec(env_id)
    rng = np.random.default_rng(policy_seed)
    env = make_env(env_id)
    obs, _ = env.reset(seed=seed)
    observations, actions, rewards = [obs], [], []
    terminated = truncated = False
    for _ in range(steps):
        k = int(rng.integers(spec.n_actions))
        action = spec.env_action(k)
        if spec.is_continuous:  # off-grid actions, as a real continuous policy takes
            action = np.clip(action * 0.7 + rng.normal(0, 0.2, action.shape), -1, 1).astype(np.float32)
        obs, r, terminated, truncated, _ = env.step(action)
        observations.append(obs)
        actions.append(action)
        rewards.append(float(r))
        if terminated or truncated:
            break
    env.close()
    return Trajectory(episode_id=episode_id, seed=seed, observations=np.asarray(observations, np.float32),
                      actions=np.asarray(actions), rewards=np.asarray(rewards, np.float64),
                      terminated=bool(terminated), truncated=bool(truncated))


def one_step_q(env_id: str, traj: Trajectory, agent, gamma: float) -> np.ndarray:
    """Lookahead Q computed independently: replay the prefix in a fresh env per branch, step, bootstrap."""
    from xrl_core.envs.spec import make_env

    spec = get_env_spec(env_id)
    q = np.zeros((traj.length, spec.n_actions))
    for t in range(traj.length):
        for k in range(spec.n_actions):
            env = make_env(env_id)
            env.reset(seed=traj.seed)
            for a in traj.actions[:t]:
                env.step(a)
            o2, r, term, _trunc, _ = env.step(spec.env_action(k))
            env.close()
            v = float(agent.values(np.asarray(o2, np.float32)[None])[0])
            q[t, k] = r + gamma * (0.0 if term else v)
    return q


class RandomPolicy:
    """A seeded random policy over an env's action space: real short episodes without training."""

    def __init__(self, env_id, seed=0):
        from xrl_core.envs.spec import make_env

        self.space = make_env(env_id).action_space
        self.space.seed(seed)

    def act(self, obs, deterministic=True, rng=None, noise=None):
        return np.array([self.space.sample() for _ in range(len(obs))])
