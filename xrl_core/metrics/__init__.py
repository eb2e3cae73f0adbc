"""Importance metrics: Q-estimators, radical terms, state and trajectory importance, ranking.

The usual entry point is :class:`Scorer`::

    scorer = Scorer(agent, dataset, q_estimator="tabular")
    scores = scorer.score_dataset("v_goal")          # DatasetScores
    ranked = scores.ranking()                        # list[RankedTrajectory], I_tau descending
    pick = scores.select(k=5)                        # the paper's selection rule
    one = scorer.score_trajectory(branch, "v_goal")  # TrajectoryScore, also for new trajectories

See docs/METRICS.md for every formula, parameter and degenerate case.
"""

from xrl_core.metrics.importance import (
    AGGREGATES,
    DEFAULT_METRIC,
    DEFAULT_TOP_K,
    DatasetScores,
    MetricSpec,
    RankedTrajectory,
    Scorer,
    StepInputs,
    TrajectoryScore,
    rank_order,
    report_metrics,
    score_dataset,
    score_inputs,
    score_trajectory,
    select_best,
    trajectory_importance,
)
from xrl_core.metrics.q_estimators import (
    Q_ESTIMATORS,
    QEstimator,
    action_indices,
    agent_gamma,
    make_q_estimator,
)
from xrl_core.metrics import rollout_q as _rollout_q  # noqa: F401  (registers the "rollout" Q-estimator)
from xrl_core.metrics.radical import (
    KL_REFERENCES,
    RADICALS,
    RadicalTerm,
    delta_q,
    get_radical,
    reference_distribution,
)
from xrl_core.foundations.params import ParamSpec

__all__ = [
    "AGGREGATES", "DEFAULT_METRIC", "DEFAULT_TOP_K", "DatasetScores", "KL_REFERENCES", "MetricSpec", "ParamSpec",
    "QEstimator", "Q_ESTIMATORS", "RADICALS", "RadicalTerm", "RankedTrajectory", "Scorer", "StepInputs",
    "TrajectoryScore", "action_indices", "agent_gamma", "delta_q", "get_radical", "make_q_estimator", "rank_order",
    "reference_distribution", "report_metrics", "score_dataset", "score_inputs", "score_trajectory", "select_best",
    "trajectory_importance",
]
