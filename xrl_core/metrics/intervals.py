"""Half-sample intervals of the top-k figures: how much of a table is the luck of one dataset.

What is resampled, exactly, in each of N draws (``numpy.random.default_rng(seed)``, draws in order):

1. floor(n/2) of the dataset's n episodes, drawn without replacement (whole episodes);
2. the Q-estimator is refitted on that half alone (for ``tabular``: observation ranges from the
   half's percentiles, a new table from the half's transitions), and the dataset-level constants
   are recomputed from the half (V range for ``v_norm``, median |V(o_T)| of successes for
   ``v_goal:final=median_success``);
3. every metric ranks the half, and its top-k figures (success count, mean return, mean length)
   are recorded, as are the half's chance and oracle figures.

The agent's V(o) and pi(.|o) depend on the observation only, so they are computed once for all
observations and reused (not resampled). The 5-95 % range of each figure over the N draws is
reported (``numpy.percentile``, linear interpolation). Same seed, same numbers.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from xrl_core.errors import InvalidParameterError
from xrl_core.metrics.agent_outputs import AgentOutputs
from xrl_core.metrics.baselines import FIGURES, baselines, top_k_figures
from xrl_core.metrics.importance import MetricSpec, Scorer, rank_order, report_metrics
from xrl_core.metrics.q_estimators import make_q_estimator
from xrl_core.progress import ProgressFn

LOW, HIGH = 5.0, 95.0
MAX_DRAWS = 10_000


@dataclass
class Intervals:
    """Per metric label (and ``chance``, ``oracle``) and figure: the values over the draws."""

    draws: int
    seed: int
    half: int  # episodes per draw
    k: int
    values: dict[str, dict[str, list[float]]] = field(repr=False)

    def range_of(self, label: str, figure: str) -> tuple[float, float] | None:
        xs = self.values.get(label, {}).get(figure)
        if not xs:
            return None
        lo, hi = np.percentile(np.asarray(xs, np.float64), [LOW, HIGH])
        return float(lo), float(hi)

    def ranges(self, label: str) -> dict[str, list[float]]:
        """``{figure: [p5, p95]}`` for one metric label (or ``chance``, ``oracle``)."""
        out = {}
        for figure in FIGURES:
            r = self.range_of(label, figure)
            if r is not None:
                out[figure] = list(r)
        return out

    def to_dict(self) -> dict:
        return {"draws": self.draws, "seed": self.seed, "episodes_per_draw": self.half, "k": self.k,
                "percentiles": [LOW, HIGH],
                "resampled": "half of the episodes without replacement per draw; Q-estimator refitted on the half;"
                             " agent V and pi reused",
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
    import dataclasses

    return dataclasses.replace(dataset, trajectories=[dataset.trajectories[int(i)] for i in indices],
                               extra=dict(dataset.extra), metadata=dict(dataset.metadata))


def _draw_task(shared, task, report) -> list[dict[str, dict[str, float]]]:
    """An executor task: the figures of each draw of ``task`` ((draw, episode indices), ...)."""
    from xrl_core.envs import get_env_spec

    agent, dataset, outputs, est_name, est_params, obs_range, specs, k, aggregate = shared
    env = get_env_spec(dataset.env_id)
    out = []
    for j, (_d, idx) in enumerate(task):
        figures: dict[str, dict[str, float]] = {}

        def add(label: str, values, figures=figures) -> None:
            figures[label] = {f: float(values[f] if isinstance(values, dict) else getattr(values, f)) for f in FIGURES}

        sub = subset_dataset(dataset, idx)
        est = make_q_estimator(est_name, est_params)
        if obs_range is not None:
            est.obs_range = obs_range
        sub_scorer = Scorer(agent, sub, est, outputs=subset_outputs(outputs, idx))
        returns, lengths, ids = sub.returns(), sub.lengths(), np.array([t.episode_id for t in sub.trajectories])
        success = np.array([env.is_success(t.episode_return, t.terminated) for t in sub.trajectories], bool)
        base = baselines(env, returns, lengths, success, ids, k)
        add("chance", base["chance"])
        add("oracle", base["oracle"])
        for spec in specs:
            imp = sub_scorer.score_dataset(spec, aggregate=aggregate).importance
            order = rank_order(imp, ids)
            add(spec.label, top_k_figures(returns, lengths, success, order[:k]))
        out.append(figures)
        report(j + 1)
    return out


def half_sample_intervals(scorer: Scorer, metrics: Sequence | None = None, k: int = 5, draws: int = 20,
                          seed: int = 0, aggregate: str = "mean", progress: ProgressFn | None = None,
                          executor=None) -> Intervals:
    """The top-k figures of every metric over ``draws`` half-samples of the scorer's dataset (module doc).

    The draws run as chunks on ``executor`` (:mod:`xrl_core.executors`; default: in this process):
    every draw's episodes are drawn here first, in order, so the figures do not depend on the backend.
    """
    from xrl_core.executors import LocalExecutor, chunk_count

    draws, seed, k = int(draws), int(seed), int(k)
    if not 1 <= draws <= MAX_DRAWS:
        raise InvalidParameterError(f"--draws must be between 1 and {MAX_DRAWS}; got {draws}")
    if k < 1:
        raise InvalidParameterError(f"k must be at least 1; got {k}")
    dataset = scorer.dataset
    n = len(dataset)
    half = n // 2
    if half < 1:
        raise InvalidParameterError(f"half-sample intervals need at least 2 episodes; the dataset has {n}")
    specs = [MetricSpec.parse(m) for m in (metrics if metrics is not None else report_metrics())]
    estimator = scorer.estimator
    rng = np.random.default_rng(seed)
    samples = [(d, np.sort(rng.choice(n, size=half, replace=False))) for d in range(draws)]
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
    return Intervals(draws=draws, seed=seed, half=half, k=min(k, half), values=values)
