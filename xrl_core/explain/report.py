"""The paper's tables, reproduced: per metric, what its top-5 trajectories look like.

For every metric on a dataset: the top-5 trajectories' mean length, mean return and success count
(paper Tables 1 and 2 report the first two), the Spearman rank correlation between I_tau and the
return over the whole dataset, and the trajectory the paper's selection rule picks. Beside them:
chance and oracle (:mod:`xrl_core.metrics.baselines`) with chance's 5-95 % band and P(k random
episodes do at least as well), Holm-adjusted over the table's metrics, bootstrap intervals on request
(:mod:`xrl_core.metrics.intervals`), and the V(s_final) diagnostics.
:func:`write_results` writes docs/RESULTS.md beside the paper's numbers.
"""

from __future__ import annotations

import os
import re
import time
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from xrl_core.metrics import baselines as B
from xrl_core.metrics.baselines import band_text, p_text, spearman  # noqa: F401  (re-exported)
from xrl_core.metrics.importance import (
    DEFAULT_TOP_K,
    DatasetScores,
    MetricSpec,
    Scorer,
    report_metrics,
)
from xrl_core.metrics.intervals import Intervals, bootstrap_intervals
from xrl_core.foundations.progress import ProgressFn
from xrl_core.data.episode_filter import filter_dataset
from xrl_core.data.summary import dataset_summary
from xrl_core.envs.spec import ENVS
from xrl_core.foundations.io import atomic_write_text

# Paper Table 1 (Acrobot-v1) and Table 2 (LunarLander-v2): top-5 (mean length, mean return).
PAPER_TABLES: dict[str, dict[str, tuple[float, float]]] = {
    "Acrobot-v1": {
        "classic": (70.0, -69.0), "naive": (70.0, -69.0), "entropy": (73.2, -72.2),
        "bellman": (70.8, -69.8), "v_norm": (70.0, -69.0), "v_goal": (68.8, -67.8),
    },
    "LunarLander-v2": {
        "classic": (1000.0, 116.87), "bellman": (1000.0, 117.37), "naive": (433.2, 188.12),
        "entropy": (871.0, 121.27), "v_norm": (1000.0, 120.59), "v_goal": (319.2, 207.13),
    },
}


def paper_table_for(env_id: str) -> str | None:
    """The paper table an env is read against (its EnvSpec.paper_table), None for other envs."""
    return ENVS[env_id].paper_table if env_id in ENVS else None

PAPER_TABLE_NAME = {"Acrobot-v1": "Table 1", "LunarLander-v2": "Table 2"}

SIGNIFICANT = 0.05  # the observations name the metrics whose Holm-adjusted P is below this

READING_START = "<!-- reading:start -->"
READING_END = "<!-- reading:end -->"
# Inside the reading: the agents (first 12 hex digits of their sha256) it was written about, e.g.
# <!-- reading:written-for Acrobot-v1=a8dbe65663b3 LunarLander-v3=f209a6a95f84 -->
READING_FOR = re.compile(r"<!-- reading:written-for (.*?) -->")


@dataclass(frozen=True)
class MetricRow:
    """One metric's line of the table."""

    metric: str
    top5_mean_length: float
    top5_mean_return: float
    top5_success_rate: float
    spearman: float | None
    top_k: int
    top_episode_ids: tuple[int, ...]
    selected_episode_id: int
    selected_return: float
    selected_length: int
    top_k_success_count: int = 0
    v_final: dict = field(default_factory=dict)  # baselines.v_final_diagnostics of this ranking
    against_chance: dict = field(default_factory=dict)  # baselines.versus_chance (Holm-adjusted by metric_rows)

    @property
    def warning(self) -> str | None:
        return self.v_final.get("warning")

    def table_json(self) -> dict:
        """One metric's entry of ``xrl reproduce --json`` (intervals are added by the result)."""
        return {"top5_mean_length": self.top5_mean_length, "top5_mean_return": self.top5_mean_return,
                "top5_success_rate": self.top5_success_rate, "spearman": self.spearman, "top_k": self.top_k,
                "top_k_success_count": self.top_k_success_count,
                "spearman_inverse_v_final": self.v_final.get("spearman_inverse"),
                "top_k_in_lowest_v_final": self.v_final.get("top_k_in_lowest"),
                "top_k_v_final_percentiles": self.v_final.get("top_k_percentiles"),
                "against_chance": self.against_chance or None, "warning": self.warning}


def scores_v_final(scores: DatasetScores) -> np.ndarray:
    """|V(o_T)| of every scored trajectory, in dataset order."""
    return np.array([abs(float(s.inputs.v_t[-1])) for s in scores.scores], np.float64)


def metric_row(scores: DatasetScores, k: int = DEFAULT_TOP_K, v_final: np.ndarray | None = None,
               chance: B.ChanceDistribution | None = None) -> MetricRow:
    """One metric's row; with ``chance`` (the dataset's :func:`chance_of`), its top k against chance."""
    top = scores.top(k)
    pick = scores.select(k)
    v_final = scores_v_final(scores) if v_final is None else v_final
    index = {int(e): i for i, e in enumerate(scores.episode_ids)}
    top_idx = [index[r.episode_id] for r in top]
    return MetricRow(
        metric=scores.metric.label,
        top5_mean_length=float(np.mean([r.length for r in top])),
        top5_mean_return=float(np.mean([r.episode_return for r in top])),
        top5_success_rate=float(np.mean([r.success for r in top])),
        spearman=spearman(scores.importance, scores.returns),
        top_k=len(top),
        top_episode_ids=tuple(r.episode_id for r in top),
        selected_episode_id=pick.episode_id,
        selected_return=pick.episode_return,
        selected_length=pick.length,
        top_k_success_count=int(sum(r.success for r in top)),
        v_final=B.v_final_diagnostics(v_final, scores.importance, top_idx),
        against_chance={} if chance is None else B.versus_chance(chance, {
            "success_count": float(sum(r.success for r in top)),
            "mean_return": float(np.mean([r.episode_return for r in top]))}),
    )


def metric_rows(scorer: Scorer, metrics: Sequence | None = None, k: int = DEFAULT_TOP_K,
                aggregate: str = "mean", progress: ProgressFn | None = None,
                chance: B.ChanceDistribution | None = None) -> dict[str, MetricRow]:
    """One :class:`MetricRow` per metric (default: every metric, and kl per reference), by label; each
    against ``chance`` (default: :func:`chance_of` the scorer's dataset, seed 0), Holm-adjusted over the rows."""
    specs = [MetricSpec.parse(m) for m in (metrics if metrics is not None else report_metrics())]
    rows = {}
    v_final = B.v_final_abs(scorer.outputs)
    chance = chance_of(scorer, k) if chance is None else chance
    for j, spec in enumerate(specs):
        rows[spec.label] = metric_row(scorer.score_dataset(spec, aggregate=aggregate), k, v_final, chance)
        if progress is not None:
            progress(j + 1, len(specs))
    B.add_holm({label: row.against_chance for label, row in rows.items()})
    return rows


@dataclass
class ReproduceResult:
    """The table of one dataset, with what it was computed from."""

    env_id: str
    kind: str
    rows: dict[str, MetricRow]
    dataset: dict  # episodes, steps, return/length means, success rate, path
    record: dict = field(repr=False)  # Scorer.record(): agent, dataset key, Q-estimator
    seconds: float = 0.0
    baselines: dict = field(default_factory=dict)  # baselines.baselines(): k, chance, oracle, oracle_by
    diagnostics: dict = field(default_factory=dict)  # V(s_final) and V along successful episodes
    intervals: Intervals | None = None
    filters: dict = field(default_factory=dict)

    @property
    def warnings(self) -> dict[str, str]:
        """Metric label -> the V(s_final) warning, for the metrics that have one."""
        return {label: row.warning for label, row in self.rows.items() if row.warning}

    def metrics_json(self) -> dict:
        """``xrl reproduce --json`` for one dataset."""
        metrics = {}
        for label, row in self.rows.items():
            metrics[label] = row.table_json()
            if self.intervals is not None:
                metrics[label]["intervals"] = self.intervals.ranges(label)
        base = dict(self.baselines)
        if self.intervals is not None:
            base["intervals"] = {name: self.intervals.ranges(name) for name in ("chance", "oracle")}
        return {"metrics": metrics, "baselines": base, "diagnostics": self.diagnostics,
                "intervals": None if self.intervals is None else {
                    k: v for k, v in self.intervals.to_dict().items() if k != "ranges"},
                "filter": self.filters or None, "dataset": self.dataset, "warnings": self.warnings}


def dataset_facts(dataset) -> dict:
    """The few facts a results table states about its dataset, read off :func:`xrl_core.data.summary.dataset_summary`."""
    s = dataset_summary(dataset)
    r, l = s["return"], s["length"]
    return {"path": s["path"], "episodes": s["episodes"], "steps": s["steps"], "mean_return": r.get("mean", 0.0),
            "max_return": r.get("max", 0.0), "mean_length": l.get("mean", 0.0), "min_length": int(l.get("min", 0)),
            "success_rate": s["success_rate"]}


def dataset_arrays(scorer: Scorer) -> dict:
    """Returns, lengths, success flags and episode ids of the scorer's dataset (dataset order)."""
    trajs = scorer.dataset.trajectories
    return {"returns": scorer.dataset.returns(), "lengths": scorer.dataset.lengths(),
            "success": np.array([scorer.spec.is_success(t.episode_return, t.terminated) for t in trajs], bool),
            "episode_ids": np.array([t.episode_id for t in trajs], np.int64),
            "terminated": [bool(t.terminated) for t in trajs]}


def chance_of(scorer: Scorer, k: int = DEFAULT_TOP_K, seed: int = 0) -> B.ChanceDistribution:
    """The figures of k random episodes of the scorer's dataset (:func:`baselines.chance_distribution`)."""
    a = dataset_arrays(scorer)
    return B.chance_distribution(a["returns"], a["lengths"], a["success"], k, seed)


def dataset_baselines(scorer: Scorer, k: int = DEFAULT_TOP_K, seed: int = 0,
                      chance: B.ChanceDistribution | None = None) -> dict:
    """Chance (with its band) and oracle of the scorer's dataset for the top k."""
    a = dataset_arrays(scorer)
    return B.baselines(scorer.spec, a["returns"], a["lengths"], a["success"], a["episode_ids"], k, seed, chance)


def v_diagnostics(scorer: Scorer) -> dict:
    """Dataset-level V diagnostics: |V(o_T)| distribution, v_goal's constant, V along successful episodes."""
    a = dataset_arrays(scorer)
    return {"v_final": B.v_final_summary(B.v_final_abs(scorer.outputs), a["success"]),
            "v_final_reference": scorer.v_final,
            "value_along_successes": B.value_trend(scorer.outputs, a["success"], a["terminated"])}


def ranking_summary(scorer: Scorer, scores: DatasetScores, k: int = DEFAULT_TOP_K,
                    intervals: Intervals | None = None, seed: int = 0) -> dict:
    """What ``xrl rank --json`` says about one ranking beside the list: its top-k figures with
    chance (its band, ``against_chance``: P(k random episodes do at least as well); ``seed`` for the
    Monte-Carlo draws) and oracle, the V(s_final) diagnostics (with the warning), and intervals if given."""
    a = dataset_arrays(scorer)
    ranked = scores.ranking()
    index = {int(e): i for i, e in enumerate(scores.episode_ids)}
    top_idx = [index[r.episode_id] for r in ranked[:k]]
    v_final = scores_v_final(scores)
    top = B.top_k_figures(a["returns"], a["lengths"], a["success"], top_idx)
    chance = B.chance_distribution(a["returns"], a["lengths"], a["success"], k, seed)
    out = {
        "top_k": top.to_dict(),
        "baselines": B.baselines(scorer.spec, a["returns"], a["lengths"], a["success"], a["episode_ids"], k, seed,
                                 chance),
        "against_chance": B.versus_chance(chance, top),
        "v_final": B.v_final_diagnostics(v_final, scores.importance, top_idx),
        "diagnostics": v_diagnostics(scorer),
        "q_coverage": B.dq_coverage(*scores.dq_zero_counts()),
        "intervals": None,
    }
    if intervals is not None:
        label = scores.metric.label
        out["intervals"] = {**{key: v for key, v in intervals.to_dict().items() if key != "ranges"},
                            "top_k": intervals.ranges(label), "top_k_widened": intervals.widened_figures().get(label, []),
                            "chance": intervals.ranges("chance"),
                            "oracle": intervals.ranges("oracle")}
    out["warning"] = out["v_final"]["warning"]
    return out


def v_final_columns(scores: DatasetScores) -> dict[int, tuple[float, float]]:
    """Episode id -> (|V(o_T)|, its percentile in the dataset)."""
    v = scores_v_final(scores)
    pct = B.percentile_in(v)
    return {int(e): (float(x), float(q)) for e, x, q in zip(scores.episode_ids, v, pct)}


def reproduce(agent, dataset, kind: str = "training", q_estimator: str = "tabular", q_params: Mapping | None = None,
              metrics: Sequence | None = None, k: int = DEFAULT_TOP_K, progress: ProgressFn | None = None,
              draws: int = 0, seed: int = 0, filters: Mapping | None = None, executor=None) -> ReproduceResult:
    """The table for one agent and dataset; ``draws`` > 0 adds bootstrap intervals (``seed``, which also
    seeds chance's Monte-Carlo draws), run on ``executor`` (:mod:`xrl_core.engines.executors`; default: local);
    ``filters`` (xrl_core.data.episode_filter) restrict the dataset first."""
    start = time.perf_counter()
    dataset = filter_dataset(dataset, filters or {})
    scorer = Scorer(agent, dataset, q_estimator, q_params, executor=executor)
    specs = [MetricSpec.parse(m) for m in (metrics if metrics is not None else report_metrics())]
    total = len(specs) + max(int(draws), 0)
    chance = chance_of(scorer, k, seed)
    rows = metric_rows(scorer, specs, k, progress=None if progress is None else (lambda j, _n: progress(j, total)),
                       chance=chance)
    intervals = None
    if draws:
        intervals = bootstrap_intervals(
            scorer, specs, k, draws, seed, executor=executor,
            progress=None if progress is None else (lambda j, _n: progress(len(specs) + j, total)))
    return ReproduceResult(env_id=dataset.env_id, kind=kind, rows=rows, dataset=dataset_facts(dataset),
                           record=scorer.record(), seconds=time.perf_counter() - start,
                           baselines=dataset_baselines(scorer, k, seed, chance), diagnostics=v_diagnostics(scorer),
                           intervals=intervals, filters=dict(filters or {}))


# -- docs/RESULTS.md --------------------------------------------------------------------------
def _num(x, digits: int = 1) -> str:
    return "n/a" if x is None else f"{x:.{digits}f}"


def _with_range(value: float, iv: Intervals | None, label: str, figure: str, digits: int = 1,
                widened_mark: str = "\\*") -> str:
    """``value [lo, hi]``: the bootstrap interval, which contains ``value``; ``widened_mark`` after an
    interval widened to reach it."""
    text = f"{value:.{digits}f}"
    r = iv.range_of(label, figure) if iv is not None else None
    if r is None:
        return text
    return text + f" [{r[0]:.{digits}f}, {r[1]:.{digits}f}]" + (widened_mark if iv.widened(label, figure) else "")


def _table(result: ReproduceResult) -> list[str]:
    paper_env = paper_table_for(result.env_id)
    paper = PAPER_TABLES.get(paper_env, {})
    show_paper = result.kind == "training" and bool(paper)
    k = result.baselines.get("k", DEFAULT_TOP_K)
    iv = result.intervals
    rng = " [5-95%]" if iv is not None else ""
    head = (f"| metric | top-{k} mean length{rng} | top-{k} mean return{rng} | top-{k} successes{rng} |"
            f" P(random {k} have as many successes) | P(random {k} have as high a mean return) |"
            f" Spearman(I_tau, return) | Spearman(I_tau, 1/\\|V(s_final)\\|) | top {k} in lowest 5% of \\|V(s_final)\\| |"
            " picked (return, length) |")
    sep = "|---|---:|---:|---:|---:|---:|---:|---:|---:|---|"
    if show_paper:
        head += " paper length | paper return |"
        sep += "---:|---:|"
    lines = [head, sep]
    blank_paper = " | |" if show_paper else ""
    band = result.baselines.get("chance_band") or {}
    f = result.baselines.get("chance")
    if f:  # chance: its expectation and the 5-95 % band of k random episodes (not a bootstrap interval)
        lines.append(f"| _chance_ (random k; band) | {f['mean_length']:.1f} ({band_text(band.get('mean_length'), 'mean_length')}) |"
                     f" {f['mean_return']:.1f} ({band_text(band.get('mean_return'), 'mean_return')}) |"
                     f" {f['success_count']:.2f} ({band_text(band.get('success_count'), 'success_count')}) |"
                     f" | | | | | |{blank_paper}")
    f = result.baselines.get("oracle")
    if f:
        lines.append(f"| _oracle_ (best k by {result.baselines['oracle_by']}) |"
                     f" {_with_range(f['mean_length'], iv, 'oracle', 'mean_length')} |"
                     f" {_with_range(f['mean_return'], iv, 'oracle', 'mean_return')} |"
                     f" {_with_range(f['success_count'], iv, 'oracle', 'success_count', 0)} |"
                     f" | | | | | |{blank_paper}")
    for label, row in result.rows.items():
        low = row.v_final.get("top_k_in_lowest")
        flag = f"**{low}/{row.top_k}** (warning)" if row.warning else (f"{low}/{row.top_k}" if low is not None else "n/a")
        line = (f"| {label} | {_with_range(row.top5_mean_length, iv, label, 'mean_length')} |"
                f" {_with_range(row.top5_mean_return, iv, label, 'mean_return')} |"
                f" {_with_range(row.top_k_success_count, iv, label, 'success_count', 0)} |"
                f" {p_text(row.against_chance.get('success_count'))} | {p_text(row.against_chance.get('mean_return'))} |"
                f" {_num(row.spearman, 2)} | {_num(row.v_final.get('spearman_inverse'), 2)} | {flag} |"
                f" #{row.selected_episode_id} ({row.selected_return:.1f}, {row.selected_length}) |")
        if show_paper:
            p = paper.get(label)
            line += f" {p[0]:.1f} | {p[1]:.2f} |" if p else " — | — |"
        lines.append(line)
    return lines


def _diagnostics_lines(result: ReproduceResult) -> list[str]:
    """The V(s_final) and V-along-successes diagnostics of one dataset, as bullet points."""
    out = []
    d = result.diagnostics
    vf = d.get("v_final", {})
    ref = d.get("v_final_reference", {})
    if vf.get("all"):
        a, succ = vf["all"], vf.get("successful")
        text = f"|V(o_T)| over all episodes: median {a['median']:.3g} (5-95%: {a['p5']:.3g} to {a['p95']:.3g})"
        if succ:
            text += f"; over the {succ['n']} successful ones: median {succ['median']:.3g} ({succ['p5']:.3g} to {succ['p95']:.3g})"
        out.append(text + ".")
    if ref:
        out.append(f"`v_goal:final=median_success` divides by {ref['success_median']:.3g} (median |V(o_T)| over"
                   f" {ref['source']}).")
    trend = d.get("value_along_successes", {})
    if trend.get("episodes"):
        rho = trend["mean_spearman_v_t"]
        out.append(f"V along the {trend['episodes']} successful episodes **{trend['direction'] or 'n/a'}**: mean V(o_0)"
                   f" {trend['mean_v_start']:.1f}, at the last non-terminal step {trend['mean_v_last_nonterminal']:.1f},"
                   f" V(o_T) {trend['mean_v_final']:.1f}; mean Spearman(V(o_t), t) {_num(rho, 2)}.")
    elif trend:
        out.append("No successful episode with 3 or more steps: whether V rises toward the goal is not measured.")
    for label, warning in result.warnings.items():
        out.append(f"**Warning, `{label}`:** {warning}.")
    band = result.baselines.get("chance_band") or {}
    if band:
        how = ("every k-subset" if band.get("mean_method", "").startswith("exact") else
               f"{band['subsets']:,} random k-subsets, seed {band['seed']}")
        out.append(f"Chance band: 5-95% of k episodes drawn at random without replacement (successes: exact"
                   f" hypergeometric; means: {how}); P columns: the probability that k random episodes do at least"
                   f" as well as the metric's top k, Holm-adjusted over the table's metrics in brackets.")
    if result.intervals is not None:
        iv = result.intervals
        out.append(f"Intervals: 5-95% over {iv.draws} bootstrap resamples (seed {iv.seed}) of the dataset's"
                   f" {iv.episodes} episodes with replacement, the Q-estimator refitted on each and every metric ranked"
                   " again; an interval marked * did not reach the full dataset's figure and was widened to it"
                   " (the figure is biased under resampling).")
    return out


def _facts_line(result: ReproduceResult) -> str:
    d = result.dataset
    q = result.record.get("q_estimator", {})
    params = q.get("params", {})
    fitted = q.get("fitted_on", {})
    extra = f", {fitted['cells']} cells seen" if "cells" in fitted else ""
    subset = (f" Filter {', '.join(f'`{a}={b}`' for a, b in result.filters.items())} (the Q-estimator is fitted on"
              " these episodes only)." if result.filters else "")
    return (f"{d['episodes']} episodes, {d['steps']} steps; mean return {d['mean_return']:.1f} (best {d['max_return']:.1f}),"
            f" mean length {d['mean_length']:.1f} (shortest {d['min_length']}), success rate {d['success_rate']:.0%}."
            f" Q-estimator `{q.get('name')}` ({', '.join(f'{k}={v}' for k, v in params.items())}{extra})." + subset)


def observations(result: ReproduceResult) -> list[str]:
    """Plain statements read off the numbers (regenerated with them, so they never go stale)."""
    rows = result.rows
    out = []
    if not rows:
        return out
    d = result.dataset
    best = max(r.top5_mean_return for r in rows.values())
    leaders = [f"`{r.metric}`" for r in rows.values() if r.top5_mean_return == best]
    out.append(f"Highest top-5 mean return: {', '.join(leaders)} ({best:.1f});"
               f" the dataset's mean return is {d['mean_return']:.1f}.")
    if "v_goal" in rows and "classic" in rows:
        vg, cl = rows["v_goal"], rows["classic"]
        verdict = "above" if vg.top5_mean_return > cl.top5_mean_return else (
            "equal to" if vg.top5_mean_return == cl.top5_mean_return else "below")
        out.append(f"`v_goal` top-5: return {vg.top5_mean_return:.1f}, length {vg.top5_mean_length:.1f},"
                   f" success {vg.top5_success_rate:.0%}; `classic`: return {cl.top5_mean_return:.1f},"
                   f" length {cl.top5_mean_length:.1f}, success {cl.top5_success_rate:.0%}; v_goal is {verdict} classic.")
    base = result.baselines
    if "v_goal" in rows and base:
        vg = rows["v_goal"]
        said = B.chance_sentences(vg.against_chance, vg.top_k)
        if said:
            out.append(f"`v_goal`: {said[0]}; oracle {base['oracle']['success_count']:.0f}."
                       + (f" Its {said[1]}; oracle {base['oracle']['mean_return']:.1f}." if len(said) > 1 else ""))
    beats = {figure: [f"`{r.metric}`" for r in rows.values() if (r.against_chance.get(figure) or {}).get("p_holm")
                      is not None and r.against_chance[figure]["p_holm"] < SIGNIFICANT]
             for figure in B.TESTED_FIGURES}
    family = max((r.against_chance.get("holm_family", 0) for r in rows.values()), default=0)
    if family:
        k = next(iter(rows.values())).top_k
        out.append(f"Top {k} against {k} random episodes, P Holm-adjusted over {family} metrics: "
                   + "; ".join(f"{title} {', '.join(names) if names else 'none'} below {SIGNIFICANT:.0%}"
                               for title, names in (("more successes:", beats["success_count"]),
                                                    ("higher mean return:", beats["mean_return"]))) + ".")
    if "v_goal" in rows:
        vg = rows["v_goal"].top5_mean_return
        above = sum(r.top5_mean_return > vg for r in rows.values())
        out.append(f"{above} of the other {len(rows) - 1} metrics have a higher top-5 mean return than `v_goal`.")
    rhos = [(r.metric, r.spearman) for r in rows.values() if r.spearman is not None]
    if rhos:
        hi = max(rhos, key=lambda x: x[1])
        lo = min(rhos, key=lambda x: x[1])
        out.append(f"Spearman(I_tau, return) ranges from {lo[1]:.2f} (`{lo[0]}`) to {hi[1]:.2f} (`{hi[0]}`).")
    return out


SEED_FIGURES = (("mean_length", "top-k mean length", 1), ("mean_return", "top-k mean return", 1),
                ("success_count", "top-k successes", 1), ("spearman", "Spearman(I_tau, return)", 2))


def _row_figures(row: MetricRow) -> dict[str, float | None]:
    return {"mean_length": row.top5_mean_length, "mean_return": row.top5_mean_return,
            "success_count": float(row.top_k_success_count), "spearman": row.spearman}


def seed_summary(results: Sequence[ReproduceResult]) -> dict:
    """Mean and range over training seeds of every top-k figure, per metric and for chance and oracle.

    ``results`` hold one table of the same env and dataset kind per seed (each seed its own agent
    and dataset). Returns ``{"seeds": n, "rows": {name: {figure: (mean, min, max) or None}}}``.
    """
    def summarize(values: list) -> tuple[float, float, float] | None:
        vals = [v for v in values if v is not None]
        return (float(np.mean(vals)), float(np.min(vals)), float(np.max(vals))) if vals else None

    rows: dict[str, dict] = {}
    for name in ("chance", "oracle"):
        per_seed = [r.baselines.get(name) or {} for r in results]
        rows[name] = {fig: summarize([b.get(fig) for b in per_seed]) for fig, _, _ in SEED_FIGURES[:3]}
        rows[name]["spearman"] = None
    labels = [label for label in results[0].rows if all(label in r.rows for r in results)] if results else []
    for label in labels:
        figures = [_row_figures(r.rows[label]) for r in results]
        rows[label] = {fig: summarize([f[fig] for f in figures]) for fig, _, _ in SEED_FIGURES}
    return {"seeds": len(results), "rows": rows}


def seeds_markdown(env_id: str, kind: str, summary: dict, seeds: Sequence[int], evaluations: Sequence) -> list[str]:
    """One across-seeds table: each figure's mean over seeds and, in brackets, its range."""
    title = {"training": "trajectories recorded during training", "frozen": "the frozen (final) policy"}.get(kind, kind)
    lines = [f"### {env_id}: {title}, {summary['seeds']} training seeds ({', '.join(str(s) for s in seeds)})", ""]
    if evaluations:
        lines += ["Final agents' mean return over 20 deterministic episodes on unseen seeds: "
                  + ", ".join(f"seed {s}: {e:.1f}" for s, e in zip(seeds, evaluations)) + ".", ""]
    lines += ["| metric | " + " | ".join(f"{name} mean [min, max]" for _, name, _ in SEED_FIGURES) + " |",
              "|---|" + "---:|" * len(SEED_FIGURES)]
    for name, figures in summary["rows"].items():
        title = {"chance": "_chance_ (random k)", "oracle": "_oracle_ (best k)"}.get(name, name)
        cells = []
        for fig, _, digits in SEED_FIGURES:
            v = figures.get(fig)
            cells.append("" if v is None else f"{v[0]:.{digits}f} [{v[1]:.{digits}f}, {v[2]:.{digits}f}]")
        lines.append(f"| {title} | " + " | ".join(cells) + " |")
    return lines + [""]


def results_markdown(results: Sequence[ReproduceResult], command: str, reading: str | None = None,
                     across_seeds: Sequence[list[str]] = (), kept_seeds: str | None = None) -> str:
    """The whole docs/RESULTS.md text."""
    lines = [
        "# Results: the paper's tables, reproduced",
        "",
        f"Generated by `{command}` from the bundled agents and datasets (assets/). Rerun it to regenerate",
        "this file; the section \"Reading\" is kept across runs, everything else is rewritten.",
        "",
        "Per metric, the five trajectories with the highest trajectory importance I_tau (mean over steps of",
        "dQ(s) * R(s,a)) and their mean length, mean return and number of successes, the Spearman rank",
        "correlation of I_tau with the return over the whole dataset, and the trajectory the paper's rule",
        "picks (best outcome among the top 5). Each table starts with two baselines: _chance_ (k episodes",
        "drawn at random: k x the success rate, the dataset's mean return and length) and _oracle_ (the k",
        "best episodes by return, or by length where shorter is better). The V(s_final) columns show how",
        "much the ranking follows 1/|V(o_T)| and how many of the top 5 lie in the dataset's lowest 5% of",
        "|V(o_T)|. Chance's row gives, in parentheses, the 5-95% band of k random episodes, and the P columns",
        "the probability that k random episodes do at least as well as each metric's top k (Holm-adjusted",
        "over the table's metrics in brackets). Intervals in square brackets, where shown, are 5-95% over",
        "bootstrap resamples of the dataset with the Q-estimator refitted on each (`--draws`); each contains",
        "its own figure. The paper's numbers (Table 1: Acrobot-v1; Table 2:",
        "LunarLander-v2, continuous actions) stand beside the during-training tables; the paper reports no",
        "frozen-policy tables and no KL rows. Definitions: docs/METRICS.md.",
        "",
    ]
    lines += reading_block(reading, stale_reading_envs(reading, results))
    for r in results:
        paper_env = paper_table_for(r.env_id)
        title = {"training": "trajectories recorded during training", "frozen": "the frozen (final) policy"}.get(r.kind, r.kind)
        lines += [f"## {r.env_id}: {title}", ""]
        if r.kind == "training" and paper_env in PAPER_TABLES:
            lines += [f"Paper: {PAPER_TABLE_NAME[paper_env]} ({paper_env}).", ""]
        lines += [_facts_line(r), "", *_table(r), ""]
        lines += [f"- {s}" for s in observations(r)]
        lines += [f"- {s}" for s in _diagnostics_lines(r)]
        lines += ["", f"Computed in {r.seconds:.1f} s. Agent sha256 `{(r.record.get('agent_sha256') or '')[:12]}`,"
                      f" dataset key `{r.record.get('dataset')}`.", ""]
    if across_seeds:
        lines += ["## Across training seeds", "",
                  "The same tables for every training seed of an env (each seed its own agent and datasets, trained"
                  " with the bundled recipe; the bundled files are the first seed): each figure's mean over seeds and"
                  " its range. `xrl reproduce --runs runs/` reads `runs/<env>/seed<S>/` as `python assets/build.py"
                  " --seeds 0,1,2` writes them; those runs are not bundled.", ""]
        for block in across_seeds:
            lines += block
    elif kept_seeds:
        lines += [kept_seeds.rstrip(), ""]
    return "\n".join(lines).rstrip() + "\n"


SEEDS_HEADING = "## Across training seeds"
KEPT_SEEDS_NOTE = ("> **Kept from an earlier run.** This section was written by the last `xrl reproduce --runs` (the"
                   " training runs of the other seeds are not bundled) and was not regenerated with the tables above:"
                   " its figures come from the code of that run, not this one. To regenerate it: `python assets/build.py"
                   " --seeds 0,1,2`, then `xrl reproduce --draws 20 --seed 0 --runs runs`.")


def kept_seed_section(path: str | os.PathLike) -> str | None:
    """The "Across training seeds" section of an existing results page, marked as kept from an earlier run
    (a run without ``--runs`` keeps it rather than dropping what it cannot recompute), or None."""
    path = Path(path)
    if not path.exists():
        return None
    text = path.read_text()
    at = text.find("\n" + SEEDS_HEADING + "\n")
    if at < 0:
        return None
    section = text[at + 1:]
    head, _, body = section.partition("\n")
    body = body.lstrip("\n")
    if not body.startswith("> **Kept from an earlier run.**"):
        body = KEPT_SEEDS_NOTE + "\n\n" + body
    return head + "\n\n" + body


def reading_block(reading: str | None, stale: Sequence[str]) -> list[str]:
    """The hand-written "Reading" section of a generated page (kept across runs between its markers),
    with a warning when the agents it was written about have changed since."""
    lines = ["## Reading", "", READING_START, (reading or "_No reading written yet._").strip(), READING_END, ""]
    if stale:
        lines += [f"> **Stale reading:** the bundled agents of {', '.join(stale)} changed since the reading above was"
                  " written; its numbers refer to the earlier agents and may not match the tables below.", ""]
    return lines


def stale_envs(reading: str | None, agent_sha256: Mapping[str, str]) -> list[str]:
    """Envs whose agent (``{env id: sha256}``) differs from the one the reading says it was written about."""
    m = READING_FOR.search(reading or "")
    if not m:
        return []
    written = dict(part.split("=", 1) for part in m.group(1).split() if "=" in part)
    current = {env: (sha or "")[:12] for env, sha in agent_sha256.items()}
    return sorted(env for env, sha in written.items() if env in current and current[env] != sha)


def stale_reading_envs(reading: str | None, results: Sequence[ReproduceResult]) -> list[str]:
    return stale_envs(reading, {r.env_id: r.record.get("agent_sha256") for r in results})


def existing_reading(path: Path) -> str | None:
    """The hand-written "Reading" section of an existing RESULTS.md, to keep it across runs."""
    if not path.exists():
        return None
    m = re.search(re.escape(READING_START) + r"\n(.*?)\n" + re.escape(READING_END), path.read_text(), re.S)
    return m.group(1) if m else None


def write_results(results: Sequence[ReproduceResult], path: str | os.PathLike, command: str,
                  across_seeds: Sequence[list[str]] = ()) -> Path:
    path = Path(path)
    text = results_markdown(results, command, existing_reading(path), across_seeds,
                            None if across_seeds else kept_seed_section(path))
    atomic_write_text(path, text)
    return path


def default_results_path() -> Path:
    return Path(__file__).resolve().parents[2] / "docs" / "RESULTS.md"


def result_to_dict(result: ReproduceResult) -> dict:
    return {"env_id": result.env_id, "kind": result.kind, "dataset": result.dataset, "record": result.record,
            "rows": {k: asdict(v) for k, v in result.rows.items()}, "seconds": result.seconds}
