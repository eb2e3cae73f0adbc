"""Exact state at step t of a recorded episode.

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
bit for bit. Every restore is checked: the restored observation must equal the recorded ``o_t``
bit for bit, otherwise :class:`ReplayMismatchError` (:class:`NondeterministicEnvError` when two
replays of the same seed and actions disagree with each other).
"""

from __future__ import annotations

import copy
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from xrl_core.envs import get_env_spec, make_env
from xrl_core.errors import (
    NondeterministicEnvError,
    ReplayMismatchError,
    StepOutOfRangeError,
)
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


def _nondeterministic(env_id: str, detail: str) -> NondeterministicEnvError:
    return NondeterministicEnvError(
        f"{env_id} is not deterministic under seed + action replay ({detail}); xrl restores states by replaying"
        " an episode's seed and actions, so it cannot branch or render this env's episodes. Make the env draw"
        " its randomness from self.np_random (seeded by reset), or register it with a state route of its own"
        " (docs/ENVS.md)")


def _first_divergence(env_id: str, traj: Trajectory, t: int) -> int | None:
    """Two fresh replays of ``traj``'s seed and first ``t`` actions: the first step where they disagree."""
    runs = []
    for _ in range(2):
        env = make_env(env_id)
        try:
            obs, _ = env.reset(seed=traj.seed)
            seen = [np.asarray(obs, np.float32)]
            for action in traj.actions[:t]:
                obs, *_ = env.step(action)
                seen.append(np.asarray(obs, np.float32))
        finally:
            env.close()
        runs.append(seen)
    for i, (a, b) in enumerate(zip(*runs)):
        if not np.array_equal(a, b):
            return i
    return None


def _verify(env_id: str, traj: Trajectory, t: int, obs: np.ndarray, route: str) -> None:
    if not np.array_equal(np.asarray(obs, np.float32), traj.observations[t]):
        diverged = _first_divergence(env_id, traj, t)
        if diverged is not None:
            raise _nondeterministic(env_id, f"two replays of episode {traj.episode_id} from seed {traj.seed} part at"
                                            f" step {diverged}")
        raise ReplayMismatchError(
            f"{route} route: restoring episode {traj.episode_id} of {env_id} at step {t} gave a different observation"
            " than recorded; the dataset was recorded with another env version or its actions were not the ones"
            " the env took (see docs: exact replay)"
        )


def check_replayable(env_id: str) -> None:
    """Refuse, before any work, an env whose derivation probe found replay inexact."""
    if not get_env_spec(env_id).replay_exact:
        import gymnasium as gym

        flagged = env_id in gym.registry and gym.registry[env_id].nondeterministic
        raise _nondeterministic(env_id, "its Gymnasium spec says nondeterministic=True" if flagged else
                                "two replays of one seed and one action sequence gave different observations")


@dataclass
class ReplayRoute:
    """Reset with the seed, step the prefix."""

    name: str = "replay"

    def restore(self, env_id: str, traj: Trajectory, t: int, render_mode: str | None = None):
        env = make_env(env_id, render_mode=render_mode, checked=False)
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

    def states(self, env_id: str, traj: Trajectory) -> list:
        key = self._key(env_id, traj)
        if key in self._states:
            self._states.move_to_end(key)
            return self._states[key]
        env = make_env(env_id)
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

    def restore(self, env_id: str, traj: Trajectory, t: int, render_mode: str | None = None):
        snap = self.states(env_id, traj)[t]
        env = make_env(env_id, render_mode=render_mode, checked=False)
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
            from xrl_core.errors import UnsupportedEnvError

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
        from gymnasium.envs.mujoco.mujoco_env import MujocoEnv
    except Exception:  # noqa: BLE001 - MuJoCo not installed: no env is a MuJoCo env
        return None
    return MujocoEnv


class MujocoStateRoute(_RecordedStateRoute):
    """``set_state(qpos, qvel)`` plus MuJoCo's other integration state (warm start, act, ctrl, time)."""

    name = "mujoco_state"

    def supports(self, env) -> bool:
        cls = _mujoco_env_class()
        return cls is not None and isinstance(env.unwrapped, cls) and hasattr(env.unwrapped, "_get_obs")

    @staticmethod
    def _signature():
        import mujoco

        return int(mujoco.mjtState.mjSTATE_INTEGRATION)

    def snapshot(self, env):
        import mujoco

        u = env.unwrapped
        full = np.empty(mujoco.mj_stateSize(u.model, self._signature()), np.float64)
        mujoco.mj_getState(u.model, u.data, full, self._signature())
        return u.data.qpos.copy(), u.data.qvel.copy(), full

    def apply(self, env, snap) -> np.ndarray:
        import mujoco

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


def restore_state(traj: Trajectory, t: int, env_id: str, route: str | None = None, render_mode: str | None = None):
    """A live env in the exact state of step ``t`` (before a_t), and its observation, verified.

    ``t`` may equal the length (the final state). The env's time limit counts from the episode's
    start, so a branch from here is truncated at the env's own limit.
    """
    t = check_step(traj, t, allow_final=True)
    check_replayable(env_id)
    traj.require_seed("restoring its exact state")
    name = route or get_env_spec(env_id).state_route
    router = ROUTES[name]
    env, obs = router.restore(env_id, traj, t, render_mode=render_mode)
    _verify(env_id, traj, t, obs, name)
    return env, obs


def verify_replay(traj: Trajectory, env_id: str) -> None:
    """Replay a whole episode and raise :class:`ReplayMismatchError` at the first divergence."""
    check_replayable(env_id)
    traj.require_seed("replay")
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


def check_recorded_episode(traj: Trajectory, env_id: str) -> None:
    """Replay ``traj`` from its seed with its own actions to its end, once, and raise a one-line
    :class:`ReplayMismatchError` naming the episode and the first step where the env differs from the file
    (observation, reward, or where and how the episode ends).

    Branches are compared with the file's return and end flags, while the original is otherwise replayed
    only to a branch step: an episode edited after that step (an action, a reward, an end flag) would be
    compared as if the env had played it.
    """
    check_replayable(env_id)
    traj.require_seed("replay")
    where = f"episode {traj.episode_id}"
    fix = "; the file's episode is not what the env plays (edited, or recorded with another env version)"
    env = make_env(env_id)
    try:
        obs, _ = env.reset(seed=traj.seed)
        if not np.array_equal(np.asarray(obs, np.float32), traj.observations[0]):
            raise ReplayMismatchError(f"{where}: replayed from seed {traj.seed}, the first observation differs from"
                                      f" the file's{fix}")
        terminated = truncated = False
        T = traj.length
        for t in range(T):
            if terminated or truncated:
                raise ReplayMismatchError(f"{where}: replayed to its end, the env ends it after step {t - 1}"
                                          f" (terminated={bool(terminated)}, truncated={bool(truncated)}) while the"
                                          f" file goes on to step {T - 1}{fix}")
            obs, reward, terminated, truncated, _ = env.step(traj.actions[t])
            if float(reward) != float(traj.rewards[t]):
                raise ReplayMismatchError(f"{where}: replayed to its end, step {t} gives reward {float(reward):.6g},"
                                          f" the file {float(traj.rewards[t]):.6g}{fix}")
            if not np.array_equal(np.asarray(obs, np.float32), traj.observations[t + 1]):
                raise ReplayMismatchError(f"{where}: replayed to its end, the observation after step {t} differs"
                                          f" from the file's (its action {_action_text(traj.actions[t])} is not the"
                                          f" one that led there){fix}")
        if (bool(terminated), bool(truncated)) != (bool(traj.terminated), bool(traj.truncated)):
            raise ReplayMismatchError(f"{where}: replayed to its end, its last step {T - 1} ends with"
                                      f" terminated={bool(terminated)}, truncated={bool(truncated)}, the file"
                                      f" records terminated={bool(traj.terminated)},"
                                      f" truncated={bool(traj.truncated)}{fix}")
    finally:
        env.close()


def _action_text(action) -> str:
    a = np.asarray(action)
    return str(a.item()) if a.ndim == 0 else np.array2string(a, precision=3, separator=", ", max_line_width=10 ** 6)


def _probe_episode(env_id: str) -> Trajectory:
    """A short episode of seeded random actions (``PROBE_STEPS`` at most), recorded like a dataset's."""
    env = make_env(env_id)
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


def _continues_exactly(route, env_id: str, traj: Trajectory, t: int) -> bool:
    """Restore step ``t`` by ``route`` and step on: the same observations and rewards as recorded, bit for bit."""
    try:
        env, obs = route.restore(env_id, traj, t)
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


def probe_routes(env_id: str) -> tuple[str, bool]:
    """(the fastest exact route, whether seed + action replay is exact) for ``env_id``, from a probe.

    A short random episode is replayed by a second env; if the two disagree the env is not
    deterministic under replay. Otherwise the first direct route that supports the env and whose
    restores at several steps continue exactly like the recording is chosen, else ``replay``.
    """
    traj = _probe_episode(env_id)
    try:
        _verify_steps(env_id, traj)
    except ReplayMismatchError:
        return "replay", False
    env = make_env(env_id)
    try:
        candidates = [name for name in DIRECT_ROUTES if ROUTES[name].supports(env)]
    finally:
        env.close()
    steps = sorted({0, traj.length // 3, (2 * traj.length) // 3, traj.length})
    for name in candidates:
        route = ROUTES[name]
        if all(_continues_exactly(route, env_id, traj, t) for t in steps):
            return name, True
    return "replay", True


def _verify_steps(env_id: str, traj: Trajectory) -> None:
    env = make_env(env_id)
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
