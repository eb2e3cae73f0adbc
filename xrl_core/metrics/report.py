"""The paper's tables, reproduced: per metric, what its top-5 trajectories look like.

For every metric on a dataset: the top-5 trajectories' mean length, mean return and success rate
(paper Tables 1 and 2 report the first two), the Spearman rank correlation between I_tau and the
return over the whole dataset, and the trajectory the paper's selection rule picks.
:func:`write_results` writes docs/RESULTS.md beside the paper's numbers.
"""

from __future__ import annotations

import os
import re
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from xrl_core.metrics.importance import DEFAULT_TOP_K, DatasetScores, MetricSpec, Scorer, report_metrics

ProgressFn = Callable[[int, int], None]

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
# Which paper table each of our envs is read against. The paper names LunarLander-v2 (Gym); its
# agents used continuous actions (METHOD.md), and v3 is the same task in Gymnasium 1.x.
PAPER_TABLE_FOR = {"Acrobot-v1": "Acrobot-v1", "LunarLander-v3": "LunarLander-v2",
                   "LunarLanderContinuous-v3": "LunarLander-v2"}
PAPER_TABLE_NAME = {"Acrobot-v1": "Table 1", "LunarLander-v2": "Table 2"}

READING_START = "<!-- reading:start -->"
READING_END = "<!-- reading:end -->"
# Inside the reading: the agents (first 12 hex digits of their sha256) it was written about, e.g.
# <!-- reading:written-for Acrobot-v1=a8dbe65663b3 LunarLander-v3=f209a6a95f84 -->
READING_FOR = re.compile(r"<!-- reading:written-for (.*?) -->")


def spearman(x: np.ndarray, y: np.ndarray) -> float | None:
    """Spearman's rank correlation (average ranks for ties); ``None`` where it is undefined
    (fewer than two trajectories, or either side constant), never NaN."""
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    if len(x) < 2 or np.ptp(x) == 0 or np.ptp(y) == 0:
        return None
    from scipy.stats import rankdata

    rx, ry = rankdata(x), rankdata(y)
    rho = float(np.corrcoef(rx, ry)[0, 1])
    return rho if np.isfinite(rho) else None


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

    def table_json(self) -> dict:
        """The four numbers of ``xrl reproduce --json``."""
        return {"top5_mean_length": self.top5_mean_length, "top5_mean_return": self.top5_mean_return,
                "top5_success_rate": self.top5_success_rate, "spearman": self.spearman}


def metric_row(scores: DatasetScores, k: int = DEFAULT_TOP_K) -> MetricRow:
    top = scores.top(k)
    pick = scores.select(k)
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
    )


def metric_rows(scorer: Scorer, metrics: Sequence | None = None, k: int = DEFAULT_TOP_K,
                aggregate: str = "mean", progress: ProgressFn | None = None) -> dict[str, MetricRow]:
    """One :class:`MetricRow` per metric (default: every metric, and kl per reference), by label."""
    specs = [MetricSpec.parse(m) for m in (metrics if metrics is not None else report_metrics())]
    rows = {}
    for j, spec in enumerate(specs):
        rows[spec.label] = metric_row(scorer.score_dataset(spec, aggregate=aggregate), k)
        if progress is not None:
            progress(j + 1, len(specs))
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

    def metrics_json(self) -> dict:
        return {"metrics": {label: row.table_json() for label, row in self.rows.items()}}


def dataset_facts(dataset) -> dict:
    from xrl_core.envs import get_env_spec

    spec = get_env_spec(dataset.env_id)
    returns, lengths = dataset.returns(), dataset.lengths()
    success = [spec.is_success(t.episode_return, t.terminated) for t in dataset.trajectories]
    return {
        "path": str(dataset.path) if dataset.path else None,
        "episodes": len(dataset),
        "steps": dataset.total_steps,
        "mean_return": float(returns.mean()) if len(returns) else 0.0,
        "max_return": float(returns.max()) if len(returns) else 0.0,
        "mean_length": float(lengths.mean()) if len(lengths) else 0.0,
        "min_length": int(lengths.min()) if len(lengths) else 0,
        "success_rate": float(np.mean(success)) if success else 0.0,
    }


def reproduce(agent, dataset, kind: str = "training", q_estimator: str = "tabular", q_params: Mapping | None = None,
              metrics: Sequence | None = None, k: int = DEFAULT_TOP_K, progress: ProgressFn | None = None) -> ReproduceResult:
    """The table for one agent and dataset."""
    start = time.perf_counter()
    scorer = Scorer(agent, dataset, q_estimator, q_params)
    rows = metric_rows(scorer, metrics, k, progress=progress)
    return ReproduceResult(env_id=dataset.env_id, kind=kind, rows=rows, dataset=dataset_facts(dataset),
                           record=scorer.record(), seconds=time.perf_counter() - start)


# -- docs/RESULTS.md --------------------------------------------------------------------------
def _num(x, digits: int = 1) -> str:
    return "n/a" if x is None else f"{x:.{digits}f}"


def _table(result: ReproduceResult) -> list[str]:
    paper_env = PAPER_TABLE_FOR.get(result.env_id)
    paper = PAPER_TABLES.get(paper_env, {})
    show_paper = result.kind == "training" and bool(paper)
    head = "| metric | top-5 mean length | top-5 mean return | top-5 success | Spearman(I_tau, return) | picked (return, length) |"
    sep = "|---|---:|---:|---:|---:|---|"
    if show_paper:
        head += " paper length | paper return |"
        sep += "---:|---:|"
    lines = [head, sep]
    for label, row in result.rows.items():
        line = (f"| {label} | {row.top5_mean_length:.1f} | {row.top5_mean_return:.1f} | {row.top5_success_rate:.0%} |"
                f" {_num(row.spearman, 2)} | #{row.selected_episode_id} ({row.selected_return:.1f}, {row.selected_length}) |")
        if show_paper:
            p = paper.get(label)
            line += f" {p[0]:.1f} | {p[1]:.2f} |" if p else " — | — |"
        lines.append(line)
    return lines


def _facts_line(result: ReproduceResult) -> str:
    d = result.dataset
    q = result.record.get("q_estimator", {})
    params = q.get("params", {})
    fitted = q.get("fitted_on", {})
    extra = f", {fitted['cells']} cells seen" if "cells" in fitted else ""
    return (f"{d['episodes']} episodes, {d['steps']} steps; mean return {d['mean_return']:.1f} (best {d['max_return']:.1f}),"
            f" mean length {d['mean_length']:.1f} (shortest {d['min_length']}), success rate {d['success_rate']:.0%}."
            f" Q-estimator `{q.get('name')}` ({', '.join(f'{k}={v}' for k, v in params.items())}{extra}).")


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


def results_markdown(results: Sequence[ReproduceResult], command: str, reading: str | None = None) -> str:
    """The whole docs/RESULTS.md text."""
    lines = [
        "# Results: the paper's tables, reproduced",
        "",
        f"Generated by `{command}` from the bundled agents and datasets (assets/). Rerun it to regenerate",
        "this file; the section \"Reading\" is kept across runs, everything else is rewritten.",
        "",
        "Per metric, the five trajectories with the highest trajectory importance I_tau (mean over steps of",
        "dQ(s) * R(s,a)) and their mean length, mean return and success rate, the Spearman rank correlation",
        "of I_tau with the return over the whole dataset, and the trajectory the paper's rule picks (best",
        "outcome among the top 5). The paper's numbers (Table 1: Acrobot-v1; Table 2: LunarLander-v2,",
        "continuous actions) stand beside the during-training tables; the paper reports no frozen-policy",
        "tables and no KL rows. Definitions: docs/METRICS.md.",
        "",
        "## Reading",
        "",
        READING_START,
        (reading or "_No reading written yet._").strip(),
        READING_END,
        "",
    ]
    stale = stale_reading_envs(reading, results)
    if stale:
        lines += [f"> **Stale reading:** the bundled agents of {', '.join(stale)} changed since the reading above was"
                  " written; its numbers refer to the earlier agents and may not match the tables below.", ""]
    for r in results:
        paper_env = PAPER_TABLE_FOR.get(r.env_id)
        title = {"training": "trajectories recorded during training", "frozen": "the frozen (final) policy"}.get(r.kind, r.kind)
        lines += [f"## {r.env_id}: {title}", ""]
        if r.kind == "training" and paper_env in PAPER_TABLES:
            lines += [f"Paper: {PAPER_TABLE_NAME[paper_env]} ({paper_env}).", ""]
        lines += [_facts_line(r), "", *_table(r), ""]
        lines += [f"- {s}" for s in observations(r)]
        lines += ["", f"Computed in {r.seconds:.1f} s. Agent sha256 `{(r.record.get('agent_sha256') or '')[:12]}`,"
                      f" dataset key `{r.record.get('dataset')}`.", ""]
    return "\n".join(lines).rstrip() + "\n"


def stale_reading_envs(reading: str | None, results: Sequence[ReproduceResult]) -> list[str]:
    """Envs whose agent differs from the one the reading says it was written about."""
    m = READING_FOR.search(reading or "")
    if not m:
        return []
    written = dict(part.split("=", 1) for part in m.group(1).split() if "=" in part)
    current = {r.env_id: (r.record.get("agent_sha256") or "")[:12] for r in results}
    return sorted(env for env, sha in written.items() if env in current and current[env] != sha)


def existing_reading(path: Path) -> str | None:
    """The hand-written "Reading" section of an existing RESULTS.md, to keep it across runs."""
    if not path.exists():
        return None
    m = re.search(re.escape(READING_START) + r"\n(.*?)\n" + re.escape(READING_END), path.read_text(), re.S)
    return m.group(1) if m else None


def write_results(results: Sequence[ReproduceResult], path: str | os.PathLike, command: str) -> Path:
    from xrl_core.io import atomic_write_text

    path = Path(path)
    text = results_markdown(results, command, existing_reading(path))
    atomic_write_text(path, text)
    return path


def default_results_path() -> Path:
    return Path(__file__).resolve().parents[2] / "docs" / "RESULTS.md"


def result_to_dict(result: ReproduceResult) -> dict:
    return {"env_id": result.env_id, "kind": result.kind, "dataset": result.dataset, "record": result.record,
            "rows": {k: asdict(v) for k, v in result.rows.items()}, "seconds": result.seconds}
