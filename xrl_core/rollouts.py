"""The lockstep rollout engine: branches of a recorded episode, forced actions, then a policy.

A :class:`BranchSpec` restores the exact state at ``step`` of a trajectory (through
:mod:`xrl_core.replay`, checked against the recorded observation), then plays to the end of the
episode (termination, or the env's time limit counted from the episode's start), or to its
``stop`` step where it has one (a horizon, e.g. the ``rollout`` Q-estimator's): at each
absolute step listed in ``forced`` it takes that action (or grid) index, elsewhere the policy's
action. Counterfactuals force one action (held for some steps); fidelity tests force windows of
random actions or scattered steps.

Speed: all live branches advance in lockstep with one batched policy call per tick and per acting
policy. Three engines, with bit-identical results:

- ``inline``: each branch restores its state through the env's exact-state route (replay, or a
  direct state route such as Acrobot's); the branches are cut into chunks run by an executor
  (:mod:`xrl_core.executors`: local worker processes, or Ray tasks).
- ``tree``: for envs restored by replay (Box2D worlds cannot be copied), a lean walker follows the
  episode with one env per branch of a group, takes each to its branch's step and forks a copy of
  itself (:mod:`xrl_core.rollout_server`); the copy plays its group's
  branches in lockstep with a numpy copy of the policy whose actions (and sampled draws, from each
  branch's own generator) are certified equal to torch's (:mod:`xrl_core.greedy_net`), and asks
  this process for the rows it cannot certify: for continuous actions, every row, every tick. The
  O(T^2) prefix replay of branching every step becomes O(T), and no process waits on another per
  tick.
- ``server``: the same walker forks a copy per branch, and this process chooses every action in
  one batched call per tick, writing it to the copy's pipe (any policy, sampled or continuous; it
  lost to the inline engine wherever it was measured, so it is opt-in).

``auto`` takes the tree engine where it applies and pays for its walker (``TREE_MIN_*`` below:
any size once a walker waits in this process, :func:`xrl_core.rollout_server.prepare_standby`;
for continuous actions, ``TREE_ASK_*``: long replays, or dense branch points), else the inline one. Results do not depend on the engine, the batch or the worker count: batches
are padded to a fixed size, sampled branches draw their noise from their own generator, and a row
the tree engine's copy cannot certify is answered by the padded batch the inline engine computes.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from xrl_core.progress import ProgressFn
from xrl_core.replay import check_replayable, check_step, restore_state
from xrl_core.trajectory import Trajectory

BATCH = 256
SERVER_SLOTS = 128  # branches live at once in the server engine (one process each)
ENGINES = ("auto", "inline", "server", "tree")


@dataclass(frozen=True)
class BranchSpec:
    """Restore step ``step``; force ``forced`` ((absolute step, action index) pairs, sorted); then the policy.

    A forced action is an action (or grid) index, or, for continuous actions, a raw env action as a tuple
    of floats (:meth:`hold_raw`: the recorded action of a null branch, played bit for bit, not its grid point).

    ``stop``: the absolute step at which the branch stops (it plays steps ``step .. stop - 1``, ending
    neither terminated nor truncated unless the env ended it there); None: to the episode's end. A
    stopped branch is the first ``stop - step`` steps of the same branch played on (same noise seed)."""

    step: int
    forced: tuple[tuple[int, int], ...] = ()
    sample: int = 0  # index of the stochastic sample (its noise seed); 0 when deterministic
    stop: int | None = None

    def __post_init__(self) -> None:
        steps = [s for s, _ in self.forced]
        if steps != sorted(set(steps)) or (steps and steps[0] < self.step):
            raise ValueError(f"forced steps {steps} must be distinct, sorted and at or after step {self.step}")
        if self.stop is not None and (self.stop <= self.step or (steps and steps[-1] >= self.stop)):
            raise ValueError(f"stop {self.stop} must come after step {self.step} and every forced step {steps}")

    @classmethod
    def hold(cls, step: int, action_index: int, hold: int = 1, sample: int = 0, stop: int | None = None) -> BranchSpec:
        """Force ``action_index`` for ``hold`` steps from ``step`` (a counterfactual branch)."""
        return cls(step, tuple((step + i, int(action_index)) for i in range(hold)), sample, stop)

    @classmethod
    def hold_raw(cls, step: int, action, hold: int = 1, sample: int = 0, stop: int | None = None) -> BranchSpec:
        """Force the raw continuous env action ``action`` for ``hold`` steps from ``step``."""
        raw = tuple(float(x) for x in np.asarray(action, dtype=np.float32).ravel())
        return cls(step, tuple((step + i, raw) for i in range(hold)), sample, stop)

    @property
    def stop_at(self) -> float:
        """``stop``, or infinity for a branch played to the episode's end."""
        return float("inf") if self.stop is None else self.stop

    @property
    def first_forced(self) -> int:
        """The first forced index (its noise seed's part), :data:`RAW_FORCED` for a raw action, -1 for none."""
        if not self.forced:
            return -1
        k = self.forced[0][1]
        return RAW_FORCED if isinstance(k, tuple) else k


RAW_FORCED = 2 ** 31  # BranchSpec.first_forced of a raw forced action (noise seeds are non-negative)


def forced_env_action(spec_env, k):
    """The env action of a forced entry: an index's action, or a raw action (a tuple) as float32."""
    return np.asarray(k, dtype=np.float32) if isinstance(k, tuple) else spec_env.env_action(k)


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

    @property
    def stopped(self) -> bool:
        """Cut at ``spec.stop`` with the episode still going (neither terminated nor truncated)."""
        return not (self.terminated or self.truncated)


class _StepPolicies:
    """The default: one policy for every branch."""

    def __init__(self, agent) -> None:
        self.agent = agent

    def for_step(self, t: int):
        return self.agent


def _noise_seed(seed: int, spec: BranchSpec) -> list[int]:
    # One generator per branch, so a sampled branch does not depend on batching or worker count.
    return [int(seed), spec.step, spec.first_forced, spec.sample]


@dataclass(eq=False)
class LiveRollout:
    """One rollout while it plays: its env, the policy that acts in it, what it has done so far.

    ``forced`` maps the absolute steps still to come where an action index is forced; ``t`` is the
    absolute step the rollout is at (``spec.step`` plus the steps it took)."""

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
    t: int = field(init=False)
    stop: float = field(init=False)  # the step it stops at (``spec.stop``), else infinity

    def __post_init__(self) -> None:
        self.t = self.spec.step + len(self.acts)
        self.stop = self.spec.stop_at

    def record(self, action, reward: float, obs) -> None:
        """One step taken: what it did, and the step it is at now."""
        self.acts.append(action)
        self.rews.append(reward)
        self.obs_l.append(obs)
        self.obs = obs
        self.t += 1


def _pad_rows(x: np.ndarray, rows: int) -> np.ndarray:
    """Pad a batch to a fixed number of rows.

    A matrix product's rounding can depend on the batch size, which would make a branch depend on
    how many other branches are live; with a fixed size every tick runs the same kernel.
    """
    if len(x) >= rows:
        return x
    pad = np.zeros((rows - len(x),) + x.shape[1:], dtype=x.dtype)
    return np.concatenate([x, pad])


def _choose_actions(rows: list[LiveRollout], spec_env, stochastic: bool, batch: int, pad: bool = True) -> None:
    """One batched call per acting policy for the rows that the policy plays this tick (padded to
    ``batch`` rows unless ``pad`` is False)."""
    first = rows[0].policy
    if all(b.policy is first for b in rows):
        groups = [rows]
    else:
        by_policy: dict[int, list[LiveRollout]] = {}
        for b in rows:
            by_policy.setdefault(id(b.policy), []).append(b)
        groups = list(by_policy.values())
    for group in groups:
        for start in range(0, len(group), batch):
            chunk = group[start:start + batch]
            noise = None
            if stochastic:
                if spec_env.is_continuous:
                    dim = spec_env.action_grid.shape[1]
                    noise = np.stack([b.rng.standard_normal(dim) for b in chunk])
                else:
                    noise = np.array([b.rng.random() for b in chunk])
            chosen = act_rows(chunk[0].policy, np.stack([b.obs for b in chunk]), noise,
                              batch if pad else len(chunk), spec_env.is_continuous)
            for b, a in zip(chunk, chosen):
                b.next_action = a


def act_rows(policy, obs: np.ndarray, noise: np.ndarray | None, rows: int, continuous: bool) -> list:
    """``policy``'s env action for each row of ``obs`` (at most ``rows``), computed in a batch padded
    to ``rows`` rows, greedy or with the rows' own ``noise``: plain ints for discrete actions (the
    env's action check is cheaper for them), float rows for continuous ones. The one way the
    engines compute actions: the tree engine answers its copies' questions with it too."""
    padded = None if noise is None else _pad_rows(np.asarray(noise), rows)
    acts = policy.act(_pad_rows(obs, rows), deterministic=noise is None, noise=padded)[: len(obs)]
    return list(acts) if continuous else acts.tolist()


def lockstep(items: Sequence, start, spec_env, stochastic: bool, batch: int, progress: ProgressFn | None = None,
             pad: bool = True) -> list[tuple[LiveRollout, bool, bool]]:
    """The one stepping loop of xrl: play every item to its end, at most ``batch`` live at once.

    ``start(item)`` gives the item's :class:`LiveRollout` row (an env in its first state, the policy that
    plays it, its forced actions and noise generator). Each tick, the rows the policy plays get one
    batched call per acting policy (:func:`_choose_actions`), then every row steps its env. Returns
    ``(row, terminated, truncated)`` per item, in the order they ended. Used by the counterfactual and
    fidelity branches (:func:`run_branches`, padded batches: a branch does not depend on the others
    live) and by collection (``xrl_core.collect.run_episodes``, ``pad=False``: the recorded datasets,
    the bundled ones among them, were played with unpadded batches, and stay reproducible).
    """
    out: list[tuple[LiveRollout, bool, bool]] = []
    pending = list(items)[::-1]
    live: list[LiveRollout] = []
    done = 0
    try:
        while pending or live:
            while pending and len(live) < batch:
                live.append(start(pending.pop()))
            policy_rows = [b for b in live if not b.forced or b.t not in b.forced]
            if policy_rows:
                _choose_actions(policy_rows, spec_env, stochastic, batch, pad)
            still = []
            for b in live:
                k = b.forced.pop(b.t, None) if b.forced else None
                action = b.next_action if k is None else forced_env_action(spec_env, k)
                obs, reward, terminated, truncated, _ = b.env.step(action)
                b.record(action, float(reward), obs)
                if terminated or truncated or b.t >= b.stop:
                    b.env.close()
                    out.append((b, bool(terminated), bool(truncated)))
                    done += 1
                    if progress:
                        progress(done, len(items))
                else:
                    still.append(b)
            live = still
    finally:
        for b in live:  # an error mid-run: close what is still open
            b.env.close()
    return out


def _run(agent, traj: Trajectory, items: Sequence[tuple[int, BranchSpec]], policies, stochastic: bool, seed: int,
         progress: ProgressFn | None = None, batch: int = BATCH) -> list[tuple[int, BranchRollout]]:
    """Run ``(index, spec)`` branch items of ``traj`` in lockstep, at most ``batch`` live at once."""
    spec_env = agent.spec
    policies = policies or _StepPolicies(agent)

    def start(item) -> LiveRollout:
        index, spec = item
        env, obs = restore_state(traj, spec.step, spec_env.id)
        return LiveRollout(index, spec, policies.for_step(spec.step), env, obs, dict(spec.forced),
                     np.random.default_rng(_noise_seed(seed, spec)) if stochastic else None)

    return [(b.index, BranchRollout(b.spec, np.asarray(b.acts), np.asarray(b.rews, dtype=np.float64),
                                    np.asarray(b.obs_l, dtype=np.float32), terminated, truncated))
            for b, terminated, truncated in lockstep(items, start, spec_env, stochastic, batch, progress)]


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
    live: dict[int, LiveRollout] = {}
    out: list[tuple[int, BranchRollout]] = []
    server = RolloutServer(spec_env.id, traj, capacity, not spec_env.is_continuous, act_dim)
    try:
        while pending or live:
            requests = []
            while pending and free:
                index, spec = pending.pop()
                slot = free.pop()
                live[slot] = LiveRollout(index, spec, policies.for_step(spec.step), None, traj.observations[spec.step],
                                   dict(spec.forced),
                                   np.random.default_rng(_noise_seed(seed, spec)) if stochastic else None)
                requests.append((slot, spec.step, 0 if spec.stop is None else spec.stop - spec.step))
            if requests and (bad := server.fork(requests)) is not None:
                raise ReplayMismatchError(
                    f"replay of episode {traj.episode_id} of {spec_env.id} gave a different observation than recorded"
                    f" at step {bad}; the dataset was recorded with another env version or its actions were not the"
                    " ones the env took (see docs: exact replay)")
            policy_rows = [b for b in live.values() if not b.forced or b.t not in b.forced]
            if policy_rows:
                _choose_actions(policy_rows, spec_env, stochastic, BATCH)
            actions = {}
            for slot, b in live.items():
                k = b.forced.pop(b.t, None) if b.forced else None
                actions[slot] = b.next_action if k is None else forced_env_action(spec_env, k)
            for slot, (obs, reward, terminated, truncated) in server.step(actions).items():
                b = live[slot]
                b.record(actions[slot], reward, obs)
                if terminated or truncated or b.t >= b.stop:
                    out.append((b.index, BranchRollout(b.spec, np.asarray(b.acts), np.asarray(b.rews, dtype=np.float64),
                                                       np.asarray(b.obs_l, dtype=np.float32), terminated, truncated)))
                    del live[slot]
                    free.append(slot)
                    if progress:
                        progress(len(out), len(items))
    finally:
        server.close()
    return out


# The tree engine's groups: about this many branches per forked copy, from steps at most this far
# apart (the walker takes each env to its branch's step). A copy's policy call costs about
# the same for 10 rows as for 20, so larger groups spread it thinner. Interleaved runs on the
# benchmark pick (best of 4): 12/8 took 2.64 s, 24/8 2.49 s, 24/12 2.38 s, 32/16 2.32 s, 18/6 2.57 s;
# on a 400-step episode 24/12 and 12/8 took 6.1 s against 6.1 s; on a 1000-step one every 5th step,
# 1.73 s against 1.78 s.
TREE_GROUP = 24
TREE_SPAN = 12
# For continuous actions every row of a tick is a question to this process (one padded torch batch a
# group a tick), so groups are larger: on the continuous lander's pick, every step branched (2,192
# branches), groups of 24/12 took 15.5 s, 96/12 10.5 s and 192/24 10.0 s (inline: 12.9 s).
TREE_ASK_GROUP = 192
TREE_ASK_SPAN = 24
# ``auto`` and the tree engine, measured on LunarLander-v3 (docs/COUNTERFACTUALS.md, *Measured*).
# A job alone (``xrl explain``, the dashboard) takes it wherever a walker is waiting: then it was
# faster on every size timed, from 2 branches (0.06 s against 0.12 s inline) to 1,200 (6.8 s
# against 8.0 s). Without one, starting the walker costs about 0.12 s, which at least this many
# prefix-replay steps pay for (4,158 tied: 0.65 s against 0.68 s). Several jobs at once
# (fidelity: one walker a job, in the workers) also need a mean branch step of at least
# TREE_MIN_MEAN_STEP: on 60 fidelity episodes, taking the tree engine for every job above 2,000
# replay steps took 16 s against 14 s inline.
# Continuous actions (every action asked, above) need a mean branch step of TREE_ASK_MIN_MEAN_STEP
# (every 25th step of a 1000-step episode, mean 488: 2.00 s against 3.60 s inline), or, for a job
# alone, TREE_ASK_WIDE_MEAN_STEP with groups of TREE_ASK_WIDE_ROWS rows on average: a question a
# group a tick costs the same for 8 rows as for 100, so sparse branch points lose (every 16th step
# of a 601-step episode, mean 296 and 16 rows a group: 3.51 s against 2.93 s) and dense ones win
# from a mean step of about 100 (every 2nd, 4th and 8th step of a 291-step episode, mean 144 and
# 32-104 rows: 0.71-0.80 of the inline time; a 149-step episode, mean 74: 1.13-1.31). Best of two
# interleaved runs each, with a walker waiting, 2026-12-14 10:20 UTC (docs/COUNTERFACTUALS.md).
TREE_ASK_MIN_MEAN_STEP = 300
TREE_ASK_WIDE_MEAN_STEP = 100
TREE_ASK_WIDE_ROWS = 32
TREE_MIN_REPLAY_COLD = 4000
TREE_MIN_REPLAY_STEPS = 6000
TREE_MIN_MEAN_STEP = 100


def tree_groups(items: Sequence[tuple[int, BranchSpec]], group: int = TREE_GROUP,
                span: int = TREE_SPAN) -> list[list[tuple[int, BranchSpec]]]:
    """Cut ``(index, spec)`` items, by step, into the tree engine's groups (each played by one forked copy).

    Consecutive runs of the items sorted by step: row ``i`` of a group is never at an earlier step than
    row ``i`` of the group before, which lets the walker's env ``i`` only step forward."""
    groups: list[list] = []
    for item in sorted(items, key=lambda it: (it[1].step, it[0])):
        g = groups[-1] if groups else None
        if g is None or len(g) >= group or item[1].step - g[0][1].step > span:
            groups.append([item])
        else:
            g.append(item)
    return groups


def tree_shape(spec_env) -> tuple[int, int]:
    """The tree engine's ``(group, span)`` for an env: larger groups where every action is asked."""
    return (TREE_ASK_GROUP, TREE_ASK_SPAN) if spec_env.is_continuous else (TREE_GROUP, TREE_SPAN)


def tree_replay_steps(items: Sequence[tuple[int, BranchSpec]], shape: tuple[int, int] = (TREE_GROUP, TREE_SPAN)) -> int:
    """The env steps the tree engine spends following the episode: the walker's, whose env ``i`` goes to
    the step of row ``i`` of each group in turn (rows keep their places: each env steps forward only)."""
    reach: dict[int, int] = {}
    for g in tree_groups(items, *shape):
        for i, (_, spec) in enumerate(g):
            reach[i] = spec.step
    return sum(reach.values())


def tree_nets(agent, specs: Sequence[BranchSpec], policies=None, stochastic: bool = False):
    """The numpy copies (:mod:`xrl_core.greedy_net`) of the policies that would play ``specs``, by
    policy, or None where the tree engine cannot play them (an unsupported network). Greedy or
    sampled alike: a copy samples as the agent does (``GreedyNet.sample``). For continuous actions
    every copy is None: no float action can be certified, so the forked copies ask this process for
    every row's action each tick (one question a tick for all of a group's rows)."""
    from xrl_core.greedy_net import greedy_net

    policies = policies or _StepPolicies(agent)
    nets: dict[int, tuple] = {}
    for spec in specs:
        p = policies.for_step(spec.step)
        if id(p) not in nets:
            net = None if agent.spec.is_continuous else greedy_net(p)
            if net is None and not agent.spec.is_continuous:
                return None  # a discrete network the copy cannot vouch for
            nets[id(p)] = (p, net)
    return nets


def _run_tree(agent, traj: Trajectory, items: Sequence[tuple[int, BranchSpec]], policies, stochastic: bool,
              seed: int, progress: ProgressFn | None = None, slots: int = 1,
              standby: bool = True) -> list[tuple[int, BranchRollout]]:
    """The ``tree`` engine: forked copies of a walker play their groups with the numpy policy (module doc)."""
    from xrl_core.rollout_server import TreeServer, prepare_standby

    spec_env = agent.spec
    policies = policies or _StepPolicies(agent)
    nets = tree_nets(agent, [spec for _, spec in items], policies, stochastic)
    if nets is None:  # choose_engine checked (torch's precision is checked again here): else the inline route
        return _run(agent, traj, items, policies, stochastic, seed, progress)
    order = list(nets)
    acting = [nets[k][0] for k in order]
    net_index = {k: i for i, k in enumerate(order)}
    specs = dict(items)
    # The copies take forced actions from a table: the action set, then each raw forced action (by index).
    env_actions = [spec_env.env_action(k) for k in range(spec_env.n_actions)]
    raw_index: dict[tuple, int] = {}

    def table(forced):
        if not any(isinstance(k, tuple) for _, k in forced):
            return forced
        out = []
        for s, k in forced:
            if isinstance(k, tuple):
                if k not in raw_index:
                    raw_index[k] = len(env_actions)
                    env_actions.append(forced_env_action(spec_env, k))
                k = raw_index[k]
            out.append((s, k))
        return tuple(out)

    groups = [[(index, spec.step, table(spec.forced), net_index[id(policies.for_step(spec.step))],
                _noise_seed(seed, spec) if stochastic else None, spec.stop) for index, spec in g]
              for g in tree_groups(items, *tree_shape(spec_env))]

    def answer(net: int, obs: np.ndarray, u: np.ndarray | None) -> list:
        # As the inline engine computes them, in padded batches of BATCH rows (a row's actions do not
        # depend on the other rows of a padded batch), with the rows' own noise when sampled.
        return [a for start in range(0, len(obs), BATCH)
                for a in act_rows(acting[net], obs[start:start + BATCH], None if u is None else u[start:start + BATCH],
                                  BATCH, spec_env.is_continuous)]

    noise_dim = int(spec_env.action_grid.shape[1]) if stochastic and spec_env.is_continuous else None
    server = TreeServer(spec_env.id, traj, groups, [nets[k][1] for k in order], env_actions, slots, noise_dim)
    try:
        played = server.run(answer, progress)
    finally:
        server.close()
    if standby:  # the next run here takes a walker that has started already
        prepare_standby(slots, warm=(spec_env.id, max(len(g) for g in groups)))
    return [(index, BranchRollout(specs[index], actions, rewards, observations, terminated, truncated))
            for index, actions, rewards, observations, terminated, truncated in played]


def default_workers() -> int:
    """The one worker-count default (:func:`xrl_core.executors.default_workers`)."""
    from xrl_core.executors import default_workers as workers

    return workers()


def choose_engine(agent, specs: Sequence[BranchSpec], engine: str = "auto", policies=None,
                  stochastic: bool = False, remote: bool = False, alone: bool = True, slots: int = 1) -> str:
    """``inline``, ``server`` or ``tree`` for these branches (see the module's docstring).

    A requested engine that cannot play them gives ``inline``: the server needs a replayed env and
    fork, the tree engine also a greedy policy it can copy (:func:`tree_nets`) and this machine
    (``remote``: a cluster's tasks take the inline engine). ``auto`` takes the tree engine where it
    pays (``TREE_MIN_*`` above); ``alone``: these are the only branches of the run, played with
    ``slots`` copies at a time."""
    from xrl_core.errors import InvalidParameterError

    if engine not in ENGINES:
        raise InvalidParameterError(f"unknown rollout engine {engine!r}; choose one of {', '.join(ENGINES)}")
    forkable = agent.spec.state_route == "replay" and hasattr(os, "fork")
    if engine == "inline" or not forkable or not specs:
        return "inline"
    if engine == "server":
        return "server"
    if remote:
        return "inline"
    if engine == "auto":
        from xrl_core.rollout_server import standby_waiting

        replay = sum(s.step for s in specs)
        if agent.spec.is_continuous:  # every action asked: it pays where the replay is long, or groups wide
            if replay < TREE_MIN_REPLAY_STEPS:
                return "inline"
            if replay < TREE_ASK_MIN_MEAN_STEP * len(specs):
                groups = len(tree_groups(list(enumerate(specs)), TREE_ASK_GROUP, TREE_ASK_SPAN))
                if not (alone and replay >= TREE_ASK_WIDE_MEAN_STEP * len(specs)
                        and len(specs) >= TREE_ASK_WIDE_ROWS * groups):
                    return "inline"
        elif alone:
            if replay < TREE_MIN_REPLAY_COLD and not standby_waiting(slots):
                return "inline"
        elif replay < TREE_MIN_REPLAY_STEPS or replay < TREE_MIN_MEAN_STEP * len(specs):
            return "inline"
    return "tree" if tree_nets(agent, specs, policies, stochastic) is not None else "inline"


@dataclass
class BranchJob:
    """The branches of one trajectory, and who plays them (``policies``; None: the agent)."""

    traj: Trajectory
    specs: Sequence[BranchSpec]
    policies: object = None
    engine: str = "auto"


def _branch_task(shared, task, report) -> list[tuple[int, list[tuple[int, BranchRollout]]]]:
    """An executor task: segments ``(job index, engine, items)``, each played in lockstep; per segment its job and results."""
    agent, jobs, stochastic, seed, tree_slots, caller = shared
    out, before = [], 0
    for j, engine, items in task:
        job = jobs[j]
        progress = lambda d, _n, before=before: report(before + d)
        if engine == "tree":
            # A waiting walker only where the caller runs (a worker process leaves with os._exit, and
            # its walker would outlive it).
            played = _run_tree(agent, job.traj, items, job.policies, stochastic, seed, progress, tree_slots,
                               standby=os.getpid() == caller)
        else:
            run = _run_server if engine == "server" else _run
            played = run(agent, job.traj, items, job.policies, stochastic, seed, progress)
        out.append((j, played))
        before += len(items)
    return out


def _tasks(executor, agent, jobs: Sequence[BranchJob], stochastic: bool = False) -> list[list[tuple[int, str, list]]]:
    """Executor tasks: lists of segments ``(job, engine, items)``; results do not depend on the cut.

    One task per local worker (in this process below four branches per worker, where a process
    costs more than it saves), about two per CPU on a cluster. A big job is cut into interleaved
    shards (each gets short and long prefixes alike), small ones are packed together, so that a
    task is worth starting. The server and tree engines take a whole job (on a cluster the tree
    engine, which forks on the machine it runs on, gives way to the inline one).
    """
    import math

    from xrl_core.executors import chunk_count

    alone = sum(1 for job in jobs if len(job.specs)) == 1
    jobs_items = [(j, choose_engine(agent, job.specs, job.engine, job.policies, stochastic, executor.remote, alone,
                                    executor.slots),
                   list(enumerate(job.specs))) for j, job in enumerate(jobs) if len(job.specs)]
    total = sum(len(items) for _, _, items in jobs_items)
    if executor.remote:
        bins = chunk_count(executor, total)
    else:
        bins = executor.slots if executor.slots > 1 and total >= 4 * executor.slots else 1
    size = math.ceil(total / max(bins, 1)) if total else 1
    segments = [(j, engine, items[i::k]) for j, engine, items in jobs_items
                for k in [1 if engine in ("server", "tree") else math.ceil(len(items) / size)] for i in range(k)]
    tasks: list[list] = [[] for _ in range(min(bins, len(segments)))]
    load = [0] * len(tasks)
    for seg in sorted(segments, key=lambda seg: -len(seg[2])):
        w = load.index(min(load))
        tasks[w].append(seg)
        load[w] += len(seg[2])
    return [t for t in tasks if t]


def run_branch_jobs(agent, jobs: Sequence[BranchJob], stochastic: bool = False, seed: int = 0,
                    workers: int | None = None, progress: ProgressFn | None = None,
                    executor=None) -> list[list[BranchRollout]]:
    """Every job's branches, over one executor (default: local, ``workers`` processes); per job in spec order."""
    from xrl_core.executors import LocalExecutor

    if any(len(job.specs) for job in jobs):
        check_replayable(agent.spec.id)  # before any engine starts: a nondeterministic env is refused by name
    for job in jobs:
        if len(job.specs):
            job.traj.require_seed("branching (counterfactuals, perturbations)")
        for spec in job.specs:  # every engine refuses a step outside the episode, before any work
            check_step(job.traj, spec.step, allow_final=True)
    executor = executor if executor is not None else LocalExecutor(workers)
    tasks = _tasks(executor, agent, jobs, stochastic)
    tree_slots = executor.slots if len(tasks) == 1 else 1  # alone, a tree job's copies use every worker slot
    parts = executor.map(_branch_task, tasks, shared=(agent, list(jobs), stochastic, seed, tree_slots, os.getpid()),
                         sizes=[sum(len(seg[2]) for seg in t) for t in tasks], progress=progress)
    raw: list[list] = [[] for _ in jobs]
    for part in parts:
        for j, rollouts in part:
            raw[j].extend(rollouts)
    return [[r for _, r in sorted(rs, key=lambda r: r[0])] for rs in raw]


def run_branches(agent, traj: Trajectory, specs: Sequence[BranchSpec], policies=None, stochastic: bool = False,
                 seed: int = 0, workers: int | None = None, progress: ProgressFn | None = None,
                 engine: str = "auto", executor=None) -> list[BranchRollout]:
    """Play every branch of ``specs`` from ``traj``; results in the order of ``specs``.

    ``policies.for_step(t)`` is the policy that plays a branch starting at step t (default:
    ``agent`` for all). ``stochastic`` samples the policy with each branch's own seeded noise.
    ``engine``: ``auto``, ``inline``, ``tree`` or ``server`` (same results; see the module's docstring).
    ``executor`` (:mod:`xrl_core.executors`; default: local with ``workers`` processes) runs the
    chunks: same results on every backend.
    """
    if not specs:
        return []
    (out,) = run_branch_jobs(agent, [BranchJob(traj, specs, policies, engine)], stochastic, seed, workers,
                             progress, executor)
    return out
