"""Counterfactual branches: from a state of a trajectory, force another action, let the agent play on.

For a trajectory and a set of branch steps, every alternative action a' != a_t (continuous: every
grid action except the grid cell nearest a_t) is forced at step t (held for ``hold`` steps), then
the agent's policy plays until the episode terminates or reaches the env's time limit counted
from the episode's start. Each branch is restored to the exact state at t through
:mod:`xrl_core.envs.replay` and checked against the recorded observation.

Every branch point also plays its **null branch**: the action the agent took, held as long, then the
same policy (:func:`null_spec`). Alternatives are compared with it, not with the recorded episode
(a sampled episode continued by the policy's mode already differs from its record; the record stays
as what happened): with sampled continuations (``samples`` >= 2 each) an alternative is worse or
better only where the 95 % Welch interval of its mean return difference from the null excludes 0,
else "no clear difference"; one deterministic rollout each keeps the near-tie rule
(:func:`equal_tolerance`) and its verdict says it rests on one rollout (:func:`judge_difference`).

Who plays the branches is a choice (:mod:`xrl_core.counterfactuals.policies`): by default the policy that played
the episode (its training checkpoint), else the loaded agent. The branches run on the lockstep
engine of :mod:`xrl_core.engines`.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, replace

import numpy as np

from xrl_core import __version__
from xrl_core.agents.agent import Agent
from xrl_core.counterfactuals.job_cost import branches_estimate
from xrl_core.data.trajectory import FROZEN_POLICY, Trajectory, trajectory_key
from xrl_core.engines.jobs import default_workers, run_branches
from xrl_core.engines.spec import BranchSpec
from xrl_core.envs.replay import check_recorded_episode, check_step
from xrl_core.envs.spec import EnvSpec
from xrl_core.foundations.cache import cached_json, content_key
from xrl_core.foundations.errors import InvalidParameterError, SpaceMismatchError
from xrl_core.foundations.lazy import lazy_import
from xrl_core.foundations.progress import ProgressFn

ImportanceFn = Callable[[Trajectory], float]


# Near-ties are ties: a branch within 1% of the null branch's return (e.g. 295 vs 296 on LunarLander)
# did as well, not "better". Set equal_rtol=0 for the exact comparison. The rule of one deterministic
# rollout each; sampled continuations are compared by the interval below.
DEFAULT_EQUAL_RTOL = 0.01
# Sampled continuations: this many per alternative and per null branch unless told otherwise, and the
# level of the interval of an alternative's mean return difference from the null branch.
DEFAULT_SAMPLES = 8
INTERVAL_LEVEL = 0.95


def equal_tolerance(config: dict, reference_return: float) -> float:
    """How close a branch's return must be to the reference's (the null branch's) to count as equal."""
    return max(float(config.get("equal_tol", 1e-6)),
               float(config.get("equal_rtol", 0.0)) * abs(float(reference_return)))


@dataclass(frozen=True)
class CounterfactualConfig:
    """What to branch and how. ``branch_steps``: "all", "top:M" (needs step importance) or steps.

    ``stochastic``: whether the policy samples after the forced action; None (the default): as the
    episode was played, i.e. sampled for an episode recorded with sampled actions (``policy ==
    "stochastic"``, the training rollouts), its mode otherwise (frozen-policy or unknown episodes).
    ``samples``: continuations per alternative and per null branch; None: :data:`DEFAULT_SAMPLES`
    when sampled, 1 otherwise. :meth:`resolved` fixes both for a trajectory."""

    branch_steps: str | tuple[int, ...] = "all"
    alternatives: str | tuple[int, ...] = "all"  # action (or grid) indices to force
    hold: int = 1
    stochastic: bool | None = None
    samples: int | None = None
    seed: int = 0
    equal_tol: float = 1e-6  # returns closer than this count as equal ...
    equal_rtol: float = DEFAULT_EQUAL_RTOL  # ... or closer than this share of the null branch's |return|

    def validate(self) -> None:
        if self.hold < 1:
            raise InvalidParameterError(f"hold must be at least 1 step, got {self.hold}")
        if self.samples is not None and self.samples < 1:
            raise InvalidParameterError(f"samples must be at least 1, got {self.samples}")
        if not self.equal_tol >= 0:
            raise InvalidParameterError(f"equal_tol must be 0 or more, got {self.equal_tol}")
        if not 0 <= self.equal_rtol < 1:
            raise InvalidParameterError(f"equal_rtol must lie in [0, 1), got {self.equal_rtol}")
        if self.stochastic is False and self.samples not in (None, 1):
            raise InvalidParameterError("samples > 1 needs a stochastic policy (--stochastic): the mode plays"
                                        " every continuation alike")

    def resolved(self, traj: Trajectory) -> CounterfactualConfig:
        """This config with ``stochastic`` and ``samples`` fixed for ``traj`` (see the class doc)."""
        stochastic = traj.policy == "stochastic" if self.stochastic is None else bool(self.stochastic)
        if not stochastic and self.samples not in (None, 1):
            raise InvalidParameterError(
                f"--samples {self.samples} asks for sampled continuations, but episode {traj.episode_id} was played by"
                " the policy's mode, so its continuations are the mode too (every sample alike): add --stochastic to"
                " sample them, or drop --samples")
        samples = self.samples if self.samples is not None else (DEFAULT_SAMPLES if stochastic else 1)
        return replace(self, stochastic=stochastic, samples=int(samples))

    def to_dict(self) -> dict:
        d = asdict(self)
        for k in ("branch_steps", "alternatives"):
            if isinstance(d[k], (tuple, list)):
                d[k] = [int(x) for x in d[k]]
        return d


def parse_branch_steps(text: str) -> str | tuple[int, ...]:
    """``all``, ``top:M`` or ``t1,t2,...`` from the command line."""
    text = text.strip()
    if text == "all":
        return "all"
    if text.startswith("top:"):
        try:
            m = int(text[4:])
        except ValueError:
            raise InvalidParameterError(f"--branch-steps {text!r}: write top:M with an integer M") from None
        if m < 1:
            raise InvalidParameterError("--branch-steps top:M needs M >= 1")
        return f"top:{m}"
    try:
        return tuple(int(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise InvalidParameterError(f"--branch-steps {text!r}: use all, top:M or a list like 10,42,97") from None


def resolve_branch_steps(traj: Trajectory, branch_steps, step_importance: np.ndarray | None = None) -> list[int]:
    """The sorted steps to branch from, each checked to lie inside the trajectory."""
    if branch_steps == "all":
        return list(range(traj.length))
    if isinstance(branch_steps, str) and branch_steps.startswith("top:"):
        m = int(branch_steps[4:])
        if step_importance is None:
            raise InvalidParameterError("branch steps top:M need the step importance of a metric")
        imp = np.nan_to_num(np.asarray(step_importance, dtype=np.float64), nan=-np.inf)
        if imp.shape != (traj.length,):
            raise InvalidParameterError(f"step importance has shape {imp.shape}, expected ({traj.length},)")
        order = np.argsort(-imp, kind="stable")[:m]
        return sorted(int(t) for t in order)
    steps = sorted({check_step(traj, int(t)) for t in branch_steps})
    if not steps:
        raise InvalidParameterError("no branch steps given")
    return steps


def alternative_indices(spec: EnvSpec, taken_action, alternatives="all") -> list[int]:
    """Action (or grid) indices to force instead of ``taken_action``: all but the one taken."""
    taken = spec.grid_index(taken_action)
    if alternatives == "all":
        return [k for k in range(spec.n_actions) if k != taken]
    out = []
    for k in alternatives:
        if not 0 <= int(k) < spec.n_actions:
            raise InvalidParameterError(
                f"action {k} is not in {spec.id}'s action set (0..{spec.n_actions - 1}: {', '.join(spec.action_names)})"
            )
        out.append(int(k))
    return out


@dataclass
class Branch:
    """One counterfactual path; ``actions`` and ``rewards`` cover the whole episode from step 0."""

    step: int
    action_index: int
    action_name: str
    action: int | list[float]  # as the env takes it
    sample: int
    actions: np.ndarray = field(repr=False)
    rewards: np.ndarray = field(repr=False)
    terminated: bool
    truncated: bool
    outcome: str
    success: bool
    importance: float | None = None
    same_as_taken: bool = False  # the forced action does what the agent's own action did (continuous grids)

    @property
    def episode_return(self) -> float:
        return float(np.sum(self.rewards, dtype=np.float64))

    @property
    def length(self) -> int:
        return int(len(self.actions))

    def to_dict(self, with_actions: bool = False) -> dict:
        d = {
            "step": self.step,
            "action": self.action,
            "action_index": self.action_index,
            "action_name": self.action_name,
            "sample": self.sample,
            "return": self.episode_return,
            "length": self.length,
            "terminated": self.terminated,
            "truncated": self.truncated,
            "outcome": self.outcome,
            "success": self.success,
            "importance": self.importance,
            "same_as_taken": self.same_as_taken,
        }
        if with_actions:
            d["actions"] = np.asarray(self.actions).tolist()
            d["rewards"] = np.asarray(self.rewards).tolist()
        return d


@dataclass
class CounterfactualResult:
    """The branches of a trajectory and their verdict.

    ``nulls``: per branch point the null branch(es), the agent's own action forced (held as the
    alternatives are) and the same policy playing on, one per sample: the yardstick of the
    alternatives. ``original`` stays what happened. ``comparisons`` (one row per alternative: its
    mean return against the null's, the interval where sampled, worse/equal/better), ``summary`` and
    ``verdict`` are made from the branches by :func:`judge` (again for a cached result)."""

    env_id: str
    episode_id: int
    seed: int
    original: dict
    branches: list[Branch]
    summary: dict
    verdict: str
    config: dict
    branch_steps: list[int]
    elapsed_s: float = 0.0
    branch_env_steps: int = 0  # env steps simulated after the branch points (forced + policy), nulls included
    replay_env_steps: int = 0  # env steps spent restoring states by replay
    played_by: dict = field(default_factory=dict)  # who played the branches (policy_record)
    nulls: list[Branch] = field(default_factory=list)
    comparisons: list[dict] = field(default_factory=list)
    #: Served from the disk cache: ``elapsed_s`` and the step counts are then those of the run that computed it.
    from_cache: bool = False

    def to_dict(self, with_actions: bool = False) -> dict:
        return {
            "env_id": self.env_id,
            "episode_id": self.episode_id,
            "seed": self.seed,
            "original": self.original,
            "branches": [b.to_dict(with_actions) for b in self.branches],
            "nulls": [b.to_dict(with_actions) for b in self.nulls],
            "branch_points": branch_points(self, with_actions),
            "summary": self.summary,
            "verdict": self.verdict,
            "config": self.config,
            "branch_steps": self.branch_steps,
            "elapsed_s": self.elapsed_s,
            "branch_env_steps": self.branch_env_steps,
            "replay_env_steps": self.replay_env_steps,
            "played_by": self.played_by,
            "from_cache": self.from_cache,
        }

    @classmethod
    def from_dict(cls, d: dict, spec: EnvSpec) -> CounterfactualResult:
        act_dtype = np.float32 if spec.is_continuous else np.int64

        def branch(b: dict) -> Branch:
            return Branch(
                step=b["step"], action_index=b["action_index"], action_name=b["action_name"], action=b["action"],
                sample=b["sample"], actions=np.asarray(b["actions"], dtype=act_dtype),
                rewards=np.asarray(b["rewards"], dtype=np.float64), terminated=b["terminated"],
                truncated=b["truncated"], outcome=b["outcome"], success=b["success"], importance=b["importance"],
                same_as_taken=bool(b.get("same_as_taken", False)),
            )

        fields = {k: d[k] for k in ("env_id", "episode_id", "seed", "original", "summary", "verdict", "config",
                                    "branch_steps", "elapsed_s", "branch_env_steps", "replay_env_steps",
                                    "played_by")}
        return cls(branches=[branch(b) for b in d["branches"]], nulls=[branch(b) for b in d.get("nulls", [])],
                   **fields)

    def branches_at(self, step: int) -> list[Branch]:
        return [b for b in self.branches if b.step == step]

    def nulls_at(self, step: int) -> list[Branch]:
        """The null branch at ``step``: one per sample."""
        return [b for b in self.nulls if b.step == step]

    def comparisons_at(self, step: int) -> list[dict]:
        return [c for c in self.comparisons if c["step"] == step]


def null_spec(spec: EnvSpec, traj: Trajectory, t: int, hold: int = 1, sample: int = 0) -> BranchSpec:
    """The null branch at step ``t``: the action the agent took there, held ``hold`` steps as the
    alternatives are, then the same policy (METHOD.md, *The null branch*).

    It is forced at ``t``, like the alternatives, rather than branched from ``t + 1`` with nothing forced
    (the same path for ``hold = 1``): so the policy that plays on is the one that plays the alternatives
    from ``t`` (``policies.for_step(t)``), also where a checkpoint's rollout ends at ``t + 1``. Discrete
    actions are forced by index; a continuous action as it was recorded (a raw action: the engines play
    it bit for bit), never as its nearest grid point. At ``t = T - 1`` it is the recorded ending itself."""
    a = traj.actions[int(t)]
    if spec.is_continuous:
        return BranchSpec.hold_raw(int(t), a, hold, sample)
    return BranchSpec.hold(int(t), int(a), hold, sample)


def generate_counterfactuals(
    agent: Agent,
    traj: Trajectory,
    config: CounterfactualConfig = CounterfactualConfig(),
    step_importance: np.ndarray | None = None,
    importance_fn: ImportanceFn | None = None,
    original_importance: float | None = None,
    workers: int | None = None,
    progress: ProgressFn | None = None,
    policies=None,
    engine: str = "auto",
    executor=None,
    before_start=None,
) -> CounterfactualResult:
    """Play every branch of ``traj`` under ``config``, and the null branch of every branch point, and
    compare each alternative with the null branch (:func:`judge`).

    ``before_start(estimate)``, where given, is shown the :class:`xrl_core.counterfactuals.job_cost.JobEstimate` of the
    branches before any is played (a front-end says it, and may stop the job by raising).

    ``step_importance`` (T,) is needed for ``branch_steps="top:M"``; ``importance_fn`` scores a
    branch as a whole trajectory under the chosen metric. ``policies`` (from
    :func:`xrl_core.counterfactuals.policies.resolve_policy_source`) says who plays the branches; None: ``agent``.
    ``executor`` (:mod:`xrl_core.engines.executors`; default: local with ``workers`` processes) runs them.
    """
    config.validate()
    spec = agent.spec
    traj.require_seed("counterfactual branching")
    if traj.length == 0:
        raise InvalidParameterError(f"episode {traj.episode_id} has no steps to branch from")
    if traj.observations.shape[1:] != agent.model.observation_space.shape:
        raise SpaceMismatchError(
            f"the agent observes shape {agent.model.observation_space.shape}, the trajectory has"
            f" {traj.observations.shape[1:]}; use the agent the dataset was collected for"
        )
    config = config.resolved(traj)
    config.validate()
    steps = resolve_branch_steps(traj, config.branch_steps, step_importance)
    # The branches are compared with the file's return and end flags: the original is replayed to its end
    # once, so an episode edited after the branch step is refused, not compared.

    check_recorded_episode(traj, spec.id)
    specs = [BranchSpec.hold(t, k, config.hold, s)
             for t in steps for k in alternative_indices(spec, traj.actions[t], config.alternatives)
             for s in range(config.samples)]
    # The nulls come after the alternatives: a branch does not depend on what else is played.
    null_specs = [null_spec(spec, traj, t, config.hold, s) for t in steps for s in range(config.samples)]
    started = time.perf_counter()
    every = specs + null_specs
    if before_start is not None:
        before_start(branches_estimate(spec, traj, [b.step for b in every],
                                       "fewer branch points (--branch-steps top:M), fewer --samples, or --deterministic"))
    raw = run_branches(agent, traj, every, policies=policies, stochastic=config.stochastic, seed=config.seed,
                       workers=workers, progress=progress, engine=engine, executor=executor)

    def as_branch(r, k: int | None) -> Branch:
        t = r.spec.step
        taken = traj.actions[t]
        actions = np.concatenate([np.asarray(traj.actions[:t]).reshape((t,) + np.shape(r.actions)[1:]), r.actions])
        rewards = np.concatenate([traj.rewards[:t], r.rewards])
        ret = float(np.sum(rewards))
        if k is None:  # the null branch: the agent's own action, as taken
            index, name, action, same = spec.grid_index(taken), spec.taken_action_name(taken), _as_json_action(taken), True
        else:
            index, name, action = k, spec.action_names[k], _as_json_action(spec.env_action(k))
            same = spec.same_effect(spec.env_action(k), taken)
        branch = Branch(
            step=t, action_index=index, action_name=name, action=action, sample=r.spec.sample,
            actions=actions, rewards=rewards, terminated=r.terminated, truncated=r.truncated,
            outcome=spec.outcome(r.terminated, r.truncated, float(rewards[-1])),
            success=spec.is_success(ret, r.terminated), same_as_taken=same,
        )
        if importance_fn is not None:
            branch_traj = Trajectory(
                episode_id=traj.episode_id, seed=traj.seed,
                observations=np.concatenate([traj.observations[: t + 1], r.observations]),
                actions=actions, rewards=rewards, terminated=r.terminated, truncated=r.truncated,
                collected_at_timestep=traj.collected_at_timestep,
            )
            branch.importance = float(importance_fn(branch_traj))
        return branch

    branches = [as_branch(r, r.spec.first_forced) for r in raw[:len(specs)]]
    nulls = [as_branch(r, None) for r in raw[len(specs):]]
    elapsed = time.perf_counter() - started
    played_by = policy_record(policies, traj, steps)

    original = {
        "return": traj.episode_return,
        "length": traj.length,
        "terminated": traj.terminated,
        "truncated": traj.truncated,
        "success": spec.is_success(traj.episode_return, traj.terminated),
        "outcome": spec.outcome(traj.terminated, traj.truncated, float(traj.rewards[-1])),
        "importance": original_importance if original_importance is not None
        else (float(importance_fn(traj)) if importance_fn is not None else None),
        "collected_at_timestep": traj.collected_at_timestep,
        "policy": traj.policy,
    }
    result = CounterfactualResult(
        env_id=spec.id, episode_id=traj.episode_id, seed=traj.seed, original=original, branches=branches,
        summary={}, verdict="", config=config.to_dict(), branch_steps=steps, elapsed_s=round(elapsed, 3),
        branch_env_steps=int(sum(r.length for r in raw)),
        # Prefix replay restores states: per branch on the inline engine, the walker's envs, each to its
        # branches' steps, on the tree engine.
        replay_env_steps=int(raw.replay_steps),
        played_by=played_by, nulls=nulls,
    )
    return judge(result, spec)


def policy_record(policies, traj: Trajectory, steps: Sequence[int]) -> dict:
    """Who played the branches: kind, checkpoints and their training steps, and a sentence."""
    if policies is None:
        text = ("Branches are played by the loaded agent." if traj.collected_at_timestep == FROZEN_POLICY else
                f"Branches are played by the loaded agent, while this episode was played at training step"
                f" {traj.collected_at_timestep:,}: 'better' also measures how much the agent improved since.")
        return {"kind": "agent", "description": text, "short": "the loaded agent", "checkpoints": [],
                "weights_sha256": []}
    source = policies.source
    ckpts = sorted({c for t in steps if (c := traj.checkpoint_at(t)) is not None}) if source.kind == "episode" else []
    if ckpts:
        short = ", ".join(f"checkpoint {c} (training step {source.store.timestep(c):,})" for c in ckpts)
    else:
        short = {"file": f"agent {source.other.path.name}" if source.other else "another agent"}.get(
            source.kind, "the final agent")
    return {
        "kind": source.kind,
        "short": short,
        "description": policies.describe(steps),
        "checkpoints": [{"id": c, "training_step": source.store.timestep(c)} for c in ckpts],
        "weights_sha256": sorted({policies.key(t) for t in steps}),
    }


def _as_json_action(action):
    return [float(x) for x in np.asarray(action).ravel()] if np.ndim(action) else int(action)


def welch_interval(a, b, level: float = INTERVAL_LEVEL) -> tuple[float, float, float]:
    """``mean(a) - mean(b)`` and its Welch t interval at ``level``: two independent samples of at least 2
    values each, unequal variances, Welch-Satterthwaite degrees of freedom. Where neither sample varies
    the interval is the difference itself."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    if len(a) < 2 or len(b) < 2:
        raise InvalidParameterError(f"an interval needs at least 2 values on each side, got {len(a)} and {len(b)}")
    diff = float(a.mean() - b.mean())
    va, vb = a.var(ddof=1) / len(a), b.var(ddof=1) / len(b)
    se2 = float(va + vb)
    if se2 == 0.0:
        return diff, diff, diff
    df = se2 ** 2 / (va ** 2 / (len(a) - 1) + vb ** 2 / (len(b) - 1))
    half = float(lazy_import("scipy.stats").t.ppf(0.5 + level / 2, df)) * se2 ** 0.5
    return diff, diff - half, diff + half


def mean_interval(values, level: float = INTERVAL_LEVEL) -> tuple[float, float | None, float | None]:
    """The mean of ``values`` and its t interval at ``level`` (None, None for fewer than 2 values)."""
    v = np.asarray(values, dtype=np.float64)
    m = float(v.mean())
    if len(v) < 2:
        return m, None, None
    half = float(lazy_import("scipy.stats").t.ppf(0.5 + level / 2, len(v) - 1)) * float(v.std(ddof=1)) / len(v) ** 0.5
    return m, m - half, m + half


def judge_difference(values, null_values, tol: float, higher_is_better: bool = True, floor: float = 0.0) -> dict:
    """Whether ``values`` (an alternative's continuations) ended worse, equal or better than ``null_values``
    (the null branch's). With at least 2 on each side, the interval rule: worse or better only where the
    95 % Welch interval of the mean difference excludes 0 ("equal" reads "no clear difference"); a
    difference without spread counts only beyond ``floor``. Else (one rollout each) the near-tie rule:
    equal within ``tol``. Returns the verdict, the rule, the mean difference and its interval."""
    a, b = np.asarray(values, dtype=np.float64), np.asarray(null_values, dtype=np.float64)
    if len(a) >= 2 and len(b) >= 2:
        diff, low, high = welch_interval(a, b)
        gain_low, gain_high = (low, high) if higher_is_better else (-high, -low)
        if low == high and abs(diff) <= floor:
            compared = "equal"
        else:
            compared = "better" if gain_low > 0 else "worse" if gain_high < 0 else "equal"
        return {"compared": compared, "rule": "interval", "diff": diff, "low": low, "high": high}
    diff = float(a.mean() - b.mean())
    gain = diff if higher_is_better else -diff
    compared = "equal" if abs(diff) <= tol else "better" if gain > 0 else "worse"
    return {"compared": compared, "rule": "near-tie", "diff": diff, "low": None, "high": None}


def compare_with_nulls(branches: Sequence[Branch], nulls: Sequence[Branch], spec: EnvSpec, config: dict) -> list[dict]:
    """One row per alternative (branch step and forced action, its samples together): its mean return
    against the null branch's at that step, the difference, its interval where sampled, and the verdict;
    for envs where shorter is better (Acrobot) the same by length (``length_*``)."""
    groups: dict[tuple[int, int], list[Branch]] = {}
    for b in branches:
        groups.setdefault((b.step, b.action_index), []).append(b)
    null_by_step: dict[int, list[Branch]] = {}
    for b in nulls:
        null_by_step.setdefault(b.step, []).append(b)
    rows = []
    for (t, k), bs in groups.items():
        ns = null_by_step.get(t)
        if not ns:
            raise InvalidParameterError(f"step {t} has no null branch to compare with; run the branches again")
        r_alt = [b.episode_return for b in bs]
        r_null = [b.episode_return for b in ns]
        null_mean = float(np.mean(r_null))
        j = judge_difference(r_alt, r_null, equal_tolerance(config, null_mean), True, float(config.get("equal_tol", 1e-6)))
        row = {"step": t, "action_index": k, "action_name": bs[0].action_name, "samples": len(bs),
               "null_samples": len(ns), "mean_return": float(np.mean(r_alt)), "null_return": null_mean,
               "return_change": j["diff"], "low": j["low"], "high": j["high"], "compared": j["compared"],
               "rule": j["rule"], "success_share": float(np.mean([b.success for b in bs])),
               "same_as_taken": any(b.same_as_taken for b in bs)}
        if spec.shorter_is_better:
            jl = judge_difference([b.length for b in bs], [b.length for b in ns], 0.5, False, 0.5)
            row.update({"mean_length": float(np.mean([b.length for b in bs])),
                        "null_length": float(np.mean([b.length for b in ns])), "length_change": jl["diff"],
                        "length_low": jl["low"], "length_high": jl["high"], "compared_by_length": jl["compared"]})
        rows.append(row)
    return rows


def _counts(verdicts: Sequence[str]) -> dict:
    return {k: sum(1 for v in verdicts if v == k) for k in ("worse", "equal", "better")}


def contrastive_summary(comparisons: Sequence[dict], branches: Sequence[Branch], nulls: Sequence[Branch],
                        spec: EnvSpec) -> dict:
    """How many alternatives ended worse, equal ("no clear difference" where sampled), better than the null
    branch: by return; by length too where shorter is better (Acrobot). ``total`` counts alternatives
    (their samples together), ``branches`` the rollouts played; ``rule`` is ``interval`` (sampled) or
    ``near-tie`` (one rollout each)."""
    summary = _counts([c["compared"] for c in comparisons])
    summary.update({"total": len(comparisons), "branches": len(branches), "by": "return", "against": "null",
                    "rule": "interval" if any(c["rule"] == "interval" for c in comparisons) else "near-tie",
                    "samples": max((c["samples"] for c in comparisons), default=0),
                    "level": INTERVAL_LEVEL})
    if spec.shorter_is_better:
        summary["by_length"] = _counts([c["compared_by_length"] for c in comparisons])
    if len(branches):
        returns = np.array([b.episode_return for b in branches], dtype=np.float64)
        summary["best_return"] = float(returns.max())
        summary["worst_return"] = float(returns.min())
        summary["mean_return"] = float(returns.mean())
    if len(nulls):
        means = [float(np.mean([b.episode_return for b in nulls if b.step == t])) for t in sorted({b.step for b in nulls})]
        summary["null_return_min"], summary["null_return_max"] = min(means), max(means)
        summary["null_return_mean"] = float(np.mean(means))
    return summary


def null_record(result: CounterfactualResult, step: int, with_actions: bool = False) -> dict | None:
    """The null branch at ``step``: the action taken and how it was held, where the policy took over, its
    mean return (with its interval where sampled), length and ending, and each rollout (their actions and
    rewards with ``with_actions``: replaying them from the seed gives the returns)."""
    ns = result.nulls_at(step)
    if not ns:
        return None
    hold = int((result.config or {}).get("hold", 1))
    mean, low, high = mean_interval([b.episode_return for b in ns])
    first = ns[0]
    keep = ("sample", "return", "length", "terminated", "truncated", "outcome", "success", "importance")
    rollouts = []
    for b in ns:
        d = {k: v for k, v in b.to_dict(with_actions).items() if k in keep or (with_actions and k in ("actions", "rewards"))}
        rollouts.append(d)
    outcomes: dict[str, int] = {}
    for b in ns:
        outcomes[b.outcome] = outcomes.get(b.outcome, 0) + 1
    return {
        "step": int(step), "action": first.action, "action_name": first.action_name, "hold": hold,
        "forced_steps": [int(step) + i for i in range(hold)], "policy_from": int(step) + hold,
        "samples": len(ns), "return": mean, "low": low, "high": high,
        "length": float(np.mean([b.length for b in ns])), "outcomes": outcomes,
        "outcome": first.outcome if len(outcomes) == 1 else None,
        "terminated": first.terminated if len(ns) == 1 else None,
        "truncated": first.truncated if len(ns) == 1 else None,
        "level": INTERVAL_LEVEL if low is not None else None, "rollouts": rollouts,
    }


def branch_points(result: CounterfactualResult, with_actions: bool = False) -> list[dict]:
    """Per branch point: its null branch (:func:`null_record`) and every alternative's comparison with it."""
    return [{"step": int(t), "null": null_record(result, t, with_actions), "alternatives": result.comparisons_at(t)}
            for t in result.branch_steps]


def judge(result: CounterfactualResult, spec: EnvSpec) -> CounterfactualResult:
    """``result``'s comparisons, summary and verdict made from its branches and nulls, by this version's rules."""
    result.comparisons = compare_with_nulls(result.branches, result.nulls, spec, result.config)
    result.summary = contrastive_summary(result.comparisons, result.branches, result.nulls, spec)
    result.verdict = verdict(result, spec)
    return result


def _pm(value: float) -> str:
    return f"{value:.1f}"


def _tolerance_words(config: dict) -> str:
    rtol, tol = float(config.get("equal_rtol", 0.0)), float(config.get("equal_tol", 1e-6))
    return f"within {rtol:.0%} of the null branch's return" if rtol > 0 else f"within {tol:g}"


def change_words(c: dict, sampled: bool) -> str:
    """``"ended 40.0 points lower on average over 8 continuations (95 % 25.0 to 55.0)"``, or for one
    rollout each ``"ended 40.0 points lower (210.0 against 250.0)"``; the numbers are ``c``'s own."""
    diff = float(c["return_change"])
    word = "higher" if diff > 0 else "lower"
    if sampled and c.get("low") is not None:
        low, high = (c["low"], c["high"]) if diff > 0 else (-c["high"], -c["low"])
        return (f"ended {abs(diff):.1f} points {word} on average over {c['samples']} continuations"
                f" ({c.get('level', INTERVAL_LEVEL):.0%} interval {low:.1f} to {high:.1f} {word})")
    return f"ended {abs(diff):.1f} points {word} ({_pm(c['mean_return'])} against {_pm(c['null_return'])})"


def null_words(result: CounterfactualResult) -> str:
    """What the null branches scored (their interval where sampled) and what the record scored."""
    orig = float(result.original["return"])
    records = [r for t in result.branch_steps if (r := null_record(result, t)) is not None]
    if not records:
        return ""
    recorded = f"the recorded episode scored {orig:.1f}"
    if len(records) == 1:
        r = records[0]
        if r["low"] is not None:
            return (f"The agent's own action at step {r['step']}, played on the same way, scored {r['return']:.1f} on"
                    f" average over {r['samples']} continuations ({r['level']:.0%} interval {r['low']:.1f} to"
                    f" {r['high']:.1f}); {recorded}.")
        return f"The agent's own action at step {r['step']}, played on the same way, scored {r['return']:.1f}; {recorded}."
    means = [r["return"] for r in records]
    lo, hi = min(means), max(means)
    over = f" (means over {records[0]['samples']} continuations)" if records[0]["samples"] > 1 else ""
    return (f"The agent's own actions, played on the same way, scored {lo:.1f} to {hi:.1f} at the"
            f" {len(records)} decision points{over}; {recorded}.")


def verdict(result: CounterfactualResult, spec: EnvSpec) -> str:
    """One sentence a stakeholder can read (each alternative against the null branch, the numbers its
    own), what the null branches and the record scored, then who played the branches."""
    s, comps = result.summary, result.comparisons
    n = s.get("total", 0)
    played_by = (result.played_by or {}).get("description", "")
    note = f" {played_by}" if played_by else ""
    if n == 0:
        return "No alternative actions were tried." + note
    worse, equal, better = s["worse"], s["equal"], s["better"]
    steps = sorted({c["step"] for c in comps})
    where = f"at {len(steps)} decision point{'s' if len(steps) != 1 else ''}"
    sampled = s["rule"] == "interval"
    yard = "the agent's own action played on the same way (the null branch)"
    alts = f"{n} alternative action{'s' if n != 1 else ''}"
    if sampled:
        head = (f"Of {alts} tried {where}, each and the agent's own action played on {s['samples']} times by the"
                f" sampled policy, {worse} ({worse / n:.0%}) ended worse than {yard}, {better} better and {equal}"
                f" showed no clear difference (by mean total reward: worse or better only where the"
                f" {s['level']:.0%} interval of the difference excludes 0)")
    else:
        head = (f"Of {alts} tried {where}, {worse} ({worse / n:.0%}) ended worse than {yard}, {equal} the same"
                f" and {better} better (by total reward, one rollout each, so each verdict rests on one rollout;"
                f" {_tolerance_words(result.config)} counts as the same)")
    losses = sorted((c for c in comps if c["compared"] == "worse"), key=lambda c: c["return_change"])
    gains = sorted((c for c in comps if c["compared"] == "better"), key=lambda c: -c["return_change"])
    loss = (f" (the largest loss: forcing '{losses[0]['action_name']}' at step {losses[0]['step']} instead"
            f" {change_words(losses[0], sampled)})") if losses else ""
    if better == 0 and worse == 0:
        tail = (f": no alternative differed clearly from the agent's own action over {s['samples']} continuations,"
                " so on this evidence these choices cannot be told apart" if sampled else
                ": every alternative ended about the same as the agent's own action, so these choices did not"
                " matter here")
    elif better == 0:
        tail = (": none of the alternatives tried did " + ("clearly " if sampled else "") + "better than the agent's"
                " own action, so it held up against every alternative tested here" + loss)
    else:
        best = gains[0]
        tail = f"; the best, forcing '{best['action_name']}' at step {best['step']} instead, {change_words(best, sampled)}"
        if better / n > 0.25:
            tail += ", so the agent's choices are not its best here and deserve a closer look"
        elif worse > n / 2:
            tail += "; the agent's own actions did better than most alternatives"
        else:
            tail += "; no more than half of the alternatives ended worse, so the agent's own actions were not clearly better here"
    words = null_words(result)
    return head + tail + "." + (f" {words}" if words else "") + note


def step_statistics(result: CounterfactualResult) -> list[dict]:
    """Per branch step: the null branch's mean return (its interval where sampled), how many alternatives
    were worse, equal, better than it, the alternatives' return spread, and the regret (the null's mean
    return minus the alternatives')."""
    out = []
    for t in result.branch_steps:
        comps = result.comparisons_at(t)
        bs = result.branches_at(t)
        null = null_record(result, t)
        if not bs or null is None:
            continue
        r = np.array([b.episode_return for b in bs])
        out.append({"step": t, "null_return": null["return"], "null_low": null["low"], "null_high": null["high"],
                    **_counts([c["compared"] for c in comps]), "min_return": float(r.min()), "max_return": float(r.max()),
                    "mean_return": float(r.mean()), "regret": float(null["return"] - r.mean())})
    return out


def result_cache_key(agent: Agent, traj: Trajectory, config: CounterfactualConfig, steps_key, metric_key,
                     policy_key=None, **extra) -> str:
    """The disk-cache key of a counterfactual result; ``extra`` parts (keyword, JSON-able) join the key."""
    # "v4": results name who played the branches (played_by, v3), and the key covers the whole
    # trajectory (v2 and v3 hashed only its actions and first observation).
    return content_key("counterfactuals-v5",  # v5: branches say same_as_taken
                        __version__, agent.sha256, agent.env_id, trajectory_key(traj),
                       config.to_dict(), steps_key, metric_key, policy_key, {k: extra[k] for k in sorted(extra)})


def _valid_result(spec: EnvSpec, traj: Trajectory):
    """The schema check of a cached result: it parses, and it is about this trajectory."""

    def check(d) -> bool:
        result = CounterfactualResult.from_dict(d, spec)
        return (result.env_id == spec.id and result.episode_id == traj.episode_id and isinstance(result.original, dict)
                and all(b.actions.shape[0] == len(b.rewards) for b in result.branches + result.nulls)
                and {b.step for b in result.branches} <= {b.step for b in result.nulls}
                # A branch shares the episode up to its step, and its figures are finite numbers: an entry
                # edited (checksum recomputed) to other rewards or returns is recomputed, not served.
                and all(0 <= b.step < traj.length and np.all(np.isfinite(np.asarray(b.rewards, np.float64)))
                        and 0 <= b.action_index < spec.n_actions
                        and np.array_equal(np.asarray(b.rewards[: b.step], np.float64),
                                           np.asarray(traj.rewards[: b.step], np.float64))
                        for b in result.branches + result.nulls))

    return check


def cached_counterfactuals(agent: Agent, traj: Trajectory, config: CounterfactualConfig = CounterfactualConfig(),
                           metric_key=None, *, step_importance: np.ndarray | None = None,
                           importance_fn: ImportanceFn | None = None, original_importance: float | None = None,
                           workers: int | None = None, progress: ProgressFn | None = None, policies=None,
                           engine: str = "auto", executor=None, before_start=None) -> CounterfactualResult:
    """:func:`generate_counterfactuals` (same parameters), cached on disk by content (agent, trajectory,
    config, metric, who plays the branches); the engine, workers and executor change no result."""
    config.validate()
    config = config.resolved(traj)  # "as the episode was played" and an explicit choice share one entry
    steps_key = None if step_importance is None else np.asarray(step_importance, dtype=np.float64)
    policy_key = None
    if policies is not None:
        steps = resolve_branch_steps(traj, config.branch_steps, step_importance)
        policy_key = [policies.source.kind, sorted({policies.key(t) for t in steps})]
    key = result_cache_key(agent, traj, config, steps_key, metric_key, policy_key)
    computed = []

    def compute() -> dict:
        computed.append(True)
        return _stored(generate_counterfactuals(
            agent, traj, config, step_importance=step_importance, importance_fn=importance_fn,
            original_importance=original_importance, workers=workers, progress=progress, policies=policies,
            engine=engine, executor=executor, before_start=before_start))

    d = cached_json("counterfactuals", key, compute, validate=_valid_result(agent.spec, traj))
    result = _current_words(CounterfactualResult.from_dict(d, agent.spec), agent.spec)
    result.from_cache = not computed  # its timing and counts are the computing run's: front-ends say so
    return result


def _stored(result: CounterfactualResult) -> dict:
    """What the cache keeps: the branches and nulls with their actions; the comparisons are made again."""
    d = result.to_dict(with_actions=True)
    d.pop("branch_points")
    d.pop("from_cache")  # a property of a read, not of the result
    return d


def _current_words(result: CounterfactualResult, spec: EnvSpec) -> CounterfactualResult:
    """A cached result's comparisons, summary and verdict made again from its branches and nulls, by this
    version's rules: the branches are what the cache vouches for; a sentence stored by an earlier wording
    is not."""
    return judge(result, spec)
