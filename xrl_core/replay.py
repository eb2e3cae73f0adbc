"""Exact state at step t of a recorded episode.

Two routes, in a registry keyed by name:

- ``replay`` (generic, every env): reset with the episode's seed and step the action prefix.
  Deep-copying LunarLander does not copy its Box2D world, so this is the route for it.
- ``acrobot_state`` (Acrobot only): replay the episode once, keep the physical state vector of
  every step, then set ``env.unwrapped.state`` directly; O(1) per restore after the first.

Every restore is checked: the restored observation must equal the recorded ``o_t`` bit for bit,
otherwise :class:`ReplayMismatchError`.
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass

import numpy as np

from xrl_core.envs import get_env_spec, make_env
from xrl_core.errors import ReplayMismatchError, StepOutOfRangeError
from xrl_core.registry import Registry
from xrl_core.trajectory import Trajectory


def check_step(traj: Trajectory, t: int, allow_final: bool = False) -> int:
    """``t`` as an int, or a clear error if it lies outside the trajectory."""
    last = traj.length if allow_final else traj.length - 1
    if not isinstance(t, (int, np.integer)) or t < 0 or t > last:
        raise StepOutOfRangeError(
            f"step {t} is outside episode {traj.episode_id}, which has steps 0..{last} (length {traj.length})"
        )
    return int(t)


def _time_limit(env):
    from gymnasium.wrappers import TimeLimit

    e = env
    while e is not None:
        if isinstance(e, TimeLimit):
            return e
        e = getattr(e, "env", None)
    return None


def _verify(env_id: str, traj: Trajectory, t: int, obs: np.ndarray, route: str) -> None:
    if not np.array_equal(np.asarray(obs, np.float32), traj.observations[t]):
        raise ReplayMismatchError(
            f"{route} route: restoring episode {traj.episode_id} of {env_id} at step {t} gave a different observation"
            " than recorded; the dataset was recorded with another env version or its actions were not the ones"
            " the env took (see docs: exact replay)"
        )


@dataclass
class ReplayRoute:
    """Reset with the seed, step the prefix."""

    name: str = "replay"

    def restore(self, env_id: str, traj: Trajectory, t: int, render_mode: str | None = None):
        env = make_env(env_id, render_mode=render_mode)
        obs, _ = env.reset(seed=traj.seed)
        # Discrete actions as plain ints: the env's action check is cheaper for them.
        prefix = traj.actions[:t].tolist() if traj.actions.ndim == 1 else traj.actions[:t]
        for action in prefix:
            obs, *_ = env.step(action)
        return env, obs


class AcrobotStateRoute:
    """Set Acrobot's state vector (theta1, theta2, dtheta1, dtheta2) from a one-pass replay."""

    name = "acrobot_state"

    def __init__(self, cache_size: int = 64) -> None:
        self._states: OrderedDict[tuple, np.ndarray] = OrderedDict()
        self._cache_size = cache_size

    def _key(self, env_id: str, traj: Trajectory) -> tuple:
        return (env_id, traj.episode_id, traj.seed, traj.length, hash(np.ascontiguousarray(traj.actions).tobytes()))

    def states(self, env_id: str, traj: Trajectory) -> np.ndarray:
        key = self._key(env_id, traj)
        if key in self._states:
            self._states.move_to_end(key)
            return self._states[key]
        env = make_env(env_id)
        env.reset(seed=traj.seed)
        states = [np.array(env.unwrapped.state, dtype=np.float64)]
        for a in traj.actions:
            env.step(a)
            states.append(np.array(env.unwrapped.state, dtype=np.float64))
        env.close()
        arr = np.stack(states)
        self._states[key] = arr
        if len(self._states) > self._cache_size:
            self._states.popitem(last=False)
        return arr

    def restore(self, env_id: str, traj: Trajectory, t: int, render_mode: str | None = None):
        state = self.states(env_id, traj)[t]
        env = make_env(env_id, render_mode=render_mode)
        env.reset(seed=traj.seed)
        env.unwrapped.state = state.copy()
        tl = _time_limit(env)
        if tl is not None:
            tl._elapsed_steps = t
        return env, np.asarray(env.unwrapped._get_ob(), dtype=np.float32)


ROUTES: Registry = Registry("exact-state route")
ROUTES.register("replay", ReplayRoute())
ROUTES.register("acrobot_state", AcrobotStateRoute())


def restore_state(traj: Trajectory, t: int, env_id: str, route: str | None = None, render_mode: str | None = None):
    """A live env in the exact state of step ``t`` (before a_t), and its observation, verified.

    ``t`` may equal the length (the final state). The env's time limit counts from the episode's
    start, so a branch from here is truncated at the env's own limit.
    """
    t = check_step(traj, t, allow_final=True)
    name = route or get_env_spec(env_id).state_route
    router = ROUTES[name]
    env, obs = router.restore(env_id, traj, t, render_mode=render_mode)
    _verify(env_id, traj, t, obs, name)
    return env, obs


def verify_replay(traj: Trajectory, env_id: str) -> None:
    """Replay a whole episode and raise :class:`ReplayMismatchError` at the first divergence."""
    env = make_env(env_id)
    try:
        obs, _ = env.reset(seed=traj.seed)
        _verify(env_id, traj, 0, obs, "replay")
        terminated = truncated = False
        for t, action in enumerate(traj.actions):
            obs, reward, terminated, truncated, _ = env.step(action)
            _verify(env_id, traj, t + 1, obs, "replay")
            if reward != traj.rewards[t]:
                raise ReplayMismatchError(
                    f"episode {traj.episode_id}: reward at step {t} is {reward}, recorded {traj.rewards[t]}"
                )
        if (bool(terminated), bool(truncated)) != (traj.terminated, traj.truncated):
            raise ReplayMismatchError(f"episode {traj.episode_id}: the replay ended differently than recorded")
    finally:
        env.close()
