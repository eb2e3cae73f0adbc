"""The paper's pipeline in one call: score a dataset, pick a trajectory, branch it, compare.

Shared by ``xrl explain`` and the dashboard, so both explain exactly the same thing.
"""

from __future__ import annotations

from dataclasses import dataclass

from xrl_core.counterfactuals.records import (
    CounterfactualConfig,
    CounterfactualResult,
    cached_counterfactuals,
)
from xrl_core.metrics import DEFAULT_TOP_K, DatasetScores, MetricSpec, Scorer
from xrl_core.foundations.progress import ProgressFn


@dataclass
class Explanation:
    """A trajectory chosen under a metric, and its counterfactual branches."""

    metric: MetricSpec
    scores: DatasetScores
    episode_id: int
    selected_by_rule: bool  # True when the paper's selection rule chose the trajectory
    rank: int
    result: CounterfactualResult

    def to_dict(self, with_actions: bool = False) -> dict:
        d = self.result.to_dict(with_actions=with_actions)
        d["metric"] = self.metric.to_dict()
        d["rank"] = self.rank
        d["selected_by"] = "paper rule: best outcome among the top-k" if self.selected_by_rule else "given"
        d["original"]["rank"] = self.rank
        d["scoring"] = self.scores.record
        return d


def branch_importance_default(scorer: Scorer) -> bool:
    """Scoring every branch is cheap for observation-only estimators (tabular, native), but the
    lookahead estimator would branch every step of every branch again, so it is off there."""
    return bool(getattr(scorer.estimator, "obs_only", False))


def explain(
    scorer: Scorer,
    metric: str | MetricSpec = "v_goal",
    episode_id: int | None = None,
    config: CounterfactualConfig = CounterfactualConfig(),
    top_k: int = DEFAULT_TOP_K,
    scores: DatasetScores | None = None,
    branch_importance: bool | None = None,
    workers: int | None = None,
    aggregate: str = "mean",
    progress: ProgressFn | None = None,
    policy=None,
    executor=None,
    engine: str = "auto",
    before_start=None,
) -> Explanation:
    """Explain ``episode_id`` (default: the paper's pick among the top-k under ``metric``).

    ``policy`` (a :class:`xrl_core.counterfactuals.policies.PolicySource`) says who plays the branches; None: the
    scorer's agent. ``executor`` (:mod:`xrl_core.engines.executors`; default: local with ``workers``
    processes) runs the branches, on the rollout ``engine`` (:mod:`xrl_core.engines`; the same
    branches on every engine). ``before_start(estimate)`` is shown the branches' cost before they are
    played, where they are not cached (:func:`xrl_core.counterfactuals.records.generate_counterfactuals`).
    """
    spec = MetricSpec.parse(metric)
    scores = scores if scores is not None else scorer.score_dataset(spec, aggregate=aggregate)
    ranking = scores.ranking()
    chosen = scores.select(top_k) if episode_id is None else None
    eid = chosen.episode_id if chosen is not None else int(episode_id)
    traj = scorer.dataset.by_id(eid)
    rank = next(r.rank for r in ranking if r.episode_id == eid)
    own = scores.by_id(eid)
    if branch_importance is None:
        branch_importance = branch_importance_default(scorer)
    importance_fn = ((lambda t: scorer.score_trajectory(t, spec, aggregate=aggregate).trajectory_importance)
                     if branch_importance else None)
    metric_key = {"metric": spec.to_dict(), "aggregate": aggregate, "scoring": scores.record,
                  "branch_importance": bool(branch_importance)}
    result = cached_counterfactuals(
        scorer.agent, traj, config, metric_key=metric_key, step_importance=own.importance,
        importance_fn=importance_fn, original_importance=own.trajectory_importance, workers=workers, executor=executor,
        progress=progress, policies=policy.for_trajectory(traj) if policy is not None else None, engine=engine,
        before_start=before_start,
    )
    return Explanation(metric=spec, scores=scores, episode_id=eid, selected_by_rule=chosen is not None, rank=rank,
                       result=result)
