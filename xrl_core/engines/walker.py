"""The tree engine's walker: a lean process (numpy and gymnasium, no torch; ``python -m
xrl_core.engines``) that follows the episode and forks exact env copies (Box2D worlds cannot be copied).

It holds one env per row of the largest *group* of branches (:func:`xrl_core.engines.tree.tree_groups`),
takes env ``i`` to row ``i``'s step along the recording (checking every observation) and forks a copy
per group, at most one per slot (core) at a time. The copy plays its group in :func:`lockstep` with
:class:`CopyOrAsk` as action source, asking the engine's process (``("ask", net, obs, noise)`` on its
slot's pipes) for the rows the numpy copy cannot certify, then writes ``("done", rollouts)`` and exits.
Messages are length-prefixed pickles between parts of this package (nothing from a user's file). A
process whose engine is gone reads end-of-file and exits; the walker kills its copies on the way out.
"""

from __future__ import annotations

import os
import pickle
import select
import signal
import struct
from dataclasses import dataclass

import numpy as np
from gymnasium.wrappers import TimeLimit

from xrl_core.engines.lean_env import make_branch_env
from xrl_core.engines.lockstep import LiveRollout, lockstep
from xrl_core.engines.spec import BranchRollout

_HEADER = struct.Struct("<Q")


def write_message(fd: int, obj) -> None:
    blob = pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL)
    view = memoryview(_HEADER.pack(len(blob)) + blob)
    while view:
        view = view[os.write(fd, view):]


def read_message(fd: int):
    header = _read_exact(fd, _HEADER.size)
    if header is None:
        return None
    blob = _read_exact(fd, _HEADER.unpack(header)[0])
    if blob is None:
        raise EOFError("rollout walker: message cut short")
    return pickle.loads(blob)


def _read_exact(fd: int, n: int) -> bytes | None:
    chunks, got = [], 0
    while got < n:
        chunk = os.read(fd, n - got)
        if not chunk:
            return None
        chunks.append(chunk)
        got += len(chunk)
    return b"".join(chunks)


@dataclass(frozen=True)
class ActionSet:
    """What :func:`lockstep` needs of an env spec, sent to the walker: the action kind, the grid (its
    width is a sampled continuous action's noise size) and each index's env action."""

    is_continuous: bool
    action_grid: np.ndarray | None
    actions: tuple

    def env_action(self, k: int):
        return self.actions[k]


class CopyOrAsk:
    """A tree copy's action source for one acting policy: the numpy copy's action for every row it
    certifies, torch's for the others (``ask(net, obs, noise)``, answered by the engine's process as the
    inline engine computes them); every row is asked where there is no copy (continuous actions)."""

    def __init__(self, net, index: int, ask) -> None:
        self.net, self.index, self.ask = net, index, ask

    def act(self, obs: np.ndarray, deterministic: bool = True, noise: np.ndarray | None = None) -> np.ndarray:
        if self.net is None:
            return np.asarray(self.ask(self.index, obs, noise))
        if deterministic:
            actions, unsure = self.net.tick(obs)
        else:
            actions, certain = self.net.sample(obs, noise)
            unsure = None if certain.all() else np.flatnonzero(~certain)
        if unsure is not None:
            actions[unsure] = self.ask(self.index, obs[unsure], None if noise is None else noise[unsure])
        return actions


def play_group(envs: list, group: list, setup: dict, ask) -> list[tuple[int, BranchRollout]]:
    """Play one group's rows ``(index, spec, net, noise seed or None)`` to their ends in lockstep; env
    ``i`` is at row ``i``'s step. Runs in a forked copy, and in a test's own process."""
    sources = [CopyOrAsk(net, k, ask) for k, net in enumerate(setup["nets"])]
    observations = setup["observations"]

    def start(item) -> LiveRollout:
        i, (index, spec, net, seed) = item
        env, deadline = envs[i], float("inf")
        if type(env) is TimeLimit:  # lockstep plays the time limit: one Python call fewer a step
            env, deadline = env.env, spec.step + env._max_episode_steps - env._elapsed_steps
        return LiveRollout(index, spec, sources[net], env, observations[spec.step], dict(spec.forced),
                           None if seed is None else np.random.default_rng(seed), deadline=deadline)

    played = lockstep(list(enumerate(group)), start, setup["actions"], setup["stochastic"], len(group), pad=False)
    return [(b.index, BranchRollout.of(b.spec, b.acts, b.rews, b.obs_l, terminated, truncated))
            for b, terminated, truncated in played]


def _play_child(envs, group, setup, go_fd: int, done_fd: int) -> None:  # pragma: no cover - a forked copy
    def ask(net, obs, noise):
        write_message(done_fd, ("ask", net, obs, noise))
        answer = read_message(go_fd)
        if answer is None:
            raise EOFError("the engine is gone")
        return answer

    code = 0
    try:
        write_message(done_fd, ("done", play_group(envs, group, setup, ask)))
    except BaseException as exc:  # noqa: BLE001  (reported to the engine, which raises)
        code = 1
        _try_write(done_fd, ("error", f"{type(exc).__name__}: {exc}"))
    finally:
        os._exit(code)


def _try_write(fd: int, obj) -> None:
    try:
        write_message(fd, obj)
    except OSError:
        pass


def walk(setup: dict, envs: list, fork_group, stopped=lambda: False) -> int | None:
    """Take env ``i`` to row ``i``'s step of each group in turn along the recorded episode, checking
    every observation, and call ``fork_group(group)`` there; the step whose observation differs, or
    None. Rows keep their places from group to group (groups are cut from the branches sorted by
    step), so each env steps forward only."""
    observations, prefix = setup["observations"], setup["prefix"]
    at = [0] * len(envs)
    for env in envs:
        obs, _ = env.reset(seed=int(setup["seed"]))
        if not np.array_equal(np.asarray(obs, np.float32), observations[0]):
            return 0
    for group in setup["groups"]:
        for i, (_, spec, *_) in enumerate(group):
            if at[i] > spec.step:  # the engine checks the order first; a backstop
                raise RuntimeError(f"the walker's env {i} is at step {at[i]}, past its next branch's step {spec.step}")
            while at[i] < spec.step:
                obs, *_ = envs[i].step(prefix[at[i]])
                at[i] += 1
                if not np.array_equal(np.asarray(obs, np.float32), observations[at[i]]):
                    return at[i]
        if stopped():
            return None
        fork_group(group)
    return None


def serve(cmd_in: int, cmd_out: int) -> None:  # pragma: no cover - the walker process
    """Read the setup, walk the episode forking a copy per group (at most one per slot at a time),
    report ``finished``, ``mismatch``, ``died`` or ``error`` on ``cmd_out``."""
    setup = read_message(cmd_in)
    if setup is None:
        return
    go, done = setup["go"], setup["done"]
    free, running = list(range(len(go)))[::-1], {}

    def reap() -> None:
        pid, status = os.wait()
        if pid in running:
            slot = running.pop(pid)
            if os.WIFSIGNALED(status):  # its pipes may hold half a message: report, never reuse
                raise ChildProcessError(f"a forked copy was killed by signal {os.WTERMSIG(status)}")
            free.append(slot)

    def fork_group(group) -> None:
        while not free:
            reap()
        slot = free.pop()
        pid = os.fork()
        if pid == 0:
            _play_child(envs, group, setup, go[slot], done[slot])
        running[pid] = slot

    try:
        envs = [make_branch_env(setup["env_id"]) for _ in range(max(len(g) for g in setup["groups"]))]
        bad = walk(setup, envs, fork_group, lambda: bool(select.select([cmd_in], [], [], 0)[0]))
        while running and bad is None:
            reap()
        write_message(cmd_out, ("finished", None) if bad is None else ("mismatch", bad))
    except (KeyboardInterrupt, BrokenPipeError):  # Ctrl-C reaches the process group; the engine reports it
        return
    except ChildProcessError as exc:
        _try_write(cmd_out, ("died", str(exc)))
    except Exception as exc:  # noqa: BLE001  (the env failed in the walker: reported, the engine raises)
        _try_write(cmd_out, ("error", f"{type(exc).__name__}: {exc}"))
    finally:
        for pid in running:
            try:
                os.kill(pid, signal.SIGKILL)
            except OSError:
                pass

