"""The lockstep rollout engine: branches of a recorded episode, forced actions, then a policy.

A :class:`BranchSpec` restores the exact state at ``step`` of a trajectory (through
:mod:`xrl_core.replay`, checked against the recorded observation), then plays to the end of the
episode (termination, or the env's time limit counted from the episode's start): at each
absolute step listed in ``forced`` it takes that action (or grid) index, elsewhere the policy's
action. Counterfactuals force one action (held for some steps); fidelity tests force windows of
random actions or scattered steps.

Speed: all live branches advance in lockstep with one batched policy call per tick and per acting
policy. Two engines, with bit-identical results:

- ``inline``: each branch restores its state through the env's exact-state route (replay, or a
  direct state route such as Acrobot's), in this process; the branches are split over forked
  worker processes (which share the loaded agent without reloading it).
- ``server``: for envs restored by replay (Box2D worlds cannot be copied), a lean walker replays
  the episode once and forks a copy of the env at each branch step (:mod:`xrl_core.rollout_server`),
  so the O(T^2) prefix replay of branching every step becomes O(T); the slot processes step on all
  cores while this process chooses the actions.

``auto`` takes the server where replay would cost more than starting it. Results do not depend on
the engine, the batch or the worker count: batches are padded to a fixed size and sampled
branches draw their noise from their own generator.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from xrl_core.progress import ProgressFn
from xrl_core.replay import check_replayable, restore_state
from xrl_core.trajectory import Trajectory

BATCH = 256
SERVER_SLOTS = 128  # branches live at once in the server engine (one process each)
# ``auto`` picks the server only when there is at least this much prefix replay to save. Measured on
# a busy machine (load 6 on 2 cores) the server was 3-6x slower than the inline engine: a tick waits
# for every slot process to be scheduled. Until it is measured on a quiet one it is opt-in.
SERVER_MIN_REPLAY_STEPS: int | None = None
ENGINES = ("auto", "inline", "server")


@dataclass(frozen=True)
class BranchSpec:
    """Restore step ``step``; force ``forced`` ((absolute step, action index) pairs, sorted); then the policy."""

    step: int
    forced: tuple[tuple[int, int], ...] = ()
    sample: int = 0  # index of the stochastic sample (its noise seed); 0 when deterministic

    def __post_init__(self) -> None:
        steps = [s for s, _ in self.forced]
        if steps != sorted(set(steps)) or (steps and steps[0] < self.step):
            raise ValueError(f"forced steps {steps} must be distinct, sorted and at or after step {self.step}")

    @classmethod
    def hold(cls, step: int, action_index: int, hold: int = 1, sample: int = 0) -> BranchSpec:
        """Force ``action_index`` for ``hold`` steps from ``step`` (a counterfactual branch)."""
        return cls(step, tuple((step + i, int(action_index)) for i in range(hold)), sample)

    @property
    def first_forced(self) -> int:
        return self.forced[0][1] if self.forced else -1


@dataclass
class BranchRollout:
    """What a branch did from its ``spec.step`` on."""

    spec: BranchSpec
    actions: np.ndarray = field(repr=False)  # env actions from spec.step on
    rewards: np.ndarray = field(repr=False)
    observations: np.ndarray = field(repr=False)  # o_{step+1} .. o_end
    terminated: bool
    truncated: bool

    @property
    def length(self) -> int:
        return int(len(self.actions))


class _StepPolicies:
    """The default: one policy for every branch."""

    def __init__(self, agent) -> None:
        self.agent = agent

    def for_step(self, t: int):
        return self.agent


def _noise_seed(seed: int, spec: BranchSpec) -> list[int]:
    # One generator per branch, so a sampled branch does not depend on batching or worker count.
    return [int(seed), spec.step, spec.first_forced, spec.sample]


@dataclass
class _Live:
    index: int
    spec: BranchSpec
    policy: object
    env: object
    obs: np.ndarray
    forced: dict
    rng: np.random.Generator | None
    acts: list = field(default_factory=list)
    rews: list = field(default_factory=list)
    obs_l: list = field(default_factory=list)
    next_action: object = None

    @property
    def t(self) -> int:
        return self.spec.step + len(self.acts)


def _pad_rows(x: np.ndarray, rows: int) -> np.ndarray:
    """Pad a batch to a fixed number of rows.

    A matrix product's rounding can depend on the batch size, which would make a branch depend on
    how many other branches are live; with a fixed size every tick runs the same kernel.
    """
    if len(x) >= rows:
        return x
    pad = np.zeros((rows - len(x),) + x.shape[1:], dtype=x.dtype)
    return np.concatenate([x, pad])


def _choose_actions(rows: list[_Live], spec_env, stochastic: bool, batch: int) -> None:
    """One batched call per acting policy for the rows that the policy plays this tick."""
    groups: dict[int, list[_Live]] = {}
    for b in rows:
        groups.setdefault(id(b.policy), []).append(b)
    for group in groups.values():
        for start in range(0, len(group), batch):
            chunk = group[start:start + batch]
            obs_batch = _pad_rows(np.stack([b.obs for b in chunk]), batch)
            noise = None
            if stochastic:
                if spec_env.is_continuous:
                    dim = spec_env.action_grid.shape[1]
                    noise = np.stack([b.rng.standard_normal(dim) for b in chunk])
                else:
                    noise = np.array([b.rng.random() for b in chunk])
                noise = _pad_rows(noise, batch)
            chosen = chunk[0].policy.act(obs_batch, deterministic=not stochastic, noise=noise)[: len(chunk)]
            if not spec_env.is_continuous:
                chosen = chosen.tolist()  # plain ints: the env's action check is cheaper for them
            for b, a in zip(chunk, chosen):
                b.next_action = a


def _run(agent, traj: Trajectory, items: Sequence[tuple[int, BranchSpec]], policies, stochastic: bool, seed: int,
         progress: ProgressFn | None = None, batch: int = BATCH) -> list[tuple[int, BranchRollout]]:
    """Run ``(index, spec)`` items in lockstep, at most ``batch`` live at once."""
    spec_env = agent.spec
    policies = policies or _StepPolicies(agent)
    out: list[tuple[int, BranchRollout]] = []
    pending = list(items)[::-1]
    live: list[_Live] = []
    done = 0
    while pending or live:
        while pending and len(live) < batch:
            index, spec = pending.pop()
            env, obs = restore_state(traj, spec.step, spec_env.id)
            live.append(_Live(index, spec, policies.for_step(spec.step), env, obs, dict(spec.forced),
                              np.random.default_rng(_noise_seed(seed, spec)) if stochastic else None))
        policy_rows = [b for b in live if b.t not in b.forced]
        if policy_rows:
            _choose_actions(policy_rows, spec_env, stochastic, batch)
        still = []
        for b in live:
            k = b.forced.get(b.t)
            action = spec_env.env_action(k) if k is not None else b.next_action
            obs, reward, terminated, truncated, _ = b.env.step(action)
            b.acts.append(action)
            b.rews.append(float(reward))
            b.obs_l.append(obs)
            b.obs = obs
            if terminated or truncated:
                b.env.close()
                out.append((b.index, BranchRollout(b.spec, np.asarray(b.acts), np.asarray(b.rews, dtype=np.float64),
                                                   np.asarray(b.obs_l, dtype=np.float32), bool(terminated),
                                                   bool(truncated))))
                done += 1
                if progress:
                    progress(done, len(items))
            else:
                still.append(b)
        live = still
    return out


def _run_server(agent, traj: Trajectory, items: Sequence[tuple[int, BranchSpec]], policies, stochastic: bool,
                seed: int, progress: ProgressFn | None = None) -> list[tuple[int, BranchRollout]]:
    """The ``server`` engine: states copied by fork from one walker, actions chosen here in lockstep."""
    from xrl_core.errors import ReplayMismatchError
    from xrl_core.rollout_server import RolloutServer

    spec_env = agent.spec
    policies = policies or _StepPolicies(agent)
    act_dim = spec_env.action_grid.shape[1] if spec_env.is_continuous else 1
    pending = sorted(items, key=lambda it: (it[1].step, it[0]))[::-1]  # the walker only moves forward
    capacity = min(SERVER_SLOTS, len(items))
    free = list(range(capacity))[::-1]
    live: dict[int, _Live] = {}
    out: list[tuple[int, BranchRollout]] = []
    server = RolloutServer(spec_env.id, traj, capacity, not spec_env.is_continuous, act_dim)
    try:
        while pending or live:
            requests = []
            while pending and free:
                index, spec = pending.pop()
                slot = free.pop()
                live[slot] = _Live(index, spec, policies.for_step(spec.step), None, traj.observations[spec.step],
                                   dict(spec.forced),
                                   np.random.default_rng(_noise_seed(seed, spec)) if stochastic else None)
                requests.append((slot, spec.step))
            if requests and (bad := server.fork(requests)) is not None:
                raise ReplayMismatchError(
                    f"replay of episode {traj.episode_id} of {spec_env.id} gave a different observation than recorded"
                    f" at step {bad}; the dataset was recorded with another env version or its actions were not the"
                    " ones the env took (see docs: exact replay)")
            policy_rows = [b for b in live.values() if b.t not in b.forced]
            if policy_rows:
                _choose_actions(policy_rows, spec_env, stochastic, BATCH)
            actions = {}
            for slot, b in live.items():
                k = b.forced.get(b.t)
                actions[slot] = spec_env.env_action(k) if k is not None else b.next_action
            for slot, (obs, reward, terminated, truncated) in server.step(actions).items():
                b = live[slot]
                b.acts.append(actions[slot])
                b.rews.append(reward)
                b.obs_l.append(obs)
                b.obs = obs
                if terminated or truncated:
                    out.append((b.index, BranchRollout(b.spec, np.asarray(b.acts), np.asarray(b.rews, dtype=np.float64),
                                                       np.asarray(b.obs_l, dtype=np.float32), terminated, truncated)))
                    del live[slot]
                    free.append(slot)
                    if progress:
                        progress(len(out), len(items))
    finally:
        server.close()
    return out


def _worker(agent, traj, items, policies, stochastic, seed, conn) -> None:  # pragma: no cover - child process
    try:
        import torch

        torch.set_num_threads(1)
        out = _run(agent, traj, items, policies, stochastic, seed, progress=lambda d, n: conn.send(("progress", d)))
        conn.send(("done", out))
    except BaseException as exc:  # the parent re-raises it
        conn.send(("error", exc))
    finally:
        conn.close()
        os._exit(0)


def _run_parallel(agent, traj, items, policies, stochastic, seed, workers: int, progress) -> list:
    import multiprocessing as mp
    from multiprocessing.connection import wait

    # Interleave by position so each worker gets short and long prefixes alike.
    shards = [items[i::workers] for i in range(workers)]
    ctx = mp.get_context("fork")
    procs, conns = [], []
    for shard in shards:
        parent, child = ctx.Pipe(duplex=False)
        p = ctx.Process(target=_worker, args=(agent, traj, shard, policies, stochastic, seed, child), daemon=True)
        p.start()
        child.close()
        procs.append(p)
        conns.append(parent)
    done_per = [0] * workers
    results: list = []
    open_conns = dict(enumerate(conns))
    error = None
    while open_conns:
        for conn in wait(list(open_conns.values())):
            i = next(k for k, c in open_conns.items() if c is conn)
            try:
                kind, payload = conn.recv()
            except EOFError:
                error = error or RuntimeError("a rollout worker died; rerun with workers=1 to see why")
                del open_conns[i]
                continue
            if kind == "progress":
                done_per[i] = payload
                if progress:
                    progress(sum(done_per), len(items))
            elif kind == "done":
                results.extend(payload)
                del open_conns[i]
            else:
                error = payload
                del open_conns[i]
    for p in procs:
        p.join(timeout=5)
    if error is not None:
        raise error
    return results


def default_workers() -> int:
    return max(1, min(2, os.cpu_count() or 1))


def choose_engine(agent, specs: Sequence[BranchSpec], engine: str = "auto") -> str:
    """``inline`` or ``server`` for these branches (see the module's docstring)."""
    from xrl_core.errors import InvalidParameterError

    if engine not in ENGINES:
        raise InvalidParameterError(f"unknown rollout engine {engine!r}; choose one of {', '.join(ENGINES)}")
    forkable = agent.spec.state_route == "replay" and hasattr(os, "fork")
    if engine == "server":
        return "server" if forkable else "inline"
    if engine == "inline" or not forkable:
        return "inline"
    if SERVER_MIN_REPLAY_STEPS is None:
        return "inline"
    return "server" if sum(s.step for s in specs) >= SERVER_MIN_REPLAY_STEPS else "inline"


def run_branches(agent, traj: Trajectory, specs: Sequence[BranchSpec], policies=None, stochastic: bool = False,
                 seed: int = 0, workers: int | None = None, progress: ProgressFn | None = None,
                 engine: str = "auto") -> list[BranchRollout]:
    """Play every branch of ``specs`` from ``traj``; results in the order of ``specs``.

    ``policies.for_step(t)`` is the policy that plays a branch starting at step t (default:
    ``agent`` for all). ``stochastic`` samples the policy with each branch's own seeded noise.
    ``engine``: ``auto``, ``inline`` or ``server`` (same results; see the module's docstring).
    """
    items = list(enumerate(specs))
    if not items:
        return []
    check_replayable(agent.spec.id)  # before any engine starts: a nondeterministic env is refused by name
    traj.require_seed("branching (counterfactuals, perturbations)")
    workers = default_workers() if workers is None else max(1, int(workers))
    if choose_engine(agent, specs, engine) == "server":
        raw = _run_server(agent, traj, items, policies, stochastic, seed, progress)
    elif workers > 1 and len(items) >= 4 * workers and hasattr(os, "fork"):
        raw = _run_parallel(agent, traj, items, policies, stochastic, seed, min(workers, len(items)), progress)
    else:
        import torch

        # Small batches run faster on one thread than spread over busy cores.
        threads = torch.get_num_threads()
        torch.set_num_threads(1)
        try:
            raw = _run(agent, traj, items, policies, stochastic, seed, progress)
        finally:
            torch.set_num_threads(threads)
    raw.sort(key=lambda r: r[0])
    return [r for _, r in raw]
