"""Jobs of branch specs in, branch rollouts out: the engine chosen once per job (:func:`plan_engine`), the
executor's tasks, and the entry points :func:`run_branch_jobs` and :func:`run_branches` (the package's
docstring, :mod:`xrl_core.engines`, describes the two engines and their one loop)."""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from dataclasses import dataclass

from xrl_core.data.trajectory import Trajectory
from xrl_core.engines.executors import LocalExecutor, chunk_count
from xrl_core.engines.executors import default_workers as workers
from xrl_core.engines.inline import StepPolicies, run_inline
from xrl_core.engines.spec import BranchRollout, BranchSpec
from xrl_core.engines.tree import run_tree, tree_groups, tree_nets, tree_replay_steps, tree_shape
from xrl_core.envs.replay import check_replayable, check_step
from xrl_core.foundations.errors import InvalidParameterError
from xrl_core.foundations.progress import ProgressFn

ENGINES = ("auto", "inline", "tree")

# ``auto`` (measured on LunarLander-v3, docs/COUNTERFACTUALS.md, *Measured*). A job alone: from
# TREE_MIN_REPLAY_COLD prefix-replay steps, which pay for starting the walker (about 0.12 s). Several
# jobs at once (fidelity, a walker a job): TREE_MIN_REPLAY_STEPS and a mean branch step of
# TREE_MIN_MEAN_STEP. Continuous actions (every action asked): a mean branch step of
# TREE_ASK_MIN_MEAN_STEP or, for a job alone, TREE_ASK_WIDE_MEAN_STEP with TREE_ASK_WIDE_ROWS rows a group.
TREE_ASK_MIN_MEAN_STEP = 300
TREE_ASK_WIDE_MEAN_STEP = 100
TREE_ASK_WIDE_ROWS = 32
TREE_MIN_REPLAY_COLD = 4000
TREE_MIN_REPLAY_STEPS = 6000
TREE_MIN_MEAN_STEP = 100


def default_workers() -> int:
    """The one worker-count default (:func:`xrl_core.engines.executors.default_workers`)."""
    return workers()


def _tree_pays(agent, specs: Sequence[BranchSpec], alone: bool) -> bool:
    replay = sum(s.step for s in specs)
    if agent.spec.is_continuous:  # every action asked: it pays where the replay is long, or groups wide
        if replay < TREE_MIN_REPLAY_STEPS:
            return False
        if replay >= TREE_ASK_MIN_MEAN_STEP * len(specs):
            return True
        groups = len(tree_groups(list(enumerate(specs)), *tree_shape(agent.spec)))
        return alone and replay >= TREE_ASK_WIDE_MEAN_STEP * len(specs) and len(specs) >= TREE_ASK_WIDE_ROWS * groups
    if alone:
        return replay >= TREE_MIN_REPLAY_COLD
    return replay >= TREE_MIN_REPLAY_STEPS and replay >= TREE_MIN_MEAN_STEP * len(specs)


def plan_engine(agent, specs: Sequence[BranchSpec], engine: str = "auto", policies=None, remote: bool = False,
                alone: bool = True) -> tuple[str, tuple | None]:
    """``(engine, nets)`` for these branches: ``inline`` (nets None) or ``tree`` with its numpy copies
    (:func:`xrl_core.engines.tree.tree_nets`), decided once per job.

    A requested tree engine that cannot play them gives ``inline``: it needs a replayed env, fork, a
    policy it can copy (continuous actions: none needed) and this machine (``remote``: a cluster's tasks
    take the inline engine). ``auto`` takes it where it pays (``TREE_MIN_*``); ``alone``: these are the
    only branches of the run."""
    if engine not in ENGINES:
        raise InvalidParameterError(f"unknown rollout engine {engine!r}; choose one of {', '.join(ENGINES)}")
    forkable = agent.spec.state_route == "replay" and hasattr(os, "fork")
    if engine == "inline" or not forkable or not specs or remote or (engine == "auto" and not _tree_pays(agent, specs, alone)):
        return "inline", None
    nets = tree_nets(agent, specs, policies or StepPolicies(agent))
    return ("inline", None) if nets is None else ("tree", nets)


def choose_engine(agent, specs: Sequence[BranchSpec], engine: str = "auto", policies=None, remote: bool = False,
                  alone: bool = True) -> str:
    """The engine :func:`plan_engine` takes for these branches."""
    return plan_engine(agent, specs, engine, policies, remote, alone)[0]


@dataclass
class BranchJob:
    """The branches of one trajectory, and who plays them (``policies``; None: the agent)."""

    traj: Trajectory
    specs: Sequence[BranchSpec]
    policies: object = None
    engine: str = "auto"


class Played(list):
    """A job's branch rollouts in spec order, with the ``engine`` that played them and the env steps
    spent restoring states (``replay_steps``: per branch inline, the walker's on the tree engine)."""

    engine: str = "inline"
    replay_steps: int = 0


def _branch_task(shared, task, report) -> list[tuple[int, list[tuple[int, BranchRollout]]]]:
    """An executor task: segments ``(job index, engine, nets, items)``; per segment its job and results."""
    agent, jobs, stochastic, seed, tree_slots = shared
    out, before = [], 0
    for j, engine, nets, items in task:
        job = jobs[j]
        progress = lambda d, _n, before=before: report(before + d)
        policies = job.policies or StepPolicies(agent)
        if engine == "tree":
            played = run_tree(agent, job.traj, items, policies, stochastic, seed, nets, progress, tree_slots)
        else:
            played = run_inline(agent, job.traj, items, policies, stochastic, seed, progress)
        out.append((j, played))
        before += len(items)
    return out


def _tasks(executor, plans: list[tuple[int, str, tuple | None, list]]) -> list[list]:
    """Executor tasks: lists of segments ``(job, engine, nets, items)``; results do not depend on the cut.

    One task per local worker (in this process below four branches per worker, where a process
    costs more than it saves), about two per CPU on a cluster. A big inline job is cut into
    interleaved shards (each gets short and long prefixes alike), small ones are packed together, so
    that a task is worth starting; a tree job stays whole."""
    total = sum(len(items) for *_, items in plans)
    if executor.remote:
        bins = chunk_count(executor, total)
    else:
        bins = executor.slots if executor.slots > 1 and total >= 4 * executor.slots else 1
    size = math.ceil(total / max(bins, 1)) if total else 1
    segments = [(j, engine, nets, items[i::k]) for j, engine, nets, items in plans
                for k in [1 if engine == "tree" else math.ceil(len(items) / size)] for i in range(k)]
    tasks: list[list] = [[] for _ in range(min(bins, len(segments)))]
    load = [0] * len(tasks)
    for seg in sorted(segments, key=lambda seg: -len(seg[3])):
        w = load.index(min(load))
        tasks[w].append(seg)
        load[w] += len(seg[3])
    return [t for t in tasks if t]


def run_branch_jobs(agent, jobs: Sequence[BranchJob], stochastic: bool = False, seed: int = 0,
                    workers: int | None = None, progress: ProgressFn | None = None, executor=None) -> list[Played]:
    """Every job's branches, over one executor (default: local, ``workers`` processes); per job in spec order."""
    if any(len(job.specs) for job in jobs):
        check_replayable(agent.spec.id)  # before any engine starts: a nondeterministic env is refused by name
    for job in jobs:
        if len(job.specs):
            job.traj.require_seed("branching (counterfactuals, perturbations)")
        for spec in job.specs:  # every engine refuses a step outside the episode, before any work
            check_step(job.traj, spec.step, allow_final=True)
    executor = executor if executor is not None else LocalExecutor(workers)
    alone = sum(1 for job in jobs if len(job.specs)) == 1
    plans = [(j, *plan_engine(agent, job.specs, job.engine, job.policies, executor.remote, alone),
              list(enumerate(job.specs))) for j, job in enumerate(jobs) if len(job.specs)]
    tasks = _tasks(executor, plans)
    tree_slots = executor.slots if len(tasks) == 1 else 1  # alone, a tree job's copies use every worker slot
    parts = executor.map(_branch_task, tasks, shared=(agent, list(jobs), stochastic, seed, tree_slots),
                         sizes=[sum(len(seg[3]) for seg in t) for t in tasks], progress=progress)
    raw: list[list] = [[] for _ in jobs]
    for part in parts:
        for j, rollouts in part:
            raw[j].extend(rollouts)
    out = [Played(r for _, r in sorted(rs, key=lambda r: r[0])) for rs in raw]
    for j, engine, _, items in plans:
        out[j].engine = engine
        out[j].replay_steps = (0 if agent.spec.state_route != "replay" else tree_replay_steps(items, tree_shape(agent.spec))
                               if engine == "tree" else sum(spec.step for _, spec in items))
    return out


def run_branches(agent, traj: Trajectory, specs: Sequence[BranchSpec], policies=None, stochastic: bool = False,
                 seed: int = 0, workers: int | None = None, progress: ProgressFn | None = None,
                 engine: str = "auto", executor=None) -> Played:
    """Play every branch of ``specs`` from ``traj``; results in the order of ``specs``.

    ``policies.for_step(t)`` is the policy that plays a branch starting at step t (default:
    ``agent`` for all). ``stochastic`` samples the policy with each branch's own seeded noise.
    ``engine``: ``auto``, ``inline`` or ``tree`` (same results). ``executor``
    (:mod:`xrl_core.engines.executors`; default: local with ``workers`` processes) runs the chunks: same
    results on every backend.
    """
    if not specs:
        return Played()
    (out,) = run_branch_jobs(agent, [BranchJob(traj, specs, policies, engine)], stochastic, seed, workers,
                             progress, executor)
    return out

