"""Branching for the ``lookahead`` Q-estimator: every action from the exact state of every step.

Two routes: ``restore`` (each branch restored through :mod:`xrl_core.envs.replay`, in this process) and
``fork`` (a pool of lean walker processes, :mod:`xrl_core.engines.lookahead_worker`, that replay the
episode once and fork one child per action). The pool is started on first use and stopped at exit.
"""

from __future__ import annotations

import atexit
import os
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np

from xrl_core.data.trajectory import Trajectory
from xrl_core.engines.executors import default_workers
from xrl_core.engines.lookahead_worker import read_message, write_message
from xrl_core.envs.replay import restore_state
from xrl_core.envs.spec import EnvSpec
from xrl_core.foundations.errors import ReplayMismatchError, XRLError


def branch_env_actions(spec: EnvSpec) -> list:
    return [spec.env_action(k) for k in range(spec.n_actions)]


def same_as_earlier(spec: EnvSpec) -> np.ndarray:
    """For each branch action k, the first earlier action j with the same effect on the env
    (``EnvSpec.same_effect``; the continuous lander's grid: a main throttle of -1 or 0 both leave the
    engine off), else -1. Such a branch is the same step as j's, so it is stepped once and copied:
    6 forks a step instead of 9 on LunarLanderContinuous, with the same results bit for bit."""
    actions = branch_env_actions(spec)
    out = np.full(len(actions), -1, np.int64)
    if spec.action_effect is None:  # distinct actions act differently
        return out
    for k in range(len(actions)):
        for j in range(k):
            if out[j] < 0 and spec.same_effect(actions[j], actions[k]):
                out[k] = j
                break
    return out


def copy_same_branches(same_as: np.ndarray, *arrays: np.ndarray) -> None:
    """Fill the branches :func:`same_as_earlier` left out from the ones they equal (axis 1)."""
    for k, j in enumerate(same_as):
        if j >= 0:
            for a in arrays:
                a[:, k] = a[:, j]


def restore_branches(spec: EnvSpec, traj: Trajectory, skip: np.ndarray, progress=None, start: int = 0,
                     stop: int | None = None):
    """The branches of steps ``start`` .. ``stop`` - 1 (default: all), each state restored by :mod:`xrl_core.envs.replay`."""
    stop = traj.length if stop is None else stop
    T, K, d = stop - start, spec.n_actions, traj.observations.shape[1]
    rewards = np.zeros((T, K))
    next_obs = np.zeros((T, K, d), np.float32)
    terminated = np.zeros((T, K), bool)
    actions = branch_env_actions(spec)
    same_as = same_as_earlier(spec)
    for i, t in enumerate(range(start, stop)):
        for k in range(K):
            if k == skip[t] or same_as[k] >= 0:
                continue
            env, _ = restore_state(traj, t, spec.id)
            try:
                o2, r, term, _trunc, _ = env.step(actions[k])
            finally:
                env.close()
            rewards[i, k], next_obs[i, k], terminated[i, k] = r, o2, term
        if progress is not None:
            progress(i + 1, T)
    copy_same_branches(same_as, rewards, next_obs, terminated)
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
            [sys.executable, str(Path(__file__).resolve().parents[1] / "engines" / "lookahead_worker.py")],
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


def fork_branches(spec: EnvSpec, traj: Trajectory, skip: np.ndarray, workers: int = 0, start: int = 0,
                  stop: int | None = None):
    """Steps ``start`` .. ``stop`` - 1 (default: all) split over ``workers`` walkers (0: the default count);
    (rewards, next observations, terminated, CPU seconds of the walkers)."""
    stop = traj.length if stop is None else stop
    n = workers or default_workers()
    n = max(1, min(n, stop - start))
    bounds = np.linspace(start, stop, n + 1).astype(int)
    base = {
        "env_id": spec.id,
        "seed": traj.require_seed("a lookahead Q-estimator"),
        "observations": np.asarray(traj.observations, np.float32),
        "actions": [spec.env_action(a) if not spec.is_continuous else np.asarray(a, np.float32) for a in traj.actions],
        "branch_actions": branch_env_actions(spec),
        "skip": skip,
        "same_as": same_as_earlier(spec),
    }
    # One request at a time: two callers sharing the workers' pipes would mix their replies.
    with _REQUEST_LOCK:
        pool = _workers(n)
        try:
            for w, a, b in zip(pool, bounds[:-1], bounds[1:]):
                write_message(w.proc.stdin, {**base, "start": int(a), "stop": int(b)})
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
    rewards = np.concatenate([p["rewards"] for p in parts])
    next_obs = np.concatenate([p["next_obs"] for p in parts])
    terminated = np.concatenate([p["terminated"] for p in parts])
    # CPU seconds the branching processes spent: a figure other load on the machine does not change.
    return rewards, next_obs, terminated, float(sum(p.get("cpu_s", 0.0) for p in parts))


def branch_range_task(shared, task, report):
    """An executor task: the branches of one step range, by ``route`` (``fork``: this process's own walker)."""
    spec, traj, skip, route = shared
    start, stop = task
    if route == "fork":
        return fork_branches(spec, traj, skip, 1, start, stop)[:3]
    return restore_branches(spec, traj, skip, lambda d, _n: report(d), start, stop)
