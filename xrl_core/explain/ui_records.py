"""Flat records a UI shows or exports: ranking rows, top-k figures, per-step rows, branch tables."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from xrl_core.envs.spec import EnvSpec, get_env_spec
from xrl_core.foundations.formatting import fmt_score  # noqa: F401 - the pages write scores as ui_records.fmt_score
from xrl_core.metrics import (
    DatasetScores,
    RankedTrajectory,
    TrajectoryScore,
    select_best,
)
from xrl_core.data.trajectory import FROZEN_POLICY, Trajectory
from xrl_core.explain.report import v_final_columns
from xrl_core.metrics import baselines as B
from xrl_core.metrics.baselines import band_text, p_text

# -- ranking -----------------------------------------------------------------------------------
RANKING_COLUMNS = ("rank", "episode_id", "importance", "return", "length", "success", "outcome",
                   "collected_at_timestep", "source", "seed", "policy", "v_final", "v_final_percentile")


def _outcome(spec: EnvSpec, t: Trajectory) -> str:
    return spec.outcome(t.terminated, t.truncated, float(t.rewards[-1]) if t.length else 0.0)


def ranking_records(dataset, scores: DatasetScores) -> list[dict]:
    """One flat row per trajectory, most important first, with how it ended, where it came from, and
    |V(o_T)| (``v_final``) with its percentile in the dataset."""
    spec = get_env_spec(dataset.env_id)
    by_id = {t.episode_id: t for t in dataset.trajectories}
    v_final = v_final_columns(scores)
    rows = []
    for r in scores.ranking():
        t = by_id[r.episode_id]
        vf, pct = v_final[r.episode_id]
        rows.append({**r.to_dict(), "outcome": _outcome(spec, t), "source": t.source, "seed": t.seed,
                     "policy": t.policy, "v_final": vf, "v_final_percentile": pct})
    return rows


def top_k_report(spec: EnvSpec, rows: Sequence[dict], top_k: int, seed: int = 0) -> dict:
    """From ranking rows alone (no agent): the top-k figures beside chance (with its band and
    ``against_chance``, P(k random episodes do at least as well); ``seed``: its Monte-Carlo draws) and
    oracle, and the V(s_final) diagnostics with their warning (``None`` for rows stored without ``v_final``)."""
    returns = np.array([r["return"] for r in rows], np.float64)
    lengths = np.array([r["length"] for r in rows], np.int64)
    success = np.array([r["success"] for r in rows], bool)
    ids = np.array([r["episode_id"] for r in rows], np.int64)
    k = min(int(top_k), len(rows))
    top = np.arange(k)  # rows are sorted by importance
    figures = B.top_k_figures(returns, lengths, success, top)
    chance = B.chance_distribution(returns, lengths, success, k, seed)
    out = {"top_k": figures.to_dict(), "baselines": B.baselines(spec, returns, lengths, success, ids, k, chance=chance),
           "against_chance": B.versus_chance(chance, figures), "v_final": None}
    if rows and all("v_final" in r for r in rows):
        importance = np.array([r["importance"] for r in rows], np.float64)
        out["v_final"] = B.v_final_diagnostics([r["v_final"] for r in rows], importance, top)
    return out


FIGURE_TITLES = {"success_count": "successes", "mean_return": "mean return", "mean_length": "mean length"}


def top_k_table(report: dict, intervals=None, label: str | None = None) -> list[dict]:
    """One row per top-k figure: the top k's value, chance with its 5-95 % band (``chance_band``), P(k random
    episodes do at least as well) (``p_chance``, "—" for the mean length), oracle, and, if computed, the
    bootstrap intervals of the top k and the oracle (``top_k_range``, ``oracle_range``; "*": widened to
    reach the figure)."""
    base = report["baselines"]
    band = base.get("chance_band") or {}
    versus = report.get("against_chance") or {}
    out = []
    for figure, title in FIGURE_TITLES.items():
        row = {"figure": title, "top_k": report["top_k"][figure], "chance": base["chance"][figure],
               "chance_band": band_text(band.get(figure), figure), "p_chance": p_text(versus.get(figure))
               if figure in versus else "—", "oracle": base["oracle"][figure]}
        if intervals is not None:
            for name, key in ((label, "top_k_range"), ("oracle", "oracle_range")):
                r = intervals.range_of(name, figure)
                row[key] = None if r is None else (f"{r[0]:.1f} – {r[1]:.1f}"
                                                   + ("*" if intervals.widened(name, figure) else ""))
        out.append(row)
    return out


def pick_record(rows: Sequence[dict], top_k: int) -> dict:
    """The row of the trajectory the paper explains: ``select_best`` (best outcome among the top-k) on the rows."""
    ranked = [RankedTrajectory(rank=r["rank"], episode_id=r["episode_id"], importance=r["importance"],
                               episode_return=r["return"], length=r["length"], success=r["success"],
                               collected_at_timestep=r["collected_at_timestep"]) for r in rows]
    chosen = select_best(ranked, int(top_k)).episode_id
    return next(r for r in rows if r["episode_id"] == chosen)


RECORD_LABELS = {
    "env_id": "environment", "agent_sha256": "agent file (sha256)", "dataset": "dataset content key",
    "dataset_path": "dataset file", "q_estimator.name": "Q-estimator", "v_range": "range of V over the dataset",
    "v_final.success_median": "median |V(o_T)| over successes", "v_final.source": "median taken over",
    "v_final.successes": "successful episodes", "action_grid": "action grid",
    "q_estimator.fitted_on.transitions": "Q-table fitted on (transitions)",
    "q_estimator.fitted_on.cells": "Q-table cells visited",
    "q_estimator.fitted_on.seen_cell_actions": "share of (cell, action) pairs seen",
}


def _plain(value) -> str:
    if value is None or value == "" or value == [] or value == {}:
        return "—"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float):
        return f"{value:.4g}"
    if isinstance(value, (list, tuple)):
        return ", ".join(_plain(v) for v in value)
    return str(value)


def record_rows(record: Mapping, prefix: str = "") -> list[dict]:
    """A scoring record (``DatasetScores.record``) as readable (what, value) rows instead of nested JSON:
    nested objects flattened, numbers rounded, lists joined, missing values shown as "—"."""
    rows = []
    for key, value in record.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping) and value:
            rows.extend(record_rows(value, name + "."))
            continue
        label = RECORD_LABELS.get(name) or name.replace("q_estimator.params.", "Q-estimator parameter: ") \
            .replace("q_estimator.", "Q-estimator ").replace("_", " ").replace(".", " · ")
        rows.append({"what": label, "value": _plain(value)})
    return rows


def critical_steps(score: TrajectoryScore, m: int) -> list[int]:
    """The m steps with the highest I(s_t, a_t), most important first."""
    return [int(t) for t in score.critical_steps(m)]


def step_records(traj: Trajectory, score: TrajectoryScore, spec: EnvSpec, critical: Sequence[int] = ()) -> list[dict]:
    """One row per step: action (by name), reward, V, dQ, R, I, and its rank among the critical states."""
    crit = {int(t): i + 1 for i, t in enumerate(critical)}
    inp = score.inputs
    cum = np.cumsum(traj.rewards)
    return [{
        "step": t,
        "action": spec.taken_action_name(traj.actions[t]),  # as taken: a grid point can act otherwise
        "reward": float(traj.rewards[t]),
        "return_so_far": float(cum[t]),
        "value": float(inp.v_t[t]),
        "delta_q": float(score.delta_q[t]),
        "radical": float(score.radical[t]),
        "importance": float(score.importance[t]),
        "critical_rank": crit.get(t),
    } for t in range(traj.length)]


# -- counterfactuals ---------------------------------------------------------------------------
BRANCH_COLUMNS = ("step", "action_name", "note", "sample", "return", "null_return", "return_change", "length",
                  "length_change", "outcome", "success", "importance", "compared", "interval")


def branch_records(result) -> list[dict]:
    """One row per branch: its return beside the null branch's (the agent's own action played on the same
    way; the mean over its samples where sampled), the change against it, and the alternative's verdict
    (worse, equal or "no clear difference", better: by the interval of the alternatives' mean where sampled,
    then ``interval`` is it; else one rollout each, within the near-tie tolerance)."""
    notes = branch_notes(result)
    verdicts = {(c["step"], c["action_index"]): c for c in result.comparisons}
    rows = []
    for b in result.branches:
        c = verdicts[(b.step, b.action_index)]
        null_r, null_l = c["null_return"], float(np.mean([n.length for n in result.nulls_at(b.step)]))
        sampled = c["rule"] == "interval"
        rows.append({
            "step": b.step,
            "action_name": b.action_name,
            "note": notes.get(id(b)),
            "sample": b.sample,
            "return": b.episode_return,
            "null_return": null_r,
            "return_change": b.episode_return - null_r,
            "length": b.length,
            "length_change": b.length - null_l,
            "outcome": b.outcome,
            "success": b.success,
            "importance": b.importance,
            "compared": "no clear difference" if sampled and c["compared"] == "equal" else c["compared"],
            "interval": f"{c['low']:+.1f} .. {c['high']:+.1f}" if sampled else None,
        })
    return rows


def branch_notes(result) -> dict[int, str]:
    """``id(branch) -> note`` for branches whose forced action acts like the agent's own or like another
    alternative's (on a continuous grid distinct points can fire the same engines)."""
    spec = get_env_spec(result.env_id)
    notes: dict[int, str] = {}
    for step in result.branch_steps:
        here = result.branches_at(step)
        for b in here:
            parts = ["does what the agent's own action did"] if getattr(b, "same_as_taken", False) else []
            twins = [o.action_name for o in here
                     if o is not b and o.action_index != b.action_index and spec.same_effect(o.action, b.action)]
            if twins:
                parts.append("acts like " + ", ".join(dict.fromkeys(twins)))
            if parts:
                notes[id(b)] = "; ".join(parts)
    return notes


def distribution_records(result) -> list[dict]:
    """Returns and lengths of the original, every branch and every null branch, long form, for the paper's
    Figures 2-4 (``original`` and ``null`` mark the record and the agent's own actions played on)."""
    out = [{"path": "original", "step": None, "action_name": "as the agent played",
            "return": float(result.original["return"]), "length": int(result.original["length"]), "original": True,
            "null": False}]
    for b in result.nulls:
        out.append({"path": f"step {b.step}: own action, played on" + (f" ({b.sample})" if b.sample else ""),
                    "step": b.step, "action_name": b.action_name, "return": b.episode_return, "length": b.length,
                    "original": False, "null": True})
    for b in result.branches:
        out.append({"path": f"step {b.step}: {b.action_name}" + (f" ({b.sample})" if b.sample else ""),
                    "step": b.step, "action_name": b.action_name, "return": b.episode_return, "length": b.length,
                    "original": False, "null": False})
    return out


def frozen_label(collected_at_timestep: int) -> str:
    return "final agent" if collected_at_timestep == FROZEN_POLICY else str(collected_at_timestep)


def markdown_table(rows: Sequence[Mapping]) -> str:
    """Rows as a Markdown table (escaped), for small tables a page shows without a data grid."""
    if not rows:
        return ""
    cols = list(rows[0])
    def cell(v) -> str:
        text = "—" if v is None else (f"{v:.4g}" if isinstance(v, float) else str(v))
        return text.replace("\\", "\\\\").replace("|", "\\|").replace("\n", " ")
    lines = ["| " + " | ".join(cell(c) for c in cols) + " |", "|" + "---|" * len(cols)]
    lines += ["| " + " | ".join(cell(r.get(c)) for c in cols) + " |" for r in rows]
    return "\n".join(lines)
