"""Counterfactual branches: from a state of a trajectory, force another action, let the agent play on.

For a trajectory and a set of branch steps, every alternative action a' != a_t (continuous: every
grid action except the grid cell nearest a_t) is forced at step t (held for ``hold`` steps), then
the agent's policy plays until the episode terminates or reaches the env's time limit counted
from the episode's start. Each branch is restored to the exact state at t through
:mod:`xrl_core.replay` and checked against the recorded observation.

Who plays the branches is a choice (:mod:`xrl_core.policies`): by default the policy that played
the episode (its training checkpoint), else the loaded agent. The branches run on the lockstep
engine of :mod:`xrl_core.rollouts`.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field

import numpy as np

from xrl_core.agents import Agent
from xrl_core.envs import EnvSpec
from xrl_core.errors import InvalidParameterError, SpaceMismatchError
from xrl_core.progress import ProgressFn
from xrl_core.replay import check_step
from xrl_core.rollouts import (  # noqa: F401  (re-export)
    BranchSpec,
    choose_engine,
    default_workers,
    run_branches,
    tree_replay_steps,
    tree_shape,
)
from xrl_core.trajectory import Trajectory

ImportanceFn = Callable[[Trajectory], float]


# Near-ties are ties: a branch within 1% of the original's return (e.g. 295 vs 296 on LunarLander)
# did as well, not "better". Set equal_rtol=0 for the exact comparison.
DEFAULT_EQUAL_RTOL = 0.01


def equal_tolerance(config: dict, original_return: float) -> float:
    """How close a branch's return must be to the original's to count as equal."""
    return max(float(config.get("equal_tol", 1e-6)),
               float(config.get("equal_rtol", 0.0)) * abs(float(original_return)))


@dataclass(frozen=True)
class CounterfactualConfig:
    """What to branch and how. ``branch_steps``: "all", "top:M" (needs step importance) or steps."""

    branch_steps: str | tuple[int, ...] = "all"
    alternatives: str | tuple[int, ...] = "all"  # action (or grid) indices to force
    hold: int = 1
    stochastic: bool = False
    samples: int = 1
    seed: int = 0
    equal_tol: float = 1e-6  # returns closer than this count as equal ...
    equal_rtol: float = DEFAULT_EQUAL_RTOL  # ... or closer than this share of the original's |return|

    def validate(self) -> None:
        if self.hold < 1:
            raise InvalidParameterError(f"hold must be at least 1 step, got {self.hold}")
        if self.samples < 1:
            raise InvalidParameterError(f"samples must be at least 1, got {self.samples}")
        if not self.equal_tol >= 0:
            raise InvalidParameterError(f"equal_tol must be 0 or more, got {self.equal_tol}")
        if not 0 <= self.equal_rtol < 1:
            raise InvalidParameterError(f"equal_rtol must lie in [0, 1), got {self.equal_rtol}")
        if not self.stochastic and self.samples != 1:
            raise InvalidParameterError("samples > 1 needs a stochastic policy (--stochastic)")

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
    branch_env_steps: int = 0  # env steps simulated after the branch points (forced + policy)
    replay_env_steps: int = 0  # env steps spent restoring states by replay
    played_by: dict = field(default_factory=dict)  # who played the branches (policy_record)

    def to_dict(self, with_actions: bool = False) -> dict:
        return {
            "env_id": self.env_id,
            "episode_id": self.episode_id,
            "seed": self.seed,
            "original": self.original,
            "branches": [b.to_dict(with_actions) for b in self.branches],
            "summary": self.summary,
            "verdict": self.verdict,
            "config": self.config,
            "branch_steps": self.branch_steps,
            "elapsed_s": self.elapsed_s,
            "branch_env_steps": self.branch_env_steps,
            "replay_env_steps": self.replay_env_steps,
            "played_by": self.played_by,
        }

    @classmethod
    def from_dict(cls, d: dict, spec: EnvSpec) -> CounterfactualResult:
        branches = []
        for b in d["branches"]:
            act_dtype = np.float32 if spec.is_continuous else np.int64
            branches.append(
                Branch(
                    step=b["step"], action_index=b["action_index"], action_name=b["action_name"], action=b["action"],
                    sample=b["sample"], actions=np.asarray(b["actions"], dtype=act_dtype),
                    rewards=np.asarray(b["rewards"], dtype=np.float64), terminated=b["terminated"],
                    truncated=b["truncated"], outcome=b["outcome"], success=b["success"], importance=b["importance"],
                    same_as_taken=bool(b.get("same_as_taken", False)),
                )
            )
        fields = {k: d[k] for k in ("env_id", "episode_id", "seed", "original", "summary", "verdict", "config",
                                    "branch_steps", "elapsed_s", "branch_env_steps", "replay_env_steps",
                                    "played_by")}
        return cls(branches=branches, **fields)

    def branches_at(self, step: int) -> list[Branch]:
        return [b for b in self.branches if b.step == step]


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
) -> CounterfactualResult:
    """Play every branch of ``traj`` under ``config`` and compare it with the original.

    ``step_importance`` (T,) is needed for ``branch_steps="top:M"``; ``importance_fn`` scores a
    branch as a whole trajectory under the chosen metric. ``policies`` (from
    :func:`xrl_core.policies.resolve_policy_source`) says who plays the branches; None: ``agent``.
    ``executor`` (:mod:`xrl_core.executors`; default: local with ``workers`` processes) runs them.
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
    steps = resolve_branch_steps(traj, config.branch_steps, step_importance)
    specs = [BranchSpec.hold(t, k, config.hold, s)
             for t in steps for k in alternative_indices(spec, traj.actions[t], config.alternatives)
             for s in range(config.samples)]
    started = time.perf_counter()
    if executor is None:  # made here, as run_branches would, so that the engine is chosen for its slots
        from xrl_core.executors import LocalExecutor

        executor = LocalExecutor(workers)
    engine = choose_engine(agent, specs, engine, policies, config.stochastic, executor.remote, slots=executor.slots)
    raw = run_branches(agent, traj, specs, policies=policies, stochastic=config.stochastic, seed=config.seed,
                       workers=workers, progress=progress, engine=engine, executor=executor)

    branches = []
    for r in raw:
        t, k = r.spec.step, r.spec.first_forced
        actions = np.concatenate([np.asarray(traj.actions[:t]).reshape((t,) + np.shape(r.actions)[1:]), r.actions])
        rewards = np.concatenate([traj.rewards[:t], r.rewards])
        ret = float(np.sum(rewards))
        branch = Branch(
            step=t, action_index=k, action_name=spec.action_names[k],
            action=_as_json_action(spec.env_action(k)), sample=r.spec.sample,
            actions=actions, rewards=rewards, terminated=r.terminated, truncated=r.truncated,
            outcome=spec.outcome(r.terminated, r.truncated, float(rewards[-1])),
            success=spec.is_success(ret, r.terminated),
            same_as_taken=spec.same_effect(spec.env_action(k), traj.actions[t]),
        )
        if importance_fn is not None:
            branch_traj = Trajectory(
                episode_id=traj.episode_id, seed=traj.seed,
                observations=np.concatenate([traj.observations[: t + 1], r.observations]),
                actions=actions, rewards=rewards, terminated=r.terminated, truncated=r.truncated,
                collected_at_timestep=traj.collected_at_timestep,
            )
            branch.importance = float(importance_fn(branch_traj))
        branches.append(branch)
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
    summary = contrastive_summary(original, branches, spec, equal_tolerance(config.to_dict(), original["return"]))
    return CounterfactualResult(
        env_id=spec.id, episode_id=traj.episode_id, seed=traj.seed, original=original, branches=branches,
        summary=summary, verdict=verdict(original, branches, summary, spec, played_by["description"]),
        config=config.to_dict(), branch_steps=steps, elapsed_s=round(elapsed, 3),
        branch_env_steps=int(sum(r.length for r in raw)),
        # Prefix replay restores states: per branch on the inline engine, once (the walker) on the server,
        # the walker's envs, each to its branches' steps, on the tree engine.
        replay_env_steps=(0 if spec.state_route != "replay" else max(steps) if engine == "server"
                          else tree_replay_steps(list(enumerate(r.spec for r in raw)), tree_shape(spec)) if engine == "tree"
                          else int(sum(r.spec.step for r in raw))),
        played_by=played_by,
    )


def policy_record(policies, traj: Trajectory, steps: Sequence[int]) -> dict:
    """Who played the branches: kind, checkpoints and their training steps, and a sentence."""
    if policies is None:
        from xrl_core.trajectory import FROZEN_POLICY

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


def _compare(values: np.ndarray, reference: float, tol: float, higher_is_better: bool) -> dict:
    diff = values - reference if higher_is_better else reference - values
    return {"worse": int(np.sum(diff < -tol)), "equal": int(np.sum(np.abs(diff) <= tol)), "better": int(np.sum(diff > tol))}


def contrastive_summary(original: dict, branches: Sequence[Branch], spec: EnvSpec, equal_tol: float = 1e-6) -> dict:
    """How many branches end worse, equal, better than the original: by return; by length too
    where shorter is better (Acrobot)."""
    returns = np.array([b.episode_return for b in branches], dtype=np.float64)
    summary = _compare(returns, float(original["return"]), equal_tol, higher_is_better=True)
    summary["total"] = len(branches)
    summary["by"] = "return"
    if spec.shorter_is_better:
        lengths = np.array([b.length for b in branches], dtype=np.float64)
        summary["by_length"] = _compare(lengths, float(original["length"]), 0.5, higher_is_better=False)
    if len(branches):
        summary["best_return"] = float(returns.max())
        summary["worst_return"] = float(returns.min())
        summary["mean_return"] = float(returns.mean())
    return summary


def verdict(original: dict, branches: Sequence[Branch], summary: dict, spec: EnvSpec, played_by: str = "") -> str:
    """One sentence a stakeholder can read, then who played the branches."""
    n = summary["total"]
    if n == 0:
        return "No alternative actions were tried."
    worse, equal, better = summary["worse"], summary["equal"], summary["better"]
    steps = sorted({b.step for b in branches})
    where = f"at {len(steps)} decision point{'s' if len(steps) != 1 else ''}"
    head = (f"Of {n} alternative path{'s' if n != 1 else ''} tried {where}, {worse} ({worse / n:.0%}) ended worse"
            f" than what the agent did, {equal} the same and {better} better (by total reward)")
    note = f" {played_by}" if played_by else ""
    if better == 0 and worse == 0:
        # Nothing any alternative did changed the total: no evidence the agent chose well, only that it did not matter.
        return head + ": every deviation we tried ended about the same (within the tie tolerance), so these choices did not matter here." + note
    if better == 0:
        # Only the deviations tried were tried: "the best available" would claim more than was tested.
        return head + (": none of the deviations we tried would have done better, so the agent's path held up against"
                       " every alternative tested here.") + note
    best = max(branches, key=lambda b: b.episode_return)
    gain = best.episode_return - float(original["return"])
    tail = (f"; the best alternative, '{best.action_name}' at step {best.step}, would have scored"
            f" {best.episode_return:.1f} instead of {float(original['return']):.1f} ({gain:+.1f})")
    if better / n > 0.25:
        return head + tail + ", so this path is not the agent's best and deserves a closer look." + note
    if worse > n / 2:
        return head + tail + "; the agent's path was better than most alternatives." + note
    # Few did better, but no more than half did worse: most tied, or the field is mixed.
    return head + tail + "; no more than half of the alternatives ended worse, so the agent's path was not clearly better here." + note


def step_statistics(result: CounterfactualResult) -> list[dict]:
    """Per branch step: how many alternatives were worse, equal, better, and the return spread."""
    orig = float(result.original["return"])
    tol = equal_tolerance(result.config, orig)
    out = []
    for t in result.branch_steps:
        bs = result.branches_at(t)
        if not bs:
            continue
        r = np.array([b.episode_return for b in bs])
        c = _compare(r, orig, tol, True)
        out.append({"step": t, **c, "min_return": float(r.min()), "max_return": float(r.max()),
                    "mean_return": float(r.mean()), "regret": float(orig - r.mean())})
    return out


def trajectory_key(traj: Trajectory) -> dict:
    """Every recorded column of ``traj`` that a result can depend on, for cache keys."""
    return {"seed": None if traj.seed is None else int(traj.seed), "episode_id": int(traj.episode_id),
            "actions": np.ascontiguousarray(traj.actions), "observations": np.ascontiguousarray(traj.observations),
            "rewards": np.ascontiguousarray(traj.rewards, dtype=np.float64),
            "terminated": bool(traj.terminated), "truncated": bool(traj.truncated),
            "collected_at_timestep": int(traj.collected_at_timestep), "policy": str(traj.policy),
            "checkpoint_ids": [int(i) for i in getattr(traj, "checkpoint_ids", ())],
            "checkpoint_starts": [int(i) for i in getattr(traj, "checkpoint_starts", ())]}


def result_cache_key(agent: Agent, traj: Trajectory, config: CounterfactualConfig, steps_key, metric_key,
                     policy_key=None, **extra) -> str:
    """The disk-cache key of a counterfactual result; ``extra`` parts (keyword, JSON-able) join the key."""
    from xrl_core import __version__
    from xrl_core.cache import content_key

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
                and all(b.actions.shape[0] == len(b.rewards) for b in result.branches))

    return check


def cached_counterfactuals(agent: Agent, traj: Trajectory, config: CounterfactualConfig = CounterfactualConfig(),
                           metric_key=None, **kwargs) -> CounterfactualResult:
    """:func:`generate_counterfactuals`, cached on disk by content (agent, trajectory, config, metric)."""
    from xrl_core.cache import cached_json

    steps_key = None
    if kwargs.get("step_importance") is not None:
        steps_key = np.asarray(kwargs["step_importance"], dtype=np.float64)
    policies = kwargs.get("policies")
    policy_key = None
    if policies is not None:
        steps = resolve_branch_steps(traj, config.branch_steps, kwargs.get("step_importance"))
        policy_key = [policies.source.kind, sorted({policies.key(t) for t in steps})]
    key = result_cache_key(agent, traj, config, steps_key, metric_key, policy_key)
    d = cached_json("counterfactuals", key,
                    lambda: generate_counterfactuals(agent, traj, config, **kwargs).to_dict(with_actions=True),
                    validate=_valid_result(agent.spec, traj))
    return _current_words(CounterfactualResult.from_dict(d, agent.spec), agent.spec)


def _current_words(result: CounterfactualResult, spec: EnvSpec) -> CounterfactualResult:
    """A cached result's summary and verdict made again from its branches, by this version's rules:
    the branches are what the cache vouches for; a sentence stored by an earlier wording is not."""
    result.summary = contrastive_summary(result.original, result.branches, spec,
                                         equal_tolerance(result.config, result.original["return"]))
    result.verdict = verdict(result.original, result.branches, result.summary, spec,
                             (result.played_by or {}).get("description", ""))
    return result
