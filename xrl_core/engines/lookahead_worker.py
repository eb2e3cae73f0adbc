"""A lean branching process for the ``lookahead`` Q-estimator.

Box2D worlds cannot be copied in Python, but a forked process copies everything. Forking the
main process would copy torch's large address space thousands of times, so the parent starts
this small process once (numpy and gymnasium only, no torch). It walks a recorded trajectory in
one live env and, at every step asked for, forks one child per action; the child takes its
action, sends ``(reward, terminated, truncated, o')`` back over a pipe and exits. The walker then
takes the recorded action and checks that it arrives at the recorded next observation.

Messages on stdin/stdout are length-prefixed pickles (trusted: both ends are this package).
"""

from __future__ import annotations

import os
import sys

if __name__ == "__main__" and sys.path and os.path.abspath(sys.path[0]) == os.path.dirname(os.path.abspath(__file__)):
    # Run as a script, this folder would head sys.path; its modules must not shadow anything.
    del sys.path[0]

import pickle
import struct
from collections import deque

import numpy as np

_HEADER = struct.Struct("<Q")


def write_message(stream, obj) -> None:
    blob = pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL)
    stream.write(_HEADER.pack(len(blob)))
    stream.write(blob)
    stream.flush()


def read_message(stream):
    header = _read_exact(stream.read, _HEADER.size)
    if header is None:
        return None
    (n,) = _HEADER.unpack(header)
    blob = _read_exact(stream.read, n)
    if blob is None:
        raise EOFError("branch worker: message cut short")
    return pickle.loads(blob)


def _read_exact(read, n: int) -> bytes | None:
    chunks, got = [], 0
    while got < n:
        chunk = read(n - got)
        if not chunk:
            return None
        chunks.append(chunk)
        got += len(chunk)
    return b"".join(chunks)


def _fd_read_exact(fd: int, n: int) -> bytes | None:
    return _read_exact(lambda m: os.read(fd, m), n)


class _Brancher:
    """Forks one child per branch and collects the children's reports later.

    Forking is the slow part; not waiting for each child before the next fork lets the children
    step and exit on another core while this process keeps forking.
    """

    def __init__(self, obs_dim: int, max_pending: int = 32) -> None:
        self.record = struct.Struct(f"<d??{obs_dim}f")
        self.max_pending = max_pending
        self.pending: deque = deque()
        self.done: list = []

    def branch(self, env, action, tag) -> None:
        read_fd, write_fd = os.pipe()
        pid = os.fork()
        if pid == 0:  # child: one step, report, leave without running the parent's cleanup
            code = 0
            try:
                os.close(read_fd)
                obs, reward, terminated, truncated, _ = env.step(action)
                os.write(write_fd, self.record.pack(float(reward), bool(terminated), bool(truncated),
                                                    *np.asarray(obs, np.float32).reshape(-1)))
            except BaseException:
                code = 1
            finally:
                os._exit(code)
        os.close(write_fd)
        self.pending.append((tag, pid, read_fd))
        if len(self.pending) > self.max_pending:
            self._collect_one()

    def _collect_one(self) -> None:
        tag, pid, read_fd = self.pending.popleft()
        try:
            data = _fd_read_exact(read_fd, self.record.size)
        finally:
            os.close(read_fd)
            os.waitpid(pid, 0)
        if data is None:
            raise RuntimeError("a branch child died before reporting its step")
        reward, terminated, truncated, *obs = self.record.unpack(data)
        self.done.append((tag, reward, terminated, truncated, np.asarray(obs, np.float32)))

    def collect_all(self) -> list:
        while self.pending:
            self._collect_one()
        return self.done


from xrl_core.engines.lean_env import make_branch_env  # noqa: E402  (the lean env both walkers fork)


def run_request(req: dict) -> dict:
    """Branch every action of ``req['branch_actions']`` at steps ``start..stop-1``.

    ``skip[t]`` is an action index whose branch the caller already knows (-1: none).
    """
    clock = os.times()
    observations = req["observations"]
    actions = req["actions"]
    branch_actions = req["branch_actions"]
    skip = req["skip"]
    same_as = req.get("same_as")  # branch k equals branch same_as[k] (>= 0): stepped once, copied
    if same_as is None:
        same_as = np.full(len(branch_actions), -1, np.int64)
    start, stop = req["start"], req["stop"]
    K, d = len(branch_actions), observations.shape[1]
    n = stop - start
    rewards = np.zeros((n, K))
    next_obs = np.zeros((n, K, d), np.float32)
    terminated = np.zeros((n, K), bool)
    truncated = np.zeros((n, K), bool)
    brancher = _Brancher(d)
    # A fresh env per request, as replay uses: a reset Box2D world keeps its broad-phase history.
    env = make_branch_env(req["env_id"])
    try:
        obs, _ = env.reset(seed=int(req["seed"]))
        for t in range(stop):
            if not np.array_equal(np.asarray(obs, np.float32), observations[t]):
                brancher.collect_all()
                return {"mismatch": t}
            if t >= start:
                for k in range(K):
                    if k != skip[t] and same_as[k] < 0:
                        brancher.branch(env, branch_actions[k], (t - start, k))
            if t + 1 < stop:
                obs, *_ = env.step(actions[t])
        for (i, k), r, term, trunc, o2 in brancher.collect_all():
            rewards[i, k], terminated[i, k], truncated[i, k], next_obs[i, k] = r, term, trunc, o2
        for k, j in enumerate(same_as):
            if j >= 0:
                for a in (rewards, terminated, truncated, next_obs):
                    a[:, k] = a[:, j]
    finally:
        brancher.collect_all()
        env.close()
    now = os.times()
    # CPU seconds of this walker and its children: a figure other load on the machine does not change.
    cpu = (now.user - clock.user) + (now.system - clock.system) + (now.children_user - clock.children_user) + (
        now.children_system - clock.children_system)
    return {"rewards": rewards, "next_obs": next_obs, "terminated": terminated, "truncated": truncated, "cpu_s": cpu}


def main() -> None:
    import gymnasium  # noqa: F401  imported before the first request, so forks find it loaded

    stdin, stdout = sys.stdin.buffer, sys.stdout.buffer
    # Nothing else may write to the protocol stream (a stray print would corrupt it).
    sys.stdout = sys.stderr
    while True:
        req = read_message(stdin)
        if req is None:
            return
        try:
            reply = run_request(req)
        except Exception as exc:  # reported to the parent, which raises it there
            reply = {"error": f"{type(exc).__name__}: {exc}"}
        write_message(stdout, reply)


if __name__ == "__main__":
    # Run by file path (not -m), so the xrl_core.metrics package and its imports stay out of this process.
    main()
