"""Exact state at step t of a recorded episode, verified; and replaying a recorded episode against its file.

The route that restores a state is the env spec's (:mod:`xrl_core.envs.state_routes`: ``replay``,
``classic_state``, ``mujoco_state``). Every restore is checked: the restored observation must equal
the recorded ``o_t`` bit for bit, otherwise :class:`ReplayMismatchError`
(:class:`NondeterministicEnvError` when two replays of the same seed and actions disagree with each other).
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np

from xrl_core.data.trajectory import Trajectory
from xrl_core.envs.spec import get_env_spec, make_env
from xrl_core.envs.state_routes import ROUTES
from xrl_core.foundations.errors import NondeterministicEnvError, ReplayMismatchError, StepOutOfRangeError


def check_step(traj: Trajectory, t: int, allow_final: bool = False) -> int:
    """``t`` as an int, or a clear error if it lies outside the trajectory."""
    last = traj.length if allow_final else traj.length - 1
    if not isinstance(t, (int, np.integer)) or t < 0 or t > last:
        raise StepOutOfRangeError(
            f"step {t} is outside episode {traj.episode_id}, which has steps 0..{last} (length {traj.length})"
        )
    return int(t)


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
        flagged = env_id in gym.registry and gym.registry[env_id].nondeterministic
        raise _nondeterministic(env_id, "its Gymnasium spec says nondeterministic=True" if flagged else
                                "two replays of one seed and one action sequence gave different observations")


def restore_state(traj: Trajectory, t: int, env_id: str, route: str | None = None, render_mode: str | None = None):
    """A live env in the exact state of step ``t`` (before a_t), and its observation, verified.

    ``t`` may equal the length (the final state). The env's time limit counts from the episode's
    start, so a branch from here is truncated at the env's own limit.
    """
    t = check_step(traj, t, allow_final=True)
    check_replayable(env_id)
    traj.require_seed("restoring its exact state")
    spec = get_env_spec(env_id)
    name = route or spec.state_route
    router = ROUTES[name]
    env, obs = router.restore(spec, traj, t, render_mode=render_mode)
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
