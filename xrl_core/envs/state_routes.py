"""Exact-state routes: how an env is put in the state of step t of a recorded episode, and which route an env gets.

Routes, in a registry keyed by name; an env's spec names the fastest one that is exact for it:

- ``replay`` (generic, every env): reset with the episode's seed and step the action prefix.
  Deep-copying LunarLander does not copy its Box2D world, so this is the route for it.
- ``classic_state`` (Gymnasium's classic-control envs; ``acrobot_state`` is its old name): replay
  the episode once, keep the attributes that make up the env's whole state at every step (declared
  per env class in ``CLASSIC_STATES``, read off each env's source), then set them directly; O(1)
  per restore after the first.
- ``mujoco_state`` (MuJoCo envs): the same with MuJoCo's state: ``set_state(qpos, qvel)`` plus the
  rest of the integration state (warm start, actuators, time), so that stepping on is bit-exact.

A derived spec's route is chosen by :func:`probe_routes`, which also checks that the env replays
at all: a direct route is used only when restores and the steps after them match a plain replay
bit for bit. A route makes its envs through the spec it is given (``spec.make``), so this module
sits below :mod:`xrl_core.envs.spec`, whose derivation runs the probe; restoring a recorded episode's
state, checked against its observations, is :func:`xrl_core.envs.replay.restore_state`.
"""

from __future__ import annotations

import copy
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from gymnasium.wrappers import TimeLimit

from xrl_core.data.trajectory import Trajectory
from xrl_core.foundations.errors import ReplayMismatchError, UnsupportedEnvError
from xrl_core.foundations.lazy import lazy_import
from xrl_core.foundations.registry import Registry


class EnvMaker(Protocol):
    """What a route needs of an env's spec (:class:`xrl_core.envs.spec.EnvSpec`): its id and fresh envs."""

    id: str

    def make(self, render_mode: str | None = None, checked: bool = True): ...


def _time_limit(env):
    e = env
    while e is not None:
        if isinstance(e, TimeLimit):
            return e
        e = getattr(e, "env", None)
    return None


@dataclass
class ReplayRoute:
    """Reset with the seed, step the prefix."""

    name: str = "replay"

    def restore(self, spec: EnvMaker, traj: Trajectory, t: int, render_mode: str | None = None):
        env = spec.make(render_mode=render_mode, checked=False)
        obs, _ = env.reset(seed=traj.seed)
        # Discrete actions as plain ints: the env's action check is cheaper for them.
        prefix = traj.actions[:t].tolist() if traj.actions.ndim == 1 else traj.actions[:t]
        for action in prefix:
            obs, *_ = env.step(action)
        return env, obs


    def supports(self, env) -> bool:
        return True


def _state_obs(u) -> np.ndarray:
    return np.array(u.state, dtype=np.float32)


@dataclass(frozen=True)
class StateDeclaration:
    """The attributes of an env's unwrapped object that hold its whole state, and its observation of them."""

    attributes: tuple[str, ...]
    observe: Callable


# Read off each env's source (gymnasium/envs/classic_control): what step() reads and writes besides the
# seeded np_random (which reset restores), and how the observation is made from it.
CLASSIC_STATES: dict[str, StateDeclaration] = {
    # obs = float32(state); steps_beyond_terminated decides the reward of a step after termination.
    "gymnasium.envs.classic_control.cartpole:CartPoleEnv": StateDeclaration(("state", "steps_beyond_terminated"),
                                                                            _state_obs),
    # obs = float32(state): (position, velocity); a tuple of float64 after a step, an array after reset.
    "gymnasium.envs.classic_control.mountain_car:MountainCarEnv": StateDeclaration(("state",), _state_obs),
    "gymnasium.envs.classic_control.continuous_mountain_car:Continuous_MountainCarEnv": StateDeclaration(
        ("state",), _state_obs),
    # obs = [cos th, sin th, thdot] of state = (th, thdot); last_u is drawn by render().
    "gymnasium.envs.classic_control.pendulum:PendulumEnv": StateDeclaration(("state", "last_u"),
                                                                            lambda u: u._get_obs()),
    # obs = [cos th1, sin th1, cos th2, sin th2, dth1, dth2] of state = (th1, th2, dth1, dth2).
    "gymnasium.envs.classic_control.acrobot:AcrobotEnv": StateDeclaration(("state",), lambda u: u._get_ob()),
}


def _class_key(env) -> str:
    cls = type(env.unwrapped)
    return f"{cls.__module__}:{cls.__qualname__}"


class _RecordedStateRoute:
    """Replay an episode once, keep a snapshot of the env's state at every step, restore one directly."""

    name = ""

    def __init__(self, cache_size: int = 64) -> None:
        self._states: OrderedDict[tuple, list] = OrderedDict()
        self._cache_size = cache_size

    def _key(self, env_id: str, traj: Trajectory) -> tuple:
        return (env_id, traj.episode_id, traj.seed, traj.length, hash(np.ascontiguousarray(traj.actions).tobytes()))

    def snapshot(self, env):  # pragma: no cover - overridden
        raise NotImplementedError

    def apply(self, env, snap) -> np.ndarray:  # pragma: no cover - overridden
        raise NotImplementedError

    def states(self, spec: EnvMaker, traj: Trajectory) -> list:
        key = self._key(spec.id, traj)
        if key in self._states:
            self._states.move_to_end(key)
            return self._states[key]
        env = spec.make()
        try:
            env.reset(seed=traj.seed)
            snaps = [self.snapshot(env)]
            for a in traj.actions:
                env.step(a)
                snaps.append(self.snapshot(env))
        finally:
            env.close()
        self._states[key] = snaps
        if len(self._states) > self._cache_size:
            self._states.popitem(last=False)
        return snaps

    def restore(self, spec: EnvMaker, traj: Trajectory, t: int, render_mode: str | None = None):
        snap = self.states(spec, traj)[t]
        env = spec.make(render_mode=render_mode, checked=False)
        env.reset(seed=traj.seed)
        obs = self.apply(env, snap)
        tl = _time_limit(env)
        if tl is not None:
            tl._elapsed_steps = t
        return env, obs


class ClassicStateRoute(_RecordedStateRoute):
    """Set a classic-control env's declared state attributes (``CLASSIC_STATES``) from a one-pass replay."""

    def __init__(self, name: str = "classic_state", cache_size: int = 64) -> None:
        super().__init__(cache_size)
        self.name = name

    def supports(self, env) -> bool:
        return _class_key(env) in CLASSIC_STATES

    def _declaration(self, env) -> StateDeclaration:
        key = _class_key(env)
        if key not in CLASSIC_STATES:
            raise UnsupportedEnvError(f"the {self.name} route knows the classic-control envs"
                                      f" ({', '.join(k.rsplit(':', 1)[1] for k in CLASSIC_STATES)}), not {key}")
        return CLASSIC_STATES[key]

    def snapshot(self, env):
        u = env.unwrapped
        return {a: copy.deepcopy(getattr(u, a)) for a in self._declaration(env).attributes}

    def apply(self, env, snap) -> np.ndarray:
        u = env.unwrapped
        for attr, value in snap.items():
            setattr(u, attr, copy.deepcopy(value))
        return np.asarray(self._declaration(env).observe(u), dtype=np.float32)


def _mujoco_env_class():
    try:
        return lazy_import("gymnasium.envs.mujoco.mujoco_env").MujocoEnv
    except Exception:  # noqa: BLE001 - MuJoCo not installed: no env is a MuJoCo env
        return None


class MujocoStateRoute(_RecordedStateRoute):
    """``set_state(qpos, qvel)`` plus MuJoCo's other integration state (warm start, act, ctrl, time)."""

    name = "mujoco_state"

    def supports(self, env) -> bool:
        cls = _mujoco_env_class()
        return cls is not None and isinstance(env.unwrapped, cls) and hasattr(env.unwrapped, "_get_obs")

    @staticmethod
    def _signature():
        mujoco = lazy_import("mujoco")

        return int(mujoco.mjtState.mjSTATE_INTEGRATION)

    def snapshot(self, env):
        mujoco = lazy_import("mujoco")

        u = env.unwrapped
        full = np.empty(mujoco.mj_stateSize(u.model, self._signature()), np.float64)
        mujoco.mj_getState(u.model, u.data, full, self._signature())
        return u.data.qpos.copy(), u.data.qvel.copy(), full

    def apply(self, env, snap) -> np.ndarray:
        mujoco = lazy_import("mujoco")

        u = env.unwrapped
        qpos, qvel, full = snap
        u.set_state(qpos, qvel)  # positions, velocities and the quantities mj_forward derives from them
        mujoco.mj_setState(u.model, u.data, full, self._signature())  # what the next step also reads
        return np.asarray(u._get_obs(), dtype=np.float32)


ROUTES: Registry = Registry("exact-state route")
ROUTES.register("replay", ReplayRoute())
ROUTES.register("classic_state", ClassicStateRoute())
ROUTES.register("acrobot_state", ClassicStateRoute("acrobot_state"))  # Acrobot's route, by its first name
ROUTES.register("mujoco_state", MujocoStateRoute())
# The direct routes a derived spec may choose, fastest first (each checked by probe_routes).
DIRECT_ROUTES = ("classic_state", "mujoco_state")
PROBE_STEPS = 60
PROBE_SEED = 12345

def _probe_episode(spec: EnvMaker) -> Trajectory:
    """A short episode of seeded random actions (``PROBE_STEPS`` at most), recorded like a dataset's."""
    env = spec.make()
    try:
        env.action_space.seed(PROBE_SEED)
        obs, _ = env.reset(seed=PROBE_SEED)
        observations, actions, rewards = [obs], [], []
        terminated = truncated = False
        while len(actions) < PROBE_STEPS and not (terminated or truncated):
            action = env.action_space.sample()
            obs, reward, terminated, truncated, _ = env.step(action)
            observations.append(obs)
            actions.append(action)
            rewards.append(float(reward))
    finally:
        env.close()
    return Trajectory(episode_id=-1, seed=PROBE_SEED, observations=np.asarray(observations, dtype=np.float32),
                      actions=np.asarray(actions), rewards=np.asarray(rewards, dtype=np.float64),
                      terminated=bool(terminated), truncated=bool(truncated))


def _continues_exactly(route, spec: EnvMaker, traj: Trajectory, t: int) -> bool:
    """Restore step ``t`` by ``route`` and step on: the same observations and rewards as recorded, bit for bit."""
    try:
        env, obs = route.restore(spec, traj, t)
    except Exception:  # noqa: BLE001 - a route that cannot restore this env is not exact for it
        return False
    try:
        if not np.array_equal(np.asarray(obs, np.float32), traj.observations[t]):
            return False
        for i in range(t, traj.length):
            obs, reward, *_ = env.step(traj.actions[i])
            if not np.array_equal(np.asarray(obs, np.float32), traj.observations[i + 1]) or reward != traj.rewards[i]:
                return False
        return True
    except Exception:  # noqa: BLE001 - nor one whose restored env fails to step on
        return False
    finally:
        env.close()


def probe_routes(spec: EnvMaker) -> tuple[str, bool]:
    """(the fastest exact route, whether seed + action replay is exact) for the env of ``spec``, from a probe.

    A short random episode is replayed by a second env; if the two disagree the env is not
    deterministic under replay. Otherwise the first direct route that supports the env and whose
    restores at several steps continue exactly like the recording is chosen, else ``replay``.
    """
    traj = _probe_episode(spec)
    try:
        _verify_steps(spec, traj)
    except ReplayMismatchError:
        return "replay", False
    env = spec.make()
    try:
        candidates = [name for name in DIRECT_ROUTES if ROUTES[name].supports(env)]
    finally:
        env.close()
    steps = sorted({0, traj.length // 3, (2 * traj.length) // 3, traj.length})
    for name in candidates:
        route = ROUTES[name]
        if all(_continues_exactly(route, spec, traj, t) for t in steps):
            return name, True
    return "replay", True


def _verify_steps(spec: EnvMaker, traj: Trajectory) -> None:
    env = spec.make()
    try:
        obs, _ = env.reset(seed=traj.seed)
        if not np.array_equal(np.asarray(obs, np.float32), traj.observations[0]):
            raise ReplayMismatchError("reset")
        for t, action in enumerate(traj.actions):
            obs, reward, *_ = env.step(action)
            if not np.array_equal(np.asarray(obs, np.float32), traj.observations[t + 1]) or reward != traj.rewards[t]:
                raise ReplayMismatchError(f"step {t}")
    finally:
        env.close()
