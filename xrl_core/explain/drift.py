"""The same moment, every checkpoint: how the agent's decision at one state changed over training.

From the exact state of step ``t`` of a recorded episode, each chosen training checkpoint (and the
final agent) is asked what it would do and plays on (METHOD.md, *Across training*):

- the action its mode takes there and that action's probability under it;
- the counterfactual Q of every action under it: the action forced at the exact state, then that
  checkpoint's mode plays to the episode's end (horizon 0: no critic involved, so a checkpoint's Q
  does not borrow the final agent's critic), undiscounted return from ``t``;
- the outcome of its own continuation: its chosen action, then its mode, to the end.

Every rollout is deterministic (the mode), so re-simulating it from the episode's seed, the recorded
actions before ``t`` and the rollout's actions gives the same return (tests/test_drift.py). A
sentence says when the choice at this moment changed and whether the change helped, compared like
with like: under the checkpoint that changed its mind, its new action against its old one.
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from xrl_core.counterfactuals.policies import checkpoint_agent, resolve_policy_source
from xrl_core.counterfactuals.records import judge_difference
from xrl_core.engines.jobs import BranchJob, run_branch_jobs
from xrl_core.engines.spec import BranchSpec
from xrl_core.envs.replay import check_step
from xrl_core.foundations.errors import InvalidParameterError
from xrl_core.render.paths import RenderPath
from xrl_core.render.video import compose_grid_video

FINAL = "final"


@dataclass
class DriftRow:
    """One policy at the moment: who, what it chose, its Q per action, where its own continuation led."""

    policy: str  # "checkpoint 12" or "final agent"
    checkpoint_id: int | None
    training_step: int | None  # the training timestep of its weights (None: the final agent)
    action_index: int
    action_name: str
    probability: float
    q: list[float]  # return from t, per action, this policy playing on (to the end)
    ret: float  # the whole episode's return along its own continuation (recorded prefix + its rollout)
    length: int
    outcome: str
    actions: list = field(default_factory=list, repr=False)  # its rollout's env actions from t on
    rewards: list = field(default_factory=list, repr=False)  # its rollout's rewards from t on
    terminated: bool = False
    truncated: bool = False

    def to_dict(self, with_actions: bool = False) -> dict:
        d = {"policy": self.policy, "checkpoint_id": self.checkpoint_id, "training_step": self.training_step,
             "action_index": self.action_index, "action_name": self.action_name, "probability": self.probability,
             "q": self.q, "return": self.ret, "length": self.length, "outcome": self.outcome}
        if with_actions:
            d["actions"] = self.actions
        return d


@dataclass
class DriftResult:
    env_id: str
    episode_id: int
    seed: int | None
    step: int
    recorded_action: str
    rows: list[DriftRow]
    sentence: str
    elapsed_s: float = 0.0

    def to_dict(self, with_actions: bool = False) -> dict:
        return {"env_id": self.env_id, "episode_id": self.episode_id, "seed": self.seed, "step": self.step,
                "recorded_action": self.recorded_action, "q_continuation": "the policy's mode, to the episode's end",
                "policies": [r.to_dict(with_actions) for r in self.rows], "sentence": self.sentence,
                "elapsed_s": self.elapsed_s}


def parse_checkpoint_choice(text: str | None, ids: Sequence[int]) -> list[int]:
    """``all`` (default), ``first,last``, or checkpoint ids ``3,17,40`` (``first``/``last`` may be mixed in)."""
    ids = sorted(int(i) for i in ids)
    if not ids:
        raise InvalidParameterError("this dataset's checkpoints file holds no checkpoint; record the data with"
                                    " `xrl train`, which saves them")
    text = "all" if text is None else str(text).strip()
    if text == "all":
        return ids
    out: list[int] = []
    for part in (p.strip() for p in text.split(",")):
        if part == "first":
            out.append(ids[0])
        elif part == "last":
            out.append(ids[-1])
        else:
            try:
                value = int(part)
            except ValueError:
                raise InvalidParameterError(f"--checkpoints takes all, first, last or checkpoint ids; got {part!r}"
                                            ) from None
            if value not in ids:
                raise InvalidParameterError(f"there is no checkpoint {value}; this run's are {ids[0]}..{ids[-1]}"
                                            f" ({len(ids)} of them; `xrl info` lists the dataset)")
            out.append(value)
    return sorted(set(out))


class _OnePolicy:
    """Every branch of a job played by one policy."""

    def __init__(self, agent) -> None:
        self.agent = agent

    def for_step(self, t: int):
        return self.agent


def drift(agent, dataset, traj, step: int, checkpoints: str | Sequence[int] | None = None, include_final: bool = True,
          progress=None, executor=None) -> DriftResult:
    """Each chosen checkpoint (and the final agent) at the exact state of ``traj``'s step ``step``."""
    started = time.perf_counter()
    spec = agent.spec
    step = check_step(traj, step)
    traj.require_seed("replaying a moment for every checkpoint")
    source = resolve_policy_source(agent, dataset, "episode")
    store = source.store
    ids = parse_checkpoint_choice(checkpoints, store.ids) if not isinstance(checkpoints, (list, tuple)) else \
        parse_checkpoint_choice(",".join(map(str, checkpoints)), store.ids)
    policies = [(f"checkpoint {i}", i, int(store.timestep(i)), checkpoint_agent(agent, store, i)) for i in ids]
    if include_final:
        policies.append(("final agent", None, None, agent))
    obs = np.asarray(traj.observations[step], np.float32)[None]
    chosen = []
    for _, _, _, p in policies:
        action = p.act(obs, deterministic=True)[0]
        index = spec.grid_index(action)
        chosen.append((action, index, float(np.asarray(p.action_probs(obs), np.float64)[0, index])))
    # One job per policy: every action forced (its mode to the end), then its own choice held raw (for a
    # continuous env its own action is not a grid point; for a discrete one it repeats its Q branch).
    jobs = []
    for (_, _, _, p), (action, _, _) in zip(policies, chosen):
        specs = [BranchSpec.hold(step, k) for k in range(spec.n_actions)]
        specs.append(BranchSpec.hold_raw(step, action) if spec.is_continuous else BranchSpec.hold(step, int(action)))
        jobs.append(BranchJob(traj, specs, _OnePolicy(p)))
    played = run_branch_jobs(agent, jobs, stochastic=False, progress=progress, executor=executor)
    prefix = float(np.sum(np.asarray(traj.rewards[:step], np.float64)))
    rows = []
    for (name, cid, ts, _), (_, index, prob), rollouts in zip(policies, chosen, played):
        own = rollouts[-1]
        rows.append(DriftRow(
            policy=name, checkpoint_id=cid, training_step=ts, action_index=int(index),
            action_name=spec.taken_action_name(own.actions[0]) if spec.is_continuous else spec.action_names[index],
            probability=prob, q=[float(np.sum(r.rewards, dtype=np.float64)) for r in rollouts[:-1]],
            ret=prefix + float(np.sum(own.rewards, dtype=np.float64)), length=step + own.length,
            outcome=spec.outcome(own.terminated, own.truncated, float(own.rewards[-1]) if own.length else 0.0),
            actions=np.asarray(own.actions).tolist(), rewards=np.asarray(own.rewards, np.float64).tolist(),
            terminated=bool(own.terminated), truncated=bool(own.truncated)))
    recorded = spec.taken_action_name(traj.actions[step])
    return DriftResult(env_id=spec.id, episode_id=int(traj.episode_id), seed=traj.seed, step=int(step),
                       recorded_action=recorded, rows=rows, sentence=drift_sentence(rows, step),
                       elapsed_s=round(time.perf_counter() - started, 3))


def drift_sentence(rows: Sequence[DriftRow], step: int) -> str:
    """When the choice at ``step`` changed over training, and whether the last change helped: under the
    policy that made it, its new action's Q against the action it replaced (both played on by it)."""
    if not rows:
        return "No policy was asked."
    changes = [i for i in range(1, len(rows)) if rows[i].action_index != rows[i - 1].action_index]

    def when(r: DriftRow) -> str:
        return f"{r.policy} (training step {r.training_step:,})" if r.training_step is not None else r.policy

    first = rows[0]
    if not changes:
        return (f"At step {step} every policy asked, from {when(first)} to {when(rows[-1])}, chooses"
                f" **{first.action_name}**: the agent's choice at this moment did not change over training.")
    last = changes[-1]
    new, old = rows[last], rows[last - 1]
    gain = new.q[new.action_index] - new.q[old.action_index]
    helped = ("helped" if gain > 0 else "made no difference" if gain == 0 else "did not help")
    more = f"{abs(gain):.1f} points {'more' if gain > 0 else 'less'}" if gain else "the same"
    n = len(changes)
    return (f"At step {step} the choice changed {n} time{'s' if n != 1 else ''} over training; last at"
            f" {when(new)}, from **{old.action_name}** to **{new.action_name}**. The change {helped}: played on by"
            f" {new.policy}, its new choice scores {more} from here than the one it replaced"
            f" ({new.q[new.action_index]:.1f} against {new.q[old.action_index]:.1f}, one rollout each).")


def continuation_path(traj, step: int, label: str, actions, rewards, terminated: bool, truncated: bool):
    """A path that follows ``traj``'s recorded actions before ``step``, then a rollout from it."""
    acts = np.concatenate([np.asarray(traj.actions[:step]), np.asarray(actions, traj.actions.dtype)])
    rews = np.concatenate([np.asarray(traj.rewards[:step], np.float64), np.asarray(rewards, np.float64)])
    return RenderPath(label, traj.require_seed("rendering"), acts, rews, bool(terminated), bool(truncated),
                      branch_step=step)


def drift_paths(result: DriftResult, traj) -> list:
    """What a video of the moment shows: the original, then each policy's own continuation from the step
    (the recorded actions before it, then its rollout), labelled with who played it."""
    paths = [RenderPath.from_trajectory(traj)]
    for r in result.rows:
        label = r.policy if r.training_step is None else f"{r.policy} (step {r.training_step:,})"
        paths.append(continuation_path(traj, result.step, label, r.actions, r.rewards, r.terminated, r.truncated))
    return paths


def drift_video(result: DriftResult, traj, progress=None):
    """The side-by-side video of :func:`drift_paths` from the moment on (the grid renderer; cached by content)."""
    return compose_grid_video(result.env_id, drift_paths(result, traj), result.step, progress=progress,
                              title=f"{result.env_id} · episode {result.episode_id} · step {result.step}, every"
                                    " checkpoint playing on")


def compare_agents(agent, other, traj, steps: Sequence[int], samples: int = 1, seed: int = 0, names=("agent", "other"),
                   equal_tol: float = 1e-6, equal_rtol: float = 0.01, progress=None, executor=None,
                   keep_rollouts: bool = False) -> list[dict]:
    """Two agents on the same states: from the exact state of each of ``steps``, each agent takes its own
    (mode) action and plays on to the end, ``samples`` times (sampled continuations where > 1, else its
    mode, one rollout). Per step, ``other``'s mean return against ``agent``'s by the null-branch rule
    (``judge_difference``: the 95% interval where sampled, the near-tie rule for one rollout each).
    ``keep_rollouts``: each row also holds, under ``"rollouts"``, each agent's first continuation (its env
    actions and rewards from the step on, how it ended), what :func:`comparison_video` shows."""
    if agent.spec.id != other.spec.id:
        raise InvalidParameterError(f"--compare-agent is an agent for {other.spec.id}, not {agent.spec.id}")
    spec = agent.spec
    steps = [check_step(traj, int(t)) for t in steps]
    traj.require_seed("comparing two agents on its states")
    jobs, chosen = [], []
    for p in (agent, other):
        acts = [p.act(np.asarray(traj.observations[t], np.float32)[None], deterministic=True)[0] for t in steps]
        chosen.append(acts)
        specs = [(BranchSpec.hold_raw(t, a, 1, s) if spec.is_continuous else BranchSpec.hold(t, int(a), 1, s))
                 for t, a in zip(steps, acts) for s in range(samples)]
        jobs.append(BranchJob(traj, specs, _OnePolicy(p)))
    played = run_branch_jobs(agent, jobs, stochastic=samples > 1, seed=seed, progress=progress, executor=executor)
    out = []
    for j, t in enumerate(steps):
        prefix = float(np.sum(np.asarray(traj.rewards[:t], np.float64)))
        mine = [prefix + float(np.sum(r.rewards, dtype=np.float64)) for r in played[0][j * samples:(j + 1) * samples]]
        theirs = [prefix + float(np.sum(r.rewards, dtype=np.float64)) for r in played[1][j * samples:(j + 1) * samples]]
        tol = max(equal_tol, equal_rtol * abs(float(np.mean(mine))))
        verdict = judge_difference(theirs, mine, tol, True, equal_tol)
        row = {"step": int(t), "samples": int(samples),
               names[0]: {"action": spec.taken_action_name(chosen[0][j]), "return": float(np.mean(mine)),
                          "returns": mine},
               names[1]: {"action": spec.taken_action_name(chosen[1][j]), "return": float(np.mean(theirs)),
                          "returns": theirs},
               "difference": verdict["diff"], "low": verdict["low"], "high": verdict["high"],
               "compared": verdict["compared"], "rule": verdict["rule"]}
        if keep_rollouts:
            row["rollouts"] = {name: _rollout_record(played[k][j * samples]) for k, name in enumerate(names)}
        out.append(row)
    return out


def _rollout_record(r) -> dict:
    return {"actions": np.asarray(r.actions).tolist(), "rewards": np.asarray(r.rewards, np.float64).tolist(),
            "terminated": bool(r.terminated), "truncated": bool(r.truncated)}


def comparison_paths(row: Mapping, traj, names=("agent", "other")) -> list:
    """What a video of two agents at one state shows: the original, then each agent's first continuation
    from the row's step (from :func:`compare_agents` with ``keep_rollouts``), labelled with its name."""
    step = int(row["step"])
    return [RenderPath.from_trajectory(traj)] + [
        continuation_path(traj, step, f"{name}: {row[name]['action']}", r["actions"], r["rewards"], r["terminated"],
                          r["truncated"]) for name, r in ((n, row["rollouts"][n]) for n in names)]


def comparison_video(env_id: str, row: Mapping, traj, names=("agent", "other"), progress=None):
    """The side-by-side video of :func:`comparison_paths` from the step on (the grid renderer; cached by content)."""
    return compose_grid_video(env_id, comparison_paths(row, traj, names), int(row["step"]), progress=progress,
                              title=f"{env_id} · episode {traj.episode_id} · step {row['step']}, two agents playing on")


def comparison_sentence(row: Mapping, names=("agent", "other")) -> str:
    """``At step 44 other does clearly better than agent: 12.0 points more on average over 8 continuations
    (95% 3.0 to 21.0)``, or "no clear difference", or the one-rollout form."""
    a, b = names
    how = (f" on average over {row['samples']} continuations (95% {row['low']:.1f} to {row['high']:.1f})"
           if row["rule"] == "interval" else " (one rollout each)")
    diff = float(row["difference"])
    if row["compared"] == "equal":
        return (f"At step {row['step']} {b} ({row[b]['action']}) and {a} ({row[a]['action']}) show no clear"
                f" difference: {diff:+.1f} points{how}.")
    word = "better" if row["compared"] == "better" else "worse"
    clearly = "clearly " if row["rule"] == "interval" else ""
    return (f"At step {row['step']} {b} ({row[b]['action']}) does {clearly}{word} than {a} ({row[a]['action']}):"
            f" {abs(diff):.1f} points {'more' if diff > 0 else 'less'}{how}.")
