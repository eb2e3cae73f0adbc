"""Exact env states by fork, for envs whose state cannot be copied (Box2D): no prefix replay.

Restoring step t of an episode by replay costs t env steps, so branching every step of a
T-step episode replays O(T^2) steps. Instead a lean *walker* process (numpy and gymnasium, no
torch; started as ``python -m xrl_core.rollout_server``) replays the episode once, checking every
observation against the recorded one, and forks byte-for-byte copies of itself, envs and all.
Two modes:

- **tree** (:class:`TreeServer`): the walker holds one env per branch of the largest *group*
  (branches from nearby steps, :func:`xrl_core.rollouts.tree_groups`), takes each to its branch's
  step and forks one copy per group, at most one copy per slot (core) at a time. The copy plays
  the group's branches to their ends in lockstep with a numpy copy of each acting policy
  (:class:`xrl_core.greedy_net.GreedyNet`; none for continuous actions, whose rows are all
  asked); for the rows that copy cannot certify it writes
  ``("ask", net, obs, uniforms)`` to its slot's pipe and the engine answers with torch's actions,
  while the copy steps the tick's other rows (one question in flight at a time). It plays
  Gymnasium's ``TimeLimit`` itself (the env inside it, truncated at the wrapper's step count). At
  the end it writes ``("done", branches)`` and exits, which frees its slot.
- **server** (:class:`RolloutServer`): one *slot process* per branch. The engine keeps choosing
  every live branch's action in one batched policy call per tick and writes each action into its
  slot's pipe; the slot process steps its env and writes back the reward, the end flags and the
  observation.

After a tree run the engine starts a walker that waits for the next run's setup with its imports
done (:func:`prepare_standby`; one per process, for the environment it was started in), so that
later runs skip the interpreter's start; it makes the last run's envs while it waits (taken first
by the next setup of that env), and exits when this process closes its pipes.

Each slot has a pair of pipes created by the engine for the server's life (``go``: engine to
slot, ``done``: slot to engine); a free slot is reused by the next fork. Commands and replies
between engine and walker are length-prefixed pickles on the walker's stdin/stdout (trusted: both
ends are this package, and nothing from a user's file is unpickled here). A process whose engine
is gone reads end-of-file (or fails to write) and exits, and so does the walker, which kills its
copies on the way out, so nothing outlives the engine.
"""

from __future__ import annotations

import os
import sys

if __name__ == "__main__" and sys.path and os.path.abspath(sys.path[0]) == os.path.dirname(os.path.abspath(__file__)):
    del sys.path[0]  # run as a script, this folder would head sys.path and shadow modules

import atexit
import pickle
import select
import signal
import struct
import subprocess
import threading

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


def _slot_loop(env, go_fd: int, done_fd: int, codec: Codec, budget: int = 0) -> None:  # pragma: no cover - slot process
    """Step ``env`` with the actions the engine writes until the episode ends, or after ``budget``
    steps where that is not 0 (a branch with a stop step): either way it exits right after its last
    reply, so the engine can reuse the slot once it has read it."""
    code, steps = 0, 0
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
            steps += 1
            if code or terminated or truncated or steps == budget:
                break
    finally:
        os._exit(code)


_warm: dict = {}  # env id -> envs a waiting walker built (made, never reset) before its setup came


def _build_warm(env_id: str, n: int) -> None:  # pragma: no cover - the walker process
    """Make ``n`` envs of ``env_id`` ahead of the setup (the entry point's module loads once, about
    17 ms for LunarLander, then 0.4 ms an env). Only an optimisation: an env that fails is made
    again, and fails where it would have, once the setup asks for it."""
    from xrl_core.lean_env import make_branch_env

    try:
        _warm[env_id] = [make_branch_env(env_id) for _ in range(max(0, min(int(n), 1024)))]
    except Exception:  # noqa: BLE001
        _warm.clear()


def _branch_envs(env_id: str, n: int) -> list:  # pragma: no cover - the walker process
    """``n`` envs of ``env_id`` as :func:`xrl_core.lean_env.make_branch_env` makes them: those built
    while the walker waited first (made the same way and never reset, so each is a new env)."""
    from xrl_core.lean_env import make_branch_env

    ready = _warm.pop(env_id, [])
    _warm.clear()
    return ready[:n] + [make_branch_env(env_id) for _ in range(n - len(ready[:n]))]


def serve(cmd_in: int, cmd_out: int) -> None:  # pragma: no cover - the walker process
    """Replay one episode; on ``("fork", [(slot, step), ...])`` fork a slot process per item."""
    import gymnasium  # noqa: F401  (before the setup: a waiting walker has its imports done)

    import xrl_core.envs  # noqa: F401
    import xrl_core.greedy_net  # noqa: F401  (the setup's policies unpickle into it: 3.5 ms at each run's start, else)
    import xrl_core.lean_env  # noqa: F401

    signal.signal(signal.SIGCHLD, signal.SIG_IGN)  # slot processes are reaped by the kernel
    setup = read_message(cmd_in)
    if isinstance(setup, tuple) and setup[0] == "warm":  # a waiting walker: build the last run's envs meanwhile
        _build_warm(setup[1], setup[2])
        setup = read_message(cmd_in)
    if setup is None:
        return
    if setup.get("mode") == "tree":
        signal.signal(signal.SIGCHLD, signal.SIG_DFL)  # the walker waits for its copies to free their slots
        return serve_tree(setup, cmd_in, cmd_out)
    codec = Codec(setup["obs_dim"], setup["act_dim"], setup["discrete"])
    go, done = setup["go"], setup["done"]
    observations = setup["observations"]
    prefix = setup["actions"].tolist() if setup["discrete"] else setup["actions"]
    env = _branch_envs(setup["env_id"], 1)[0]
    obs, _ = env.reset(seed=int(setup["seed"]))
    t = 0
    ok = np.array_equal(np.asarray(obs, np.float32), observations[0])
    write_message(cmd_out, ("ready", None))
    while True:
        msg = read_message(cmd_in)
        if msg is None or msg[0] == "stop":
            return
        for slot, step, *budget in msg[1]:
            while ok and t < step:
                obs, *_ = env.step(prefix[t])
                t += 1
                ok = np.array_equal(np.asarray(obs, np.float32), observations[t])
            if not ok:
                break
            if os.fork() == 0:
                _slot_loop(env, go[slot], done[slot], codec, *budget)
        write_message(cmd_out, ("ok", None) if ok else ("mismatch", t))


# -- the tree engine: forked copies that play their branches themselves ------------------------------
def _play_group(envs, group, setup, nets, ask) -> list:  # pragma: no cover - runs in a forked copy
    """Play one group's branches to their ends in lockstep; env ``i`` is at row ``i``'s step (the walker
    took it there along the recorded episode). ``ask(net, obs, u)`` sends torch the
    rows the numpy copy of a policy is not certain about and returns a function that waits for their
    actions.

    Each tick every row the policy plays gets one batched call per acting policy, then every row
    steps its env, as :func:`xrl_core.rollouts.lockstep` does; the rows are kept in parallel lists
    (this loop is the tree engine's per-step cost). Rows waiting for torch step last in their tick:
    the others' env steps hide the question's round trip (about 0.8 ms, five times torch's answer)."""
    from gymnasium.wrappers import TimeLimit

    observations, env_actions = setup["observations"], setup["env_actions"]
    noise_dim = setup.get("noise_dim")
    n = len(group)
    t = [g[1] for g in group]
    forced = [dict(g[2]) for g in group]
    net_of = [g[3] for g in group]
    rngs = [np.random.default_rng(g[4]) if g[4] is not None else None for g in group]  # the inline engine's draws
    # gymnasium's TimeLimit is played here: each row steps the env inside it and ends where the wrapper
    # would truncate it (its step count is at most ``deadline``), one Python call fewer a step. A row
    # also ends at its branch's stop step (``end_at``: the earlier of the two), neither terminated nor
    # truncated unless the env says so there.
    step_of, deadline, end_at = [], [], []
    for i, env in enumerate(envs[:n]):
        if type(env) is TimeLimit:
            step_of.append(env.env.step)
            deadline.append(t[i] + env._max_episode_steps - env._elapsed_steps)
        else:
            step_of.append(env.step)
            deadline.append(float("inf"))
        stop = group[i][5] if len(group[i]) > 5 else None
        end_at.append(deadline[i] if stop is None else min(deadline[i], stop))
    cur = [observations[s] for s in t]
    acts: list[list] = [[] for _ in range(n)]
    rews: list[list] = [[] for _ in range(n)]
    obs_l: list[list] = [[] for _ in range(n)]
    ends = [(False, False)] * n
    chosen = [0] * n
    pending = sum(map(len, forced))  # forced steps still to come, over every row
    one_net = len(set(net_of)) == 1
    live = list(range(n))
    while live:
        need = live if not pending else [i for i in live if t[i] not in forced[i]]
        by_net = {net_of[need[0]]: need} if one_net and need else {}
        if not one_net:
            for i in need:
                by_net.setdefault(net_of[i], []).append(i)
        waiting = []  # (rows, function that waits for torch's actions for them)
        for net, rows in by_net.items():
            whole = rows is live and len(live) == n  # every row, in order (live stays sorted)
            obs = np.array(cur if whole else [cur[i] for i in rows])
            if nets[net] is None:  # continuous actions: torch's for every row, with the rows' normals when sampled
                u = None if rngs[rows[0]] is None else np.stack([rngs[i].standard_normal(noise_dim) for i in rows])
                actions, unsure = [0] * len(rows), np.arange(len(rows))
            elif rngs[rows[0]] is None:
                u = None
                actions, unsure = nets[net].tick(obs)
            else:  # one uniform a row a tick, drawn as the inline engine draws it
                u = np.array([rngs[i].random() for i in rows])
                actions, certain = nets[net].sample(obs, u)
                actions, unsure = actions.tolist(), None if certain.all() else np.flatnonzero(~certain)
            if unsure is not None:
                if waiting:  # one question in flight: two could fill both pipes and wait on each other
                    asked, answers = waiting[-1]
                    waiting[-1] = (asked, (lambda got=answers(): got))
                waiting.append(([rows[j] for j in unsure.tolist()],
                                ask(net, obs[unsure], None if u is None else u[unsure])))
            if whole:
                chosen = actions
            else:
                for i, a in zip(rows, actions):
                    chosen[i] = a
        still = []
        for i in live if not waiting else _late_last(live, waiting, chosen):
            if pending and t[i] in forced[i]:
                action = env_actions[forced[i].pop(t[i])]
                pending -= 1
            else:
                action = chosen[i]
            obs, reward, terminated, truncated, _ = step_of[i](action)
            acts[i].append(action)
            rews[i].append(float(reward))
            obs_l[i].append(obs)
            cur[i] = obs
            t[i] = ti = t[i] + 1
            if terminated or truncated or ti >= end_at[i]:
                ends[i] = (bool(terminated), bool(truncated) or ti >= deadline[i])
            else:
                still.append(i)
        if waiting:
            still.sort()  # the rows that waited stepped last: live keeps the group's order
        live = still
    dim = observations.shape[1]
    return [(g[0], np.asarray(acts[i]), np.asarray(rews[i], dtype=np.float64),
             np.asarray(obs_l[i], dtype=np.float32).reshape(-1, dim), *ends[i]) for i, g in enumerate(group)]


def _late_last(live: list, waiting: list, chosen: list):  # pragma: no cover - runs in a forked copy
    """The order a tick steps its rows in when some wait for torch: the others first (their env steps
    hide the round trip), then those, each once its answer has come (they are never forced rows:
    the policy plays them this tick)."""
    later = {i for rows, _ in waiting for i in rows}
    yield from (i for i in live if i not in later)
    for rows, answers in waiting:
        for i, action in zip(rows, answers()):
            chosen[i] = action
            yield i


def _readable(fds: list[int], timeout: float) -> list[int]:
    """The fds of ``fds`` ready to read within ``timeout`` s (poll, not select: an engine in a
    long-lived process may hold fds above 1024, which select cannot watch)."""
    import selectors

    with selectors.DefaultSelector() as sel:
        for fd in fds:
            sel.register(fd, selectors.EVENT_READ)
        return [key.fd for key, _ in sel.select(timeout)]


RERUN = "rerun with the inline engine to see why (xrl explain --engine inline; engine='inline' in Python)"


def mismatch_message(what: str, step: int) -> str:
    return (f"replay of {what} gave a different observation than recorded at step {step}; the dataset was"
            " recorded with another env version or its actions were not the ones the env took (see docs: exact"
            " replay)")


def _tree_child(envs, group, setup, nets, go_fd: int, done_fd: int) -> None:  # pragma: no cover - forked copy
    code = 0

    def ask(net, obs, u):
        write_message(done_fd, ("ask", net, obs, u))

        def answers():  # the engine answers a copy's questions in the order they were asked
            answer = read_message(go_fd)
            if answer is None:
                raise EOFError("the engine is gone")
            return answer

        return answers

    try:
        write_message(done_fd, ("done", _play_group(envs, group, setup, nets, ask)))
    except BaseException as exc:  # noqa: BLE001  (reported to the engine, which raises)
        code = 1
        _try_write(done_fd, ("error", f"{type(exc).__name__}: {exc}"))
    finally:
        os._exit(code)


def _try_write(fd: int, obj) -> None:  # pragma: no cover - forked copy
    try:
        write_message(fd, obj)
    except OSError:
        pass


def serve_tree(setup: dict, cmd_in: int, cmd_out: int) -> None:  # pragma: no cover - the walker process
    """Walk the episode with one env per branch of the largest group, each to its branch's step; fork a
    copy once a group's envs are there.

    At most ``len(go)`` copies run at once (one per slot); a slot is free again when its copy has
    exited. Stops early on a replay mismatch (reported) or when the engine says stop or is gone."""
    groups, observations, prefix = setup["groups"], setup["observations"], setup["prefix"]
    go, done, nets = setup["go"], setup["done"], setup["nets"]
    ok = True
    try:
        envs = _branch_envs(setup["env_id"], max(len(g) for g in groups))
        for env in envs:
            obs, _ = env.reset(seed=int(setup["seed"]))
            ok = ok and np.array_equal(np.asarray(obs, np.float32), observations[0])
    except Exception as exc:  # noqa: BLE001  (reported: the engine raises)
        _try_write(cmd_out, ("error", f"{type(exc).__name__}: {exc}"))
        return
    free, running, at = list(range(len(go)))[::-1], {}, [0] * len(envs)

    def reap() -> bool:
        """Wait for one copy to exit and free its slot; False (reported) if a signal killed it, so
        that its slot, whose pipes may hold half a message, is never used again."""
        pid, status = os.wait()
        if pid not in running:
            return True
        slot = running.pop(pid)
        if os.WIFSIGNALED(status):
            write_message(cmd_out, ("died", f"a forked copy was killed by signal {os.WTERMSIG(status)}"))
            return False
        free.append(slot)
        return True

    def stopped() -> bool:  # "stop", or end of file: the engine is done with us
        return bool(select.select([cmd_in], [], [], 0)[0])

    try:
        for group in groups:
            # Env i follows the episode to row i's step. Rows keep their places from group to group
            # (groups are cut from the branches sorted by step), so each env steps forward only.
            for i, (_, step, *_) in enumerate(group):
                env, t = envs[i], at[i]
                if t > step:  # an env cannot step back (TreeServer checks the order first; a backstop)
                    raise RuntimeError(f"the walker's env {i} is at step {t}, past its next branch's step {step}")
                while ok and t < step:
                    obs, *_ = env.step(prefix[t])
                    t += 1
                    ok = np.array_equal(np.asarray(obs, np.float32), observations[t])
                at[i] = t
                if not ok:
                    write_message(cmd_out, ("mismatch", t))
                    return
            while not free:
                if not reap():
                    return
            if stopped():
                return
            slot = free.pop()
            pid = os.fork()
            if pid == 0:
                _tree_child(envs, group, setup, nets, go[slot], done[slot])
            running[pid] = slot
        while running:
            if not reap():
                return
        write_message(cmd_out, ("finished", None))
    except (KeyboardInterrupt, BrokenPipeError):  # Ctrl-C reaches the whole process group; the engine reports it
        return
    except Exception as exc:  # noqa: BLE001  (the env failed in the walker: reported, the engine raises)
        _try_write(cmd_out, ("error", f"{type(exc).__name__}: {exc}"))
    finally:
        for pid in running:
            try:
                os.kill(pid, signal.SIGKILL)
            except OSError:
                pass


class _Walker:
    """A started walker subprocess and this process's ends of its pipes: ``slots`` pairs of slot pipes
    (``go``: engine to copy, ``done``: copy to engine; ``theirs_*``: the fd numbers the walker sees),
    a command pipe and a reply pipe."""

    def __init__(self, proc, go, done, theirs_go, theirs_done, cmd_w, reply_r) -> None:
        self.proc, self.go, self.done, self.theirs_go, self.theirs_done = proc, go, done, theirs_go, theirs_done
        self.cmd_w, self.reply_r = cmd_w, reply_r

    @classmethod
    def spawn(cls, slots: int) -> "_Walker":
        pipes = [(os.pipe(), os.pipe()) for _ in range(slots)]
        go = [g[1] for g, _ in pipes]  # engine writes
        done = [d[0] for _, d in pipes]  # engine reads
        theirs_go, theirs_done = [g[0] for g, _ in pipes], [d[1] for _, d in pipes]
        cmd_r, cmd_w = os.pipe()
        reply_r, reply_w = os.pipe()
        try:
            proc = subprocess.Popen(
                [sys.executable, "-m", "xrl_core.rollout_server", str(cmd_r), str(reply_w)],
                pass_fds=[cmd_r, reply_w, *theirs_go, *theirs_done], env={**os.environ, "PYTHONUNBUFFERED": "1"},
                close_fds=True)
        except BaseException:
            _close_fds([*go, *done, cmd_w, reply_r])
            raise
        finally:
            _close_fds([cmd_r, reply_w, *theirs_go, *theirs_done])
        return cls(proc, go, done, theirs_go, theirs_done, cmd_w, reply_r)

    def close_unused(self, slots: int) -> None:
        _close_fds(self.go[slots:] + self.done[slots:])

    def discard(self) -> None:
        """Stop a walker that waits for its setup: close every pipe and kill it (it holds nothing yet,
        and may still be importing: waiting for that kept a one-run command 0.2-0.5 s from exiting)."""
        _close_fds([*self.go, *self.done, self.cmd_w, self.reply_r])
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait()


def _close_fds(fds) -> None:
    for fd in fds:
        try:
            os.close(fd)
        except OSError:
            pass


# A started walker waiting for its setup, so that the next run skips the interpreter's start and
# the imports (about 0.12 s of a 3 s run). One per process, for the environment it was started in
# (the executable, the working folder, every environment variable: what a new walker would see);
# it exits when this process closes its pipes, at exit or when this process dies.
_standby: tuple | None = None  # (owner pid, key, _Walker)
_standby_lock = threading.Lock()
STANDBY_ENV = "XRL_WALKER_STANDBY"  # "0": never keep a walker waiting; "1": keep one in the CLI too
_leave_waiting = True


def leave_walkers_waiting(on: bool) -> bool:
    """Whether runs in this process leave a walker waiting (default yes); returns the old setting.

    The command line turns it off for its command: a one-run command would only pay for starting a
    walker no run takes (0.1-0.3 s, measured on ``xrl explain``)."""
    global _leave_waiting
    old, _leave_waiting = _leave_waiting, bool(on)
    return old


def _walker_key() -> tuple:
    return (sys.executable, os.getcwd(), tuple(sorted(os.environ.items())))


def _fits(held: tuple, slots: int) -> bool:
    """Whether the waiting walker ``held`` (one of this process's) can take a run here: started in
    this environment, with at least ``slots`` slots, and still alive."""
    _, key, walker = held
    return key == _walker_key() and len(walker.go) >= slots and walker.proc.poll() is None


def prepare_standby(slots: int, warm: tuple[str, int] | None = None) -> None:
    """Start a walker that waits for the next run's setup (one at most; see ``_standby``). ``warm``:
    ``(env id, count)``, envs it makes while it waits (the next run's, if it is like the last). Only
    an optimisation: a walker that cannot be started is no error."""
    global _standby
    setting = os.environ.get(STANDBY_ENV, "")
    if setting == "0" or (not _leave_waiting and setting != "1"):
        return
    with _standby_lock:
        held = _standby
        if held is not None and held[0] == os.getpid() and _fits(held, slots):
            return
        _standby = None
    if held is not None and held[0] == os.getpid():
        held[2].discard()  # started in another environment, with fewer slots, or gone
    try:  # outside the lock: a thread that forks meanwhile must not leave its child a lock held
        walker = _Walker.spawn(max(1, slots))
    except Exception:  # noqa: BLE001  (no pipes or processes to spare: the next run starts its own)
        return
    if warm is not None:
        try:
            write_message(walker.cmd_w, ("warm", str(warm[0]), int(warm[1])))
        except OSError:  # gone already: the next run replaces it
            pass
    with _standby_lock:
        if _standby is None:
            _standby = (os.getpid(), _walker_key(), walker)
            return
    walker.discard()  # another thread left one meanwhile


def _take_standby(slots: int) -> "_Walker | None":
    """The waiting walker, if it was started by this process, in this environment, with enough slots."""
    global _standby
    with _standby_lock:
        held, _standby = _standby, None
    if held is None or held[0] != os.getpid():
        return None  # none, or a forked child's copy of its parent's (forgotten at fork, see below)
    if not _fits(held, slots):
        held[2].discard()
        return None
    return held[2]


def standby_waiting(slots: int = 1) -> bool:
    """Whether a walker started by this process, in this environment, with at least ``slots`` slots,
    waits for a run (one with fewer would be replaced, not taken)."""
    held = _standby
    return held is not None and held[0] == os.getpid() and _fits(held, slots)


def drop_standby() -> None:
    """Stop the waiting walker, if any (at exit; tests that count walkers)."""
    global _standby
    with _standby_lock:
        held, _standby = _standby, None
    if held is not None and held[0] == os.getpid():
        held[2].discard()


def _forget_standby_in_child() -> None:
    global _standby, _standby_lock
    _standby_lock = threading.Lock()  # another thread of the parent may have held it at the fork
    if _standby is not None:  # the parent's: close this child's copies of its pipes, leave it to the parent
        _close_fds([*_standby[2].go, *_standby[2].done, _standby[2].cmd_w, _standby[2].reply_r])
        _standby = None


atexit.register(drop_standby)
if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_forget_standby_in_child)


class _WalkerClient:
    """This process's side of a walker subprocess: ``slots`` pairs of slot pipes (``go``: engine to
    copy, ``done``: copy to engine), a command pipe and a reply pipe; started by :meth:`_start`,
    stopped by :meth:`close` (also when the start itself fails)."""

    def _start(self, slots: int, setup) -> None:
        """Take the waiting walker (:func:`prepare_standby`) or start one, and send it ``setup(go_ends,
        done_ends)``, the fds as the walker sees them."""
        slots = max(1, slots)
        walker = _take_standby(slots)
        if walker is not None:
            try:
                self._adopt(walker, slots, setup)
                return
            except OSError:  # it is gone (killed while it waited; _adopt has closed it): start one
                pass
        self._adopt(_Walker.spawn(slots), slots, setup)

    def _adopt(self, walker: "_Walker", slots: int, setup) -> None:
        self.proc, self.cmd_w, self.reply_r = walker.proc, walker.cmd_w, walker.reply_r
        self.go, self.done = walker.go[:slots], walker.done[:slots]
        walker.close_unused(slots)
        try:
            write_message(self.cmd_w, setup(walker.theirs_go[:slots], walker.theirs_done[:slots]))
        except BaseException:
            self.close()
            raise

    def close(self) -> None:
        """Tell the walker to stop, close every pipe (its copies read end-of-file and exit), wait for it.
        Once only: a second call must not write to or close fd numbers another file may hold by then."""
        if getattr(self, "_closed", False):
            return
        self._closed = True
        try:
            write_message(self.cmd_w, ("stop", None))
        except OSError:
            pass
        _close_fds([*self.go, *self.done, self.cmd_w, self.reply_r])
        if self.proc is None:
            return
        try:
            self.proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()


def _check_step_order(groups: list) -> None:
    """Refuse groups that are not consecutive runs of the branches sorted by step: the walker's envs
    only step forward, so such groups would play branches from the wrong state."""
    steps = [g[1] for group in groups for g in group]
    if steps != sorted(steps):
        raise RuntimeError(f"the tree engine's groups are out of step order (an internal error); {RERUN}")


class TreeServer(_WalkerClient):
    """The engine's side of the tree engine: start the walker, answer the copies' questions, collect.

    ``groups``: lists of ``(index, step, forced, net, noise seed or None, stop step or None)``, consecutive runs of the
    branches sorted by step (each group's last step at most the next group's first: the walker's
    envs only step forward); ``nets``: the :class:`xrl_core.greedy_net.GreedyNet` of each acting
    policy; ``answer(net, obs, u)``: torch's actions for rows a copy is not certain about (``u``: their
    uniforms when sampled, else None)."""

    def __init__(self, env_id: str, traj, groups: list, nets: list, env_actions: list, slots: int,
                 noise_dim: int | None = None) -> None:
        _check_step_order(groups)
        self.groups = groups
        self.what = f"episode {traj.episode_id} of {env_id}"
        prefix = np.asarray(traj.actions)
        self._start(slots, lambda go, done: {
            "mode": "tree", "env_id": env_id, "seed": int(traj.seed),
            "prefix": list(prefix) if prefix.ndim > 1 else prefix.tolist(), "observations": traj.observations,
            "env_actions": env_actions, "groups": groups, "nets": nets, "noise_dim": noise_dim, "go": go, "done": done})

    def run(self, answer, progress=None) -> list[tuple]:
        """Every branch's ``(index, actions, rewards, observations, terminated, truncated)``."""
        import selectors

        total = sum(len(g) for g in self.groups)
        out: list[tuple] = []
        finished = False
        watch = {fd: slot for slot, fd in enumerate(self.done)}
        sel = selectors.DefaultSelector()  # not select(): a long-lived process may hold fds above 1024
        for fd in [*watch, self.reply_r]:
            sel.register(fd, selectors.EVENT_READ)
        try:
            while not (finished and len(out) == total):
                ready = [key.fd for key, _ in sel.select(ANSWER_TIMEOUT_S)]
                if not ready:
                    raise RuntimeError(f"the tree engine's walker stopped answering; {RERUN}")
                before = len(out)
                asks: list = []
                for fd in ready:
                    finished = self._handle(fd, read_message(fd), watch, sel, out, asks, finished)
                if asks:
                    self._answer(asks, answer)
                if progress and len(out) > before:
                    progress(len(out), total)
                if finished and len(out) < total and not watch:
                    raise RuntimeError(f"the tree engine lost {total - len(out)} branches; {RERUN}")
        finally:
            sel.close()
        return out

    def _answer(self, asks: list, answer) -> None:
        """Answer the questions ``(slot, net, obs, u)`` that arrived together: one call per policy for
        all their rows (a row's actions do not depend on the other rows of a padded batch)."""
        by_net: dict = {}
        for ask in asks:
            by_net.setdefault(ask[1], []).append(ask)
        for net, group in by_net.items():
            obs = np.concatenate([a[2] for a in group])
            u = None if group[0][3] is None else np.concatenate([a[3] for a in group])
            actions, start = answer(net, obs, u), 0
            for slot, _, rows, _ in group:
                write_message(self.go[slot], actions[start:start + len(rows)])
                start += len(rows)

    def _handle(self, fd: int, msg, watch: dict, sel, out: list, asks: list, finished: bool) -> bool:
        """One message from the walker or a copy (a question is kept in ``asks``); returns whether the
        walker has finished."""
        from xrl_core.errors import ReplayMismatchError

        if fd == self.reply_r:
            if msg is None:
                raise RuntimeError(f"the tree engine's walker died; {RERUN}")
            if msg[0] == "mismatch":
                raise ReplayMismatchError(mismatch_message(self.what, int(msg[1])))
            if msg[0] == "died":
                raise RuntimeError(f"{msg[1]} while it played branches; {RERUN}")
            if msg[0] == "error":
                raise RuntimeError(f"the env raised an error while the tree engine's walker followed the episode: {msg[1]}")
            sel.unregister(fd)
            return True
        if msg is None:
            del watch[fd]  # the walker and every copy have exited
            sel.unregister(fd)
            return finished
        kind = msg[0]
        if kind == "ask":
            asks.append((watch[fd], msg[1], msg[2], msg[3]))
        elif kind == "done":
            out.extend(msg[1])
        else:
            raise RuntimeError(f"the env raised an error while a branch was played: {msg[1]}")
        return finished


class RolloutServer(_WalkerClient):
    """The engine's side of one walker: fork slots at steps, step them, read what they wrote."""

    def __init__(self, env_id: str, traj, capacity: int, discrete: bool, act_dim: int) -> None:
        obs_dim = int(traj.observations.shape[1])
        self.codec = Codec(obs_dim, act_dim, discrete)
        self.capacity = capacity
        self.live: set[int] = set()
        self.budget: dict[int, int] = {}  # slot -> steps its process still plays (branches with a stop step)
        self._start(capacity, lambda go, done: {
            "env_id": env_id, "seed": int(traj.seed), "actions": np.asarray(traj.actions),
            "observations": traj.observations, "discrete": discrete, "obs_dim": obs_dim, "act_dim": act_dim,
            "go": go, "done": done})
        try:
            self._expect("ready")
        except BaseException:
            self.close()
            raise

    def _expect(self, kind: str):
        msg = read_message(self.reply_r) if _readable([self.reply_r], ANSWER_TIMEOUT_S) else None
        if msg is None:
            raise RuntimeError(f"the rollout walker stopped answering; {RERUN}")
        if msg[0] not in (kind, "mismatch"):
            raise RuntimeError(f"the rollout walker answered {msg[0]!r}")
        return msg

    def fork(self, requests: list[tuple]) -> int | None:
        """Fork a slot per (slot, step) or (slot, step, budget: the steps it plays at most, 0 for no
        limit); returns the step whose replay did not match, else None."""
        write_message(self.cmd_w, ("fork", requests))
        kind, payload = self._expect("ok")
        if kind == "mismatch":
            return int(payload)
        self.live.update(slot for slot, *_ in requests)
        self.budget.update((slot, rest[0]) for slot, _, *rest in requests if rest and rest[0])
        return None

    def step(self, actions: dict[int, object]) -> dict[int, tuple]:
        """Step every slot in ``actions`` at once; returns slot -> (obs, reward, terminated, truncated)."""
        for slot, action in actions.items():
            _write_all(self.go[slot], self.codec.pack_action(action))
        out = {}
        size = self.codec.result.size
        waiting = {self.done[slot]: slot for slot in actions}
        while waiting:  # one select over every slot still stepping: fewer system calls than one per slot
            ready = _readable(list(waiting), ANSWER_TIMEOUT_S)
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
                if slot in self.budget:
                    self.budget[slot] -= 1
                if terminated or truncated or self.budget.get(slot) == 0:  # its process has exited
                    self.live.discard(slot)
                    self.budget.pop(slot, None)
        return out

    def close(self) -> None:
        for slot in list(self.live):
            try:
                _write_all(self.go[slot], self.codec.stop())
            except OSError:
                pass
        self.live.clear()
        super().close()


if __name__ == "__main__":  # pragma: no cover
    code = 0
    try:
        serve(int(sys.argv[1]), int(sys.argv[2]))
    except KeyboardInterrupt:  # Ctrl-C reaches the whole process group; the engine's process reports it
        pass
    except BaseException:
        code = 1
        raise
    finally:
        # At once: the engine waits for this exit, and tearing down the interpreter (every env, every
        # module) took 30-60 ms of a 2.5 s run. Nothing is left to flush: replies are written whole.
        sys.stderr.flush()
        if not code:
            os._exit(0)
