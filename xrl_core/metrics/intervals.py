"""Bootstrap intervals of the top-k figures: how much of a table is the luck of one dataset.

What is resampled, exactly, in each of N draws (``numpy.random.default_rng(seed)``, draws in order):

1. n of the dataset's n episodes, drawn with replacement (whole episodes; a repeated episode is
   renumbered, after the dataset's own ids, so that ties rank as in the dataset);
2. the Q-estimator is refitted on that resample alone (for ``tabular``: observation ranges from the
   resample's percentiles, a new table from its transitions), and the dataset-level constants are
   recomputed from it (V range for ``v_norm``, median |V(o_T)| of successes for
   ``v_goal:final=median_success``);
3. every metric ranks the resample, and its top-k figures (success count, mean return, mean length)
   are recorded, as are the resample's chance and oracle figures.

The agent's V(o) and pi(.|o) depend on the observation only, so they are computed once for all
observations and reused (not resampled). The interval of a figure is the 5-95 % percentile range of
its N bootstrap values (``numpy.percentile``, linear interpolation), widened to the full dataset's
own figure where that lies outside (``widened``: the figure is then biased under resampling, and the
interval reaches just to it), so that an interval printed beside its figure contains it. Same seed,
same numbers.

Replaces the half-sample ranges of earlier versions: the top k of n/2 episodes is another figure
than the top k of n (the oracle's best 5 of half the data are below the best 5 of all), so those
ranges did not bracket the table's own values.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from xrl_core.engines.executors import LocalExecutor, chunk_count
from xrl_core.envs.spec import get_env_spec
from xrl_core.foundations.errors import InvalidParameterError
from xrl_core.foundations.progress import ProgressFn
from xrl_core.metrics.agent_outputs import AgentOutputs
from xrl_core.metrics.baselines import FIGURES, chance_figures, oracle_figures, top_k_figures
from xrl_core.metrics.importance import MetricSpec, Scorer, rank_order, report_metrics
from xrl_core.metrics.q_estimators import make_q_estimator

LOW, HIGH = 5.0, 95.0
MAX_DRAWS = 10_000
METHOD = "bootstrap"


@dataclass
class Intervals:
    """Per metric label (and ``chance``, ``oracle``) and figure: the bootstrap values over the draws,
    and the full dataset's own figure (``points``) that each interval is printed beside."""

    draws: int
    seed: int
    episodes: int  # episodes per draw: the dataset's n, drawn with replacement
    k: int
    values: dict[str, dict[str, list[float]]] = field(repr=False)
    points: dict[str, dict[str, float]] = field(default_factory=dict, repr=False)

    def percentiles(self, label: str, figure: str) -> tuple[float, float] | None:
        """The raw 5th and 95th percentiles of a figure's bootstrap values."""
        xs = self.values.get(label, {}).get(figure)
        if not xs:
            return None
        lo, hi = np.percentile(np.asarray(xs, np.float64), [LOW, HIGH])
        return float(lo), float(hi)

    def range_of(self, label: str, figure: str) -> tuple[float, float] | None:
        """The interval printed beside the figure: the percentiles, widened to the figure if outside."""
        r = self.percentiles(label, figure)
        point = self.points.get(label, {}).get(figure)
        if r is None or point is None:
            return r
        return min(r[0], float(point)), max(r[1], float(point))

    def widened(self, label: str, figure: str) -> bool:
        """Whether the full dataset's figure lies outside its bootstrap percentiles (the interval was widened)."""
        r = self.percentiles(label, figure)
        point = self.points.get(label, {}).get(figure)
        return r is not None and point is not None and not r[0] <= float(point) <= r[1]

    def ranges(self, label: str) -> dict[str, list[float]]:
        """``{figure: [lo, hi]}`` for one metric label (or ``chance``, ``oracle``)."""
        out = {}
        for figure in FIGURES:
            r = self.range_of(label, figure)
            if r is not None:
                out[figure] = list(r)
        return out

    def widened_figures(self) -> dict[str, list[str]]:
        """``{label: [figure, ...]}`` of the intervals widened to reach their figure."""
        out = {label: [f for f in FIGURES if self.widened(label, f)] for label in self.values}
        return {label: figures for label, figures in out.items() if figures}

    def to_dict(self) -> dict:
        return {"method": METHOD, "draws": self.draws, "seed": self.seed, "episodes_per_draw": self.episodes,
                "k": self.k, "percentiles": [LOW, HIGH],
                "resampled": "all n episodes with replacement per draw; Q-estimator refitted on each resample;"
                             " agent V and pi reused",
                "interval": "5-95% percentiles of the bootstrap values, widened to the full dataset's figure"
                            " where it lies outside",
                "widened": self.widened_figures(),
                "ranges": {label: self.ranges(label) for label in self.values}}


def subset_outputs(outputs: AgentOutputs, indices: Sequence[int]) -> AgentOutputs:
    """The agent outputs of the trajectories at ``indices`` (in that order), without calling the agent."""
    idx = np.asarray(indices, np.int64)
    starts, stops = outputs.offsets[idx], outputs.offsets[idx + 1]
    rows = np.concatenate([np.arange(a, b) for a, b in zip(starts, stops)]) if idx.size else np.zeros(0, np.int64)
    offsets = np.zeros(idx.size + 1, np.int64)
    offsets[1:] = np.cumsum(stops - starts)
    return AgentOutputs(observations=outputs.observations[rows], values=outputs.values[rows],
                        probs=outputs.probs[rows], offsets=offsets)


def subset_dataset(dataset, indices: Sequence[int]):
    """A dataset of the trajectories at ``indices``; every other field (env, metadata, checkpoints) kept."""
    return dataclasses.replace(dataset, trajectories=[dataset.trajectories[int(i)] for i in indices],
                               extra=dict(dataset.extra), metadata=dict(dataset.metadata))


def resample_dataset(dataset, indices: Sequence[int]):
    """:func:`subset_dataset` for indices that may repeat (a bootstrap resample): episode ids are
    renumbered 0..m-1 in the order of the original ids (copies of one episode in turn), so they stay
    unique and the ranking's tie rule (lower id first) orders them as the dataset's ids did."""
    trajs = [dataset.trajectories[int(i)] for i in indices]
    original = np.array([t.episode_id for t in trajs], np.int64)
    new_id = np.empty(len(trajs), np.int64)
    new_id[np.lexsort((np.arange(len(trajs)), original))] = np.arange(len(trajs))
    return dataclasses.replace(dataset, trajectories=[dataclasses.replace(t, episode_id=int(e))
                                                      for t, e in zip(trajs, new_id)],
                               extra=dict(dataset.extra), metadata=dict(dataset.metadata))


def _draw_task(shared, task, report) -> list[dict[str, dict[str, float]]]:
    """An executor task: the figures of each draw of ``task`` ((draw, episode indices), ...)."""
    agent, dataset, outputs, est_name, est_params, obs_range, specs, k, aggregate = shared
    env = get_env_spec(dataset.env_id)
    out = []
    for j, (_d, idx) in enumerate(task):
        figures: dict[str, dict[str, float]] = {}

        def add(label: str, values, figures=figures) -> None:
            figures[label] = {f: float(values[f] if isinstance(values, dict) else getattr(values, f)) for f in FIGURES}

        sub = resample_dataset(dataset, idx)
        est = make_q_estimator(est_name, est_params)
        if obs_range is not None:
            est.obs_range = obs_range
        sub_scorer = Scorer(agent, sub, est, outputs=subset_outputs(outputs, idx))
        returns, lengths, ids = sub.returns(), sub.lengths(), np.array([t.episode_id for t in sub.trajectories])
        success = np.array([env.is_success(t.episode_return, t.terminated) for t in sub.trajectories], bool)
        add("chance", chance_figures(returns, lengths, success, k))
        add("oracle", oracle_figures(returns, lengths, success, ids, k, env.shorter_is_better))
        for spec in specs:
            imp = sub_scorer.score_dataset(spec, aggregate=aggregate).importance
            order = rank_order(imp, ids)
            add(spec.label, top_k_figures(returns, lengths, success, order[:k]))
        out.append(figures)
        report(j + 1)
    return out


def full_data_figures(scorer: Scorer, specs: Sequence[MetricSpec], k: int, aggregate: str = "mean") -> dict:
    """The full dataset's own top-k figures (per metric label, and chance, oracle): the points the
    intervals are printed beside."""
    dataset = scorer.dataset
    env = get_env_spec(dataset.env_id)
    returns, lengths = dataset.returns(), dataset.lengths()
    ids = np.array([t.episode_id for t in dataset.trajectories])
    success = np.array([env.is_success(t.episode_return, t.terminated) for t in dataset.trajectories], bool)
    points = {"chance": chance_figures(returns, lengths, success, k).to_dict(),
              "oracle": oracle_figures(returns, lengths, success, ids, k, env.shorter_is_better).to_dict()}
    for spec in specs:
        order = rank_order(scorer.score_dataset(spec, aggregate=aggregate).importance, ids)
        top = top_k_figures(returns, lengths, success, order[:k])
        points[spec.label] = {f: float(getattr(top, f)) for f in FIGURES}
    return points


def bootstrap_intervals(scorer: Scorer, metrics: Sequence | None = None, k: int = 5, draws: int = 20,
                        seed: int = 0, aggregate: str = "mean", progress: ProgressFn | None = None,
                        executor=None) -> Intervals:
    """The top-k figures of every metric over ``draws`` bootstrap resamples of the scorer's dataset (module doc).

    The draws run as chunks on ``executor`` (:mod:`xrl_core.engines.executors`; default: in this process):
    every draw's episodes are drawn here first, in order, so the figures do not depend on the backend.
    """
    draws, seed, k = int(draws), int(seed), int(k)
    if not 1 <= draws <= MAX_DRAWS:
        raise InvalidParameterError(f"--draws must be between 1 and {MAX_DRAWS}; got {draws}")
    if k < 1:
        raise InvalidParameterError(f"k must be at least 1; got {k}")
    dataset = scorer.dataset
    n = len(dataset)
    if n < 2:
        raise InvalidParameterError(f"bootstrap intervals need at least 2 episodes; the dataset has {n}")
    specs = [MetricSpec.parse(m) for m in (metrics if metrics is not None else report_metrics())]
    estimator = scorer.estimator
    rng = np.random.default_rng(seed)
    samples = [(d, np.sort(rng.integers(0, n, size=n))) for d in range(draws)]
    executor = executor if executor is not None else LocalExecutor(workers=1)
    if executor.remote:
        chunks = chunk_count(executor, draws)
    else:  # a process pays off from a few draws per worker
        chunks = executor.slots if draws >= 2 * executor.slots else 1
    tasks = [samples[i::chunks] for i in range(chunks)]
    shared = (scorer.agent, dataset, scorer.outputs, estimator.name, estimator.params,
              getattr(estimator, "obs_range", None), specs, k, aggregate)
    report = None if progress is None else (lambda done, _total: progress(done, draws))
    parts = executor.map(_draw_task, tasks, shared=shared, sizes=[len(t) for t in tasks], progress=report)
    per_draw: list = [None] * draws
    for task, figures in zip(tasks, parts):
        for (d, _), f in zip(task, figures):
            per_draw[d] = f
    values: dict[str, dict[str, list[float]]] = {}
    for figures in per_draw:
        for label, fs in figures.items():
            slot = values.setdefault(label, {f: [] for f in FIGURES})
            for f in FIGURES:
                slot[f].append(fs[f])
    return Intervals(draws=draws, seed=seed, episodes=n, k=min(k, n), values=values,
                     points=full_data_figures(scorer, specs, min(k, n), aggregate))
