"""The user's choice of metric and Q-estimator as one hashable value, and what a UI offers for it."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

from xrl_core.agents.kinds import q_network_algorithms
from xrl_core.foundations.errors import DatasetError, InvalidParameterError
from xrl_core.foundations.params import resolve_params
from xrl_core.metrics import AGGREGATES, DEFAULT_METRIC, DatasetScores, MetricSpec, Scorer
from xrl_core.metrics.q_estimators import Q_ESTIMATORS
from xrl_core.metrics.radical import RADICALS

DEFAULT_Q_ESTIMATOR = "tabular"


# Lookahead Q branches every action at every step; above this many steps a whole-dataset ranking
# takes minutes, so interactive use asks for the tabular estimator instead.
LOOKAHEAD_STEP_LIMIT = 3000


# -- the metric a user chose -------------------------------------------------------------------
@dataclass(frozen=True)
class MetricChoice:
    """A radical term and a Q-estimator with their parameters, and how steps add up to I_tau.

    Hashable (parameters are sorted pairs), so a UI can key caches on it.
    """

    metric: MetricSpec = field(default_factory=lambda: MetricSpec.of(DEFAULT_METRIC))
    q_estimator: str = DEFAULT_Q_ESTIMATOR
    q_params: tuple = ()
    aggregate: str = "mean"

    @classmethod
    def make(cls, metric: str = DEFAULT_METRIC, metric_params: Mapping | None = None,
             q_estimator: str = DEFAULT_Q_ESTIMATOR, q_params: Mapping | None = None,
             aggregate: str = "mean") -> "MetricChoice":
        """A validated choice: unknown names and out-of-range parameters raise here."""
        spec = MetricSpec.parse(metric, metric_params)
        est_cls = Q_ESTIMATORS[q_estimator]
        qp = resolve_params(est_cls.PARAMS, q_params, f"Q-estimator {q_estimator!r}")
        if aggregate not in AGGREGATES:
            raise InvalidParameterError(f"aggregate must be one of {', '.join(AGGREGATES)}; got {aggregate!r}")
        return cls(spec, q_estimator, tuple(sorted((k, tuple(v) if isinstance(v, list) else v) for k, v in qp.items())),
                   aggregate)

    @property
    def q_params_dict(self) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in self.q_params}

    @property
    def label(self) -> str:
        """e.g. ``v_goal`` or ``kl:gaussian``, as the CLI writes it."""
        return self.metric.label

    def to_dict(self) -> dict:
        return {"metric": self.metric.name, "metric_params": self.metric.param_dict, "q_estimator": self.q_estimator,
                "q_params": self.q_params_dict, "aggregate": self.aggregate}

    @classmethod
    def from_dict(cls, d: Mapping) -> "MetricChoice":
        return cls.make(d["metric"], d.get("metric_params"), d.get("q_estimator", DEFAULT_Q_ESTIMATOR),
                        d.get("q_params"), d.get("aggregate", "mean"))


def metric_declarations() -> list[dict]:
    """Every radical term with its title, formula and parameter declarations (for drawing widgets)."""
    return [term.to_dict() for _, term in RADICALS.items()]


def q_estimator_declarations() -> list[dict]:
    return [{"name": name, "params": [p.to_dict() for p in cls.PARAMS], "doc": (cls.__doc__ or "").strip()}
            for name, cls in Q_ESTIMATORS.items()]


def runnable_q_estimators(algorithm: str, total_steps: int, unreplayable: int = 0) -> dict[str, str | None]:
    """Per registered Q-estimator, why it cannot run on this agent and dataset (None: it can).

    ``native`` reads the agent's own Q (DQN, SAC, TD3); ``lookahead`` branches every action at every step, so it
    is refused above :data:`LOOKAHEAD_STEP_LIMIT` steps (as :func:`make_scorer` refuses it) and where
    ``unreplayable`` episodes have no seed to restore their states from; ``rollout`` too where episodes have
    no seed (its cost depends on its parameters: a front-end shows it before it runs,
    :func:`xrl_core.metrics.rollout_q.rollout_plan`)."""
    why: dict[str, str | None] = {}
    for name in Q_ESTIMATORS.names():
        reason = None
        if name == "native" and algorithm.upper() not in q_network_algorithms():
            reason = f"needs a {', '.join(q_network_algorithms())} agent's own Q-network; this agent is {algorithm}"
        elif name == "lookahead" and total_steps > LOOKAHEAD_STEP_LIMIT:
            reason = f"takes minutes on {total_steps:,} steps (limit {LOOKAHEAD_STEP_LIMIT:,})"
        elif name in ("lookahead", "rollout") and unreplayable:
            reason = f"branches from recorded states, and {unreplayable:,} episodes have no seed to restore them from"
        why[name] = reason
    return why


def make_scorer(agent, dataset, choice: MetricChoice) -> Scorer:
    """The metrics Scorer for a choice, refusing lookahead on datasets too large to rank interactively."""
    if len(dataset) == 0:
        raise DatasetError("the dataset holds no episodes; collect some first")
    if choice.q_estimator == "lookahead" and dataset.total_steps > LOOKAHEAD_STEP_LIMIT:
        raise InvalidParameterError(
            f"the lookahead Q-estimator branches every action at every step; this dataset has"
            f" {dataset.total_steps} steps (limit {LOOKAHEAD_STEP_LIMIT} here), which takes minutes."
            " Choose the tabular estimator to rank a whole dataset"
        )
    return Scorer(agent, dataset, choice.q_estimator, choice.q_params_dict)


def score_choice(scorer: Scorer, choice: MetricChoice) -> DatasetScores:
    """Every trajectory of the scorer's dataset under the chosen metric and aggregate."""
    return scorer.score_dataset(choice.metric, aggregate=choice.aggregate)
