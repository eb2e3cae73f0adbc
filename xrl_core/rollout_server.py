"""Exact env states by fork, for envs whose state cannot be copied (Box2D): no prefix replay.

Restoring step t of an episode by replay costs t env steps, so branching every step of a
T-step episode replays O(T^2) steps. Instead a lean *walker* process (numpy and gymnasium, no
torch; started as ``python -m xrl_core.rollout_server``) replays the episode once, checking every
observation against the recorded one, and at each branch step forks one *slot process* per
branch: a byte-for-byte copy of the env at that step. The engine (:mod:`xrl_core.rollouts`) keeps
choosing every live branch's action in one batched policy call per tick and writes each action
into its slot's pipe; the slot process steps its env and writes back the reward, the end flags
and the observation. The slot processes run on all cores at once, so this route needs no worker
shards.

Each slot has a pair of pipes created by the engine for the server's life (``go``: engine to
slot, ``done``: slot to engine); a slot whose branch ended is reused by the next fork. Commands
and replies between engine and walker are length-prefixed pickles on the walker's stdin/stdout
(trusted: both ends are this package). A slot process whose engine is gone reads end-of-file and
exits, and so does the walker, so nothing outlives the engine.
"""

from __future__ import annotations

import os
import sys

if __name__ == "__main__" and sys.path and os.path.abspath(sys.path[0]) == os.path.dirname(os.path.abspath(__file__)):
    del sys.path[0]  # run as a script, this folder would head sys.path and shadow modules

import pickle
import select
import signal
import struct
import subprocess

import numpy as np

_HEADER = struct.Struct("<Q")
STOP = 0xFF
ANSWER_TIMEOUT_S = 120.0


def write_message(fd: int, obj) -> None:
    blob = pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL)
    _write_all(fd, _HEADER.pack(len(blob)) + blob)


def read_message(fd: int):
    header = _read_exact(fd, _HEADER.size)
    if header is None:
        return None
    blob = _read_exact(fd, _HEADER.unpack(header)[0])
    if blob is None:
        raise EOFError("rollout walker: message cut short")
    return pickle.loads(blob)


def _write_all(fd: int, data: bytes) -> None:
    view = memoryview(data)
    while view:
        view = view[os.write(fd, view):]


def _read_exact(fd: int, n: int) -> bytes | None:
    chunks, got = [], 0
    while got < n:
        chunk = os.read(fd, n - got)
        if not chunk:
            return None
        chunks.append(chunk)
        got += len(chunk)
    return b"".join(chunks)


class Codec:
    """Fixed-size messages: an action to a slot; (reward, terminated, truncated, error, obs) back."""

    def __init__(self, obs_dim: int, act_dim: int, discrete: bool) -> None:
        self.discrete = discrete
        self.obs_dim = obs_dim
        self.action = struct.Struct("<Bq" if discrete else f"<B{act_dim}f")
        self.result = struct.Struct(f"<d???{obs_dim}f")

    def pack_action(self, action) -> bytes:
        if self.discrete:
            return self.action.pack(1, int(action))
        return self.action.pack(1, *np.asarray(action, dtype=np.float32).reshape(-1))

    def unpack_action(self, data: bytes):
        code, *values = self.action.unpack(data)
        if code == STOP:
            return None
        return int(values[0]) if self.discrete else np.asarray(values, dtype=np.float32)

    def stop(self) -> bytes:
        return bytes([STOP]) + bytes(self.action.size - 1)


def _slot_loop(env, go_fd: int, done_fd: int, codec: Codec) -> None:  # pragma: no cover - slot process
    code = 0
    try:
        while True:
            data = _read_exact(go_fd, codec.action.size)
            if data is None:
                break  # the engine is gone
            action = codec.unpack_action(data)
            if action is None:
                break
            try:
                obs, reward, terminated, truncated, _ = env.step(action)
                out = codec.result.pack(float(reward), bool(terminated), bool(truncated), False,
                                        *np.asarray(obs, dtype=np.float32).reshape(-1))
            except BaseException:
                out = codec.result.pack(0.0, False, False, True, *([0.0] * codec.obs_dim))
                code = 1
            _write_all(done_fd, out)
            if code or terminated or truncated:
                break
    finally:
        os._exit(code)


def serve(cmd_in: int, cmd_out: int) -> None:  # pragma: no cover - the walker process
    """Replay one episode; on ``("fork", [(slot, step), ...])`` fork a slot process per item."""
    from xrl_core.lean_env import make_branch_env

    signal.signal(signal.SIGCHLD, signal.SIG_IGN)  # slot processes are reaped by the kernel
    setup = read_message(cmd_in)
    if setup is None:
        return
    codec = Codec(setup["obs_dim"], setup["act_dim"], setup["discrete"])
    go, done = setup["go"], setup["done"]
    observations = setup["observations"]
    prefix = setup["actions"].tolist() if setup["discrete"] else setup["actions"]
    env = make_branch_env(setup["env_id"])
    obs, _ = env.reset(seed=int(setup["seed"]))
    t = 0
    ok = np.array_equal(np.asarray(obs, np.float32), observations[0])
    write_message(cmd_out, ("ready", None))
    while True:
        msg = read_message(cmd_in)
        if msg is None or msg[0] == "stop":
            return
        for slot, step in msg[1]:
            while ok and t < step:
                obs, *_ = env.step(prefix[t])
                t += 1
                ok = np.array_equal(np.asarray(obs, np.float32), observations[t])
            if not ok:
                break
            if os.fork() == 0:
                _slot_loop(env, go[slot], done[slot], codec)
        write_message(cmd_out, ("ok", None) if ok else ("mismatch", t))


class RolloutServer:
    """The engine's side of one walker: fork slots at steps, step them, read what they wrote."""

    def __init__(self, env_id: str, traj, capacity: int, discrete: bool, act_dim: int) -> None:
        obs_dim = int(traj.observations.shape[1])
        self.codec = Codec(obs_dim, act_dim, discrete)
        self.capacity = capacity
        pipes = [(os.pipe(), os.pipe()) for _ in range(capacity)]
        self.go = [g[1] for g, _ in pipes]  # engine writes
        self.done = [d[0] for _, d in pipes]  # engine reads
        theirs = [g[0] for g, _ in pipes] + [d[1] for _, d in pipes]
        cmd_r, self.cmd_w = os.pipe()
        self.reply_r, reply_w = os.pipe()
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "xrl_core.rollout_server", str(cmd_r), str(reply_w)],
            pass_fds=[cmd_r, reply_w, *theirs], env=env, close_fds=True)
        for fd in [cmd_r, reply_w, *theirs]:
            os.close(fd)
        self.live: set[int] = set()
        write_message(self.cmd_w, {"env_id": env_id, "seed": int(traj.seed), "actions": np.asarray(traj.actions),
                                   "observations": traj.observations, "discrete": discrete, "obs_dim": obs_dim,
                                   "act_dim": act_dim, "go": [g[0] for g, _ in pipes], "done": [d[1] for _, d in pipes]})
        self._expect("ready")

    def _expect(self, kind: str):
        ready, _, _ = select.select([self.reply_r], [], [], ANSWER_TIMEOUT_S)
        msg = read_message(self.reply_r) if ready else None
        if msg is None:
            raise RuntimeError("the rollout walker stopped answering; rerun with engine='inline' to see why")
        if msg[0] not in (kind, "mismatch"):
            raise RuntimeError(f"the rollout walker answered {msg[0]!r}")
        return msg

    def fork(self, requests: list[tuple[int, int]]) -> int | None:
        """Fork a slot per (slot, step); returns the step whose replay did not match, else None."""
        write_message(self.cmd_w, ("fork", requests))
        kind, payload = self._expect("ok")
        if kind == "mismatch":
            return int(payload)
        self.live.update(slot for slot, _ in requests)
        return None

    def step(self, actions: dict[int, object]) -> dict[int, tuple]:
        """Step every slot in ``actions`` at once; returns slot -> (obs, reward, terminated, truncated)."""
        for slot, action in actions.items():
            _write_all(self.go[slot], self.codec.pack_action(action))
        out = {}
        size = self.codec.result.size
        waiting = {self.done[slot]: slot for slot in actions}
        while waiting:  # one select over every slot still stepping: fewer system calls than one per slot
            ready, _, _ = select.select(list(waiting), [], [], ANSWER_TIMEOUT_S)
            if not ready:
                self.live.difference_update(waiting.values())
                raise RuntimeError(f"rollout slots {sorted(waiting.values())[:5]} stopped answering")
            for fd in ready:
                slot = waiting.pop(fd)
                data = _read_exact(fd, size)
                if data is None:
                    self.live.discard(slot)
                    raise RuntimeError(f"rollout slot {slot} stopped answering")
                reward, terminated, truncated, error, *obs = self.codec.result.unpack(data)
                if error:
                    self.live.discard(slot)
                    raise RuntimeError(f"the env raised an error while stepping the branch in slot {slot}")
                out[slot] = (np.asarray(obs, dtype=np.float32), float(reward), bool(terminated), bool(truncated))
                if terminated or truncated:
                    self.live.discard(slot)
        return out

    def close(self) -> None:
        for slot in list(self.live):
            try:
                _write_all(self.go[slot], self.codec.stop())
            except OSError:
                pass
        self.live.clear()
        try:
            write_message(self.cmd_w, ("stop", None))
        except OSError:
            pass
        try:
            self.proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        for fd in [*self.go, *self.done, self.cmd_w, self.reply_r]:
            try:
                os.close(fd)
            except OSError:
                pass


if __name__ == "__main__":  # pragma: no cover
    serve(int(sys.argv[1]), int(sys.argv[2]))
