"""What the dashboard needs on top of the core: tables, plain-language sentences and exports.

Scoring, ranking, the paper's selection rule and the paper's tables live in :mod:`xrl_core.metrics`
(``Scorer``, ``DatasetScores``, ``MetricSpec``, ``report``); counterfactuals in
:mod:`xrl_core.counterfactuals` and :mod:`xrl_core.pipeline`. This module turns their results into
flat records a UI can show or export, without any UI code: the user's metric choice as one
hashable value, ranking rows, per-step rows, the metric comparison, branch tables, sentences for
the guided demo, CSV/JSON bytes and checks on uploaded files.
"""

from __future__ import annotations

import io
import json
import math
import re
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from xrl_core.counterfactuals import equal_tolerance
from xrl_core.envs import EnvSpec, get_env_spec
from xrl_core.errors import DatasetError, InvalidParameterError
from xrl_core.metrics import (
    AGGREGATES,
    DEFAULT_METRIC,
    DEFAULT_TOP_K,
    DatasetScores,
    MetricSpec,
    RankedTrajectory,
    Scorer,
    TrajectoryScore,
    rank_order,
    select_best,
)
from xrl_core.io import to_json_bytes  # noqa: F401  (the one JSON encoder; re-exported for the dashboard)
from xrl_core.progress import ProgressFn
from xrl_core.trajectory import FROZEN_POLICY, Trajectory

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
        from xrl_core.metrics.params import resolve_params
        from xrl_core.metrics.q_estimators import Q_ESTIMATORS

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
    from xrl_core.metrics.radical import RADICALS

    return [term.to_dict() for _, term in RADICALS.items()]


def q_estimator_declarations() -> list[dict]:
    from xrl_core.metrics.q_estimators import Q_ESTIMATORS

    return [{"name": name, "params": [p.to_dict() for p in cls.PARAMS], "doc": (cls.__doc__ or "").strip()}
            for name, cls in Q_ESTIMATORS.items()]


def runnable_q_estimators(algorithm: str, total_steps: int) -> dict[str, str | None]:
    """Per registered Q-estimator, why it cannot run on this agent and dataset (None: it can).

    ``native`` reads a DQN's own Q-network; ``lookahead`` branches every action at every step, so it
    is refused above :data:`LOOKAHEAD_STEP_LIMIT` steps (as :func:`make_scorer` refuses it)."""
    from xrl_core.metrics.q_estimators import Q_ESTIMATORS

    why: dict[str, str | None] = {}
    for name in Q_ESTIMATORS.names():
        reason = None
        if name == "native" and algorithm.upper() != "DQN":
            reason = f"needs a DQN's Q-network; this agent is {algorithm}"
        elif name == "lookahead" and total_steps > LOOKAHEAD_STEP_LIMIT:
            reason = f"takes minutes on {total_steps:,} steps (limit {LOOKAHEAD_STEP_LIMIT:,})"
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


# -- ranking -----------------------------------------------------------------------------------
RANKING_COLUMNS = ("rank", "episode_id", "importance", "return", "length", "success", "outcome",
                   "collected_at_timestep", "source", "seed", "policy", "v_final", "v_final_percentile")
# Bumped when the rows of a stored ranking change shape, so rankings stored before are not used.
RANKING_FORMAT = 2


def _outcome(spec: EnvSpec, t: Trajectory) -> str:
    return spec.outcome(t.terminated, t.truncated, float(t.rewards[-1]) if t.length else 0.0)


def ranking_records(dataset, scores: DatasetScores) -> list[dict]:
    """One flat row per trajectory, most important first, with how it ended, where it came from, and
    |V(o_T)| (``v_final``) with its percentile in the dataset."""
    from xrl_core.metrics.report import v_final_columns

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


def top_k_report(spec: EnvSpec, rows: Sequence[dict], top_k: int) -> dict:
    """From ranking rows alone (no agent): the top-k figures beside chance and oracle, and the
    V(s_final) diagnostics with their warning (``None`` for rows stored without ``v_final``)."""
    from xrl_core.metrics import baselines as B

    returns = np.array([r["return"] for r in rows], np.float64)
    lengths = np.array([r["length"] for r in rows], np.int64)
    success = np.array([r["success"] for r in rows], bool)
    ids = np.array([r["episode_id"] for r in rows], np.int64)
    k = min(int(top_k), len(rows))
    top = np.arange(k)  # rows are sorted by importance
    out = {"top_k": B.top_k_figures(returns, lengths, success, top).to_dict(),
           "baselines": B.baselines(spec, returns, lengths, success, ids, k), "v_final": None}
    if rows and all("v_final" in r for r in rows):
        importance = np.array([r["importance"] for r in rows], np.float64)
        out["v_final"] = B.v_final_diagnostics([r["v_final"] for r in rows], importance, top)
    return out


FIGURE_TITLES = {"success_count": "successes", "mean_return": "mean return", "mean_length": "mean length"}


def top_k_table(report: dict, intervals=None, label: str | None = None) -> list[dict]:
    """One row per top-k figure: the top k's value, chance, oracle, and the 5-95% ranges if computed."""
    base = report["baselines"]
    out = []
    for figure, title in FIGURE_TITLES.items():
        row = {"figure": title, "top_k": report["top_k"][figure], "chance": base["chance"][figure],
               "oracle": base["oracle"][figure]}
        if intervals is not None:
            for name, key in ((label, "top_k_range"), ("chance", "chance_range"), ("oracle", "oracle_range")):
                r = intervals.range_of(name, figure)
                row[key] = None if r is None else f"{r[0]:.1f} – {r[1]:.1f}"
        out.append(row)
    return out


def pick_record(rows: Sequence[dict], top_k: int) -> dict:
    """The row of the trajectory the paper explains: ``select_best`` (best outcome among the top-k) on the rows."""
    ranked = [RankedTrajectory(rank=r["rank"], episode_id=r["episode_id"], importance=r["importance"],
                               episode_return=r["return"], length=r["length"], success=r["success"],
                               collected_at_timestep=r["collected_at_timestep"]) for r in rows]
    chosen = select_best(ranked, int(top_k)).episode_id
    return next(r for r in rows if r["episode_id"] == chosen)


def ranking_cache_key(agent_sha256: str, dataset_content_key: str, choice: MetricChoice) -> str:
    """Everything a ranking depends on: the agent file, the episodes, the metric choice, the xrl version."""
    from xrl_core import __version__
    from xrl_core.cache import content_key

    return content_key("ranking", RANKING_FORMAT, __version__, agent_sha256, dataset_content_key, choice.to_dict())


def stored_ranking(key: str) -> dict | None:
    """A ranking stored by :func:`cached_ranking`, or shipped with the bundled assets, or None.

    ``assets/rankings/`` holds the rankings of the bundled datasets under the default metric,
    made by ``python assets/build.py --rankings``; they are found by the same content key, so a
    changed agent, dataset, metric or xrl version never uses them.
    """
    from xrl_core.assets import assets_root
    from xrl_core.cache import cache_dir, cache_enabled, read_json_entry

    if cache_enabled():
        value = read_json_entry(cache_dir() / "rankings" / f"{key}.json", "rankings", key, valid_ranking)
        if value is not None:
            return value
    shipped = assets_root() / "rankings" / f"{key}.json"
    try:  # shipped files are plain JSON, checked by tests/test_assets.py; here only their shape
        value = json.loads(shipped.read_text())
    except (OSError, ValueError):
        return None
    return value if valid_ranking(value) else None


_RANKING_ROW_KEYS = ("episode_id", "rank", "importance", "return", "length", "success", "collected_at_timestep")


def valid_ranking(value) -> bool:
    """The schema of a stored ranking: ``{"rows": [...], "record": {...}}`` with every row's fields."""
    return (isinstance(value, dict) and isinstance(value.get("rows"), list) and isinstance(value.get("record", {}), dict)
            and all(isinstance(r, dict) and all(k in r for k in _RANKING_ROW_KEYS) for r in value["rows"]))


def ranking_payload(dataset, scores: DatasetScores) -> dict:
    """What :func:`cached_ranking` stores: the ranking rows and how the scores were made."""
    return json.loads(to_json_bytes({"rows": ranking_records(dataset, scores), "record": scores.record}))


def bundled_ranking(agent, dataset, choice: "MetricChoice | None" = None) -> tuple[str, dict]:
    """(key, payload) of a dataset's ranking under ``choice`` (default metric), to ship with the assets."""
    choice = choice or MetricChoice.make()
    scores = score_choice(make_scorer(agent, dataset, choice), choice)
    payload = ranking_payload(dataset, scores)
    payload["record"]["dataset_path"] = None  # a path on the machine that built it means nothing elsewhere
    return ranking_cache_key(agent.sha256, dataset.content_key(), choice), payload


def cached_ranking(key: str, compute: Callable[[], dict]) -> dict:
    """``compute()`` (``{"rows": ranking_records(...), "record": scores.record}``) once per key, on disk.

    Lets a UI show a ranking it computed before without loading the agent again.
    """
    from xrl_core.cache import cached_json

    return cached_json("rankings", key, lambda: json.loads(to_json_bytes(compute())), validate=valid_ranking)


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
        "action": spec.action_names[int(inp.a_t[t])],
        "reward": float(traj.rewards[t]),
        "return_so_far": float(cum[t]),
        "value": float(inp.v_t[t]),
        "delta_q": float(score.delta_q[t]),
        "radical": float(score.radical[t]),
        "importance": float(score.importance[t]),
        "critical_rank": crit.get(t),
    } for t in range(traj.length)]


# -- comparing metrics (the paper's tables) ----------------------------------------------------
@dataclass(eq=False)
class Comparison:
    """Per metric: the paper's table row (ours beside the paper's), and I_tau of every trajectory."""

    rows: list[dict]
    importance: dict[str, np.ndarray] = field(repr=False)  # label -> I_tau in dataset order
    episode_ids: np.ndarray = field(repr=False)
    returns: np.ndarray = field(repr=False)
    lengths: np.ndarray = field(repr=False)
    top_k: int = DEFAULT_TOP_K
    paper_table: str | None = None  # which of the paper's tables the rows are read against
    baselines: dict = field(default_factory=dict)  # chance and oracle of the dataset (baselines.baselines)
    diagnostics: dict = field(default_factory=dict)  # report.v_diagnostics: |V(o_T)|, V along successes

    @property
    def warnings(self) -> dict[str, str]:
        return {row["metric"]: row["warning"] for row in self.rows if row.get("warning")}

    def baseline_rows(self) -> list[dict]:
        """Chance and oracle in the shape of :attr:`rows`, to stand above them in a table."""
        out = []
        for name in ("chance", "oracle"):
            f = self.baselines.get(name)
            if not f:
                continue
            title = "chance (random k)" if name == "chance" else f"oracle (best k by {self.baselines['oracle_by']})"
            out.append({"metric": title, "top_k_mean_length": f["mean_length"], "top_k_mean_return": f["mean_return"],
                        "top_k_success_count": f["success_count"],
                        "top_k_success_rate": f["success_count"] / max(self.baselines["k"], 1)})
        return out

    def picks(self) -> list[dict]:
        """Long form (metric, episode_id, return, length, importance, rank, in_top_k, chosen) for charts."""
        out = []
        for row in self.rows:
            label = row["metric"]
            imp = self.importance[label]
            order = rank_order(imp, self.episode_ids)
            rank = np.empty(len(order), np.int64)
            rank[order] = np.arange(1, len(order) + 1)
            for i in range(len(imp)):
                out.append({"metric": label, "episode_id": int(self.episode_ids[i]), "return": float(self.returns[i]),
                            "length": int(self.lengths[i]), "importance": float(imp[i]), "rank": int(rank[i]),
                            "in_top_k": bool(rank[i] <= self.top_k),
                            "chosen": int(self.episode_ids[i]) == row["chosen_episode"]})
        return out


def compare_metrics(scorer: Scorer, top_k: int = DEFAULT_TOP_K, aggregate: str = "mean",
                    progress: ProgressFn | None = None) -> Comparison:
    """Every metric (kl once per reference) over the scorer's dataset: the paper's top-k table and more."""
    from xrl_core.metrics.baselines import v_final_abs
    from xrl_core.metrics.report import (
        PAPER_TABLES,
        dataset_baselines,
        metric_row,
        v_diagnostics,
    )

    env_id = scorer.dataset.env_id
    paper_env = get_env_spec(env_id).paper_table
    paper = PAPER_TABLES.get(paper_env, {})
    all_scores = scorer.score_metrics(aggregate=aggregate, progress=progress)
    rows, importance = [], {}
    first = None
    v_final = v_final_abs(scorer.outputs)
    for label, scores in all_scores.items():
        first = first or scores
        r = metric_row(scores, top_k, v_final)
        row = {
            "metric": label,
            "top_k_mean_length": r.top5_mean_length,
            "top_k_mean_return": r.top5_mean_return,
            "top_k_success_rate": r.top5_success_rate,
            "top_k_success_count": r.top_k_success_count,
            "spearman_inverse_v_final": r.v_final.get("spearman_inverse"),
            "top_k_in_lowest_v_final": r.v_final.get("top_k_in_lowest"),
            "warning": r.warning,
            "spearman_importance_return": r.spearman,
            "chosen_episode": r.selected_episode_id,
            "chosen_return": r.selected_return,
            "chosen_length": r.selected_length,
            "paper_top5_mean_length": None,
            "paper_top5_mean_return": None,
        }
        if label in paper and top_k == 5:
            row["paper_top5_mean_length"], row["paper_top5_mean_return"] = paper[label]
        rows.append(row)
        importance[label] = scores.importance
    return Comparison(rows, importance, first.episode_ids, first.returns, first.lengths, top_k, paper_env,
                      baselines=dataset_baselines(scorer, top_k), diagnostics=v_diagnostics(scorer))


# -- counterfactuals ---------------------------------------------------------------------------
BRANCH_COLUMNS = ("step", "action_name", "sample", "return", "return_change", "length", "length_change", "outcome",
                  "success", "importance", "compared")


def branch_records(result) -> list[dict]:
    """One row per branch with its change against the original and worse/equal/better by return."""
    orig_r = float(result.original["return"])
    orig_l = int(result.original["length"])
    tol = equal_tolerance(result.config, float(result.original["return"]))
    rows = []
    for b in result.branches:
        diff = b.episode_return - orig_r
        rows.append({
            "step": b.step,
            "action_name": b.action_name,
            "sample": b.sample,
            "return": b.episode_return,
            "return_change": diff,
            "length": b.length,
            "length_change": b.length - orig_l,
            "outcome": b.outcome,
            "success": b.success,
            "importance": b.importance,
            "compared": "equal" if abs(diff) <= tol else ("better" if diff > 0 else "worse"),
        })
    return rows


def distribution_records(result) -> list[dict]:
    """Returns and lengths of the original and every branch, long form, for the paper's Figures 2-4."""
    out = [{"path": "original", "step": None, "action_name": "as the agent played",
            "return": float(result.original["return"]), "length": int(result.original["length"]), "original": True}]
    for b in result.branches:
        out.append({"path": f"step {b.step}: {b.action_name}", "step": b.step, "action_name": b.action_name,
                    "return": b.episode_return, "length": b.length, "original": False})
    return out


def what_if_sentences(result, spec: EnvSpec, step: int) -> list[str]:
    """One plain sentence per branch from ``step``, for readers who do not know RL."""
    orig = float(result.original["return"])
    out = []
    for b in result.branches_at(step):
        diff = b.episode_return - orig
        if abs(diff) <= equal_tolerance(result.config, orig):
            change = "exactly the same score"
        else:
            points = f"{abs(diff):.0f}"
            change = (f"{points} point{'' if points == '1' else 's'} {'more' if diff > 0 else 'fewer'}"
                      " than what really happened")
        out.append(f"Had it chosen **{b.action_name}** instead, the episode would have ended "
                   f"**{b.outcome}** after {b.length} steps with a score of {b.episode_return:.0f}: {change}.")
    return out


def env_story(env_id: str) -> str:
    spec = get_env_spec(env_id)
    return spec.story or spec.description


def pick_sentence(row: dict, n_episodes: int, top_k: int, spec: EnvSpec) -> str:
    return (f"The agent's {n_episodes} recorded episodes were each scored by how decisive their moments were. "
            f"Of the {min(top_k, n_episodes)} most decisive ones, episode {row['episode_id']} went best: it ended "
            f"**{row['outcome']}** after {row['length']} steps with a score of {row['return']:.0f}"
            + (" (a success)." if row["success"] else " (not a success)."))


PICK_RULE = ("We show the episode the paper's rule picks: among the {k} episodes whose moments mattered most"
             " under {metric} (highest mean importance), the one with the best outcome.")


def pick_story(row: dict, report: dict, n_episodes: int, top_k: int, metric: str, spec: EnvSpec) -> list[str]:
    """The guided demo's account of the pick, failure first: the rule, what the pick did, and how
    the top k compare with chance and with the best possible (``report``: :func:`top_k_report`)."""
    k = min(int(top_k), n_episodes)
    top = report["top_k"]
    base = report["baselines"]
    chance, oracle = base["chance"]["success_count"], base["oracle"]["success_count"]
    got = int(round(top["success_count"]))
    ended = (f"episode {row['episode_id']} ended **{row['outcome']}** after {row['length']} steps with a score of"
             f" {row['return']:.0f}")
    rule = PICK_RULE.format(k=k, metric=metric)
    if not row["success"]:
        return [f"**First, what went wrong:** even the best of the {k} episodes {metric} rates most decisive did not"
                f" succeed: {ended}. None of those {k} succeeded, where {k} episodes drawn at random would hold"
                f" {chance:.1f} successes on average and the best {k} hold {oracle:.0f}. On this data {metric} points"
                " at decisive *failures*, not at good behaviour; below we look at what the agent could have done"
                " instead at its most decisive moment. " + rule]
    compare = ("more than" if got > chance + 0.5 else "about as many as" if abs(got - chance) <= 0.5 else "fewer than")
    return [f"Of the agent's {n_episodes} recorded episodes, {ended} (a success). {got} of the {k} episodes {metric}"
            f" rates most decisive succeeded: {compare} {k} random episodes would ({chance:.1f} on average; the best"
            f" {k} hold {oracle:.0f}). " + rule]


# -- exports -----------------------------------------------------------------------------------
def records_csv(records: Sequence[Mapping], columns: Sequence[str] | None = None) -> bytes:
    """CSV bytes of a list of flat dicts (column order from ``columns`` or the first record)."""
    import csv

    buf = io.StringIO()
    cols = list(columns) if columns else (list(records[0]) if records else [])
    writer = csv.DictWriter(buf, fieldnames=cols, extrasaction="ignore", lineterminator="\n")
    writer.writeheader()
    for r in records:
        writer.writerow({k: _csv_value(r.get(k)) for k in cols})
    return buf.getvalue().encode()


def _csv_value(v):
    if v is None:
        return ""
    if isinstance(v, float):
        return repr(v) if math.isfinite(v) else str(v)
    if isinstance(v, (list, tuple, dict)):
        return json.dumps(v)
    return v


def ranking_export(scorer: Scorer, scores: DatasetScores, pick_from: int = DEFAULT_TOP_K, top: int = 0,
                   filters: Mapping | None = None, episodes_before_filter: int | None = None,
                   aggregate: str = "mean", intervals=None) -> dict:
    """The ranking as ``xrl rank --json`` prints it and the dashboard's download holds it: one
    function, so the same selection gives the same bytes (:func:`to_json_bytes`) from both."""
    from xrl_core.metrics.report import ranking_summary, v_final_columns

    dataset = scorer.dataset
    ranked = scores.ranking()
    shown = ranked if top == 0 else ranked[:top]
    pick = scores.select(pick_from)
    v_final = v_final_columns(scores)
    return {
        "env_id": dataset.env_id,
        "dataset": str(dataset.path) if dataset.path else None,
        "episodes": len(dataset),
        "filter": dict(filters) if filters else None,
        "episodes_before_filter": len(dataset) if episodes_before_filter is None else int(episodes_before_filter),
        "trajectories": [{"episode_id": r.episode_id, "importance": r.importance, "return": r.episode_return,
                          "length": r.length, "success": r.success, "rank": r.rank,
                          "collected_at_timestep": r.collected_at_timestep,
                          "v_final_abs": v_final[r.episode_id][0],
                          "v_final_percentile": v_final[r.episode_id][1]} for r in shown],
        "selected": {**pick.to_dict(), "rule": f"best return, then shortest, among the top {pick_from}"},
        "metric": scores.metric.to_dict(),
        "aggregate": aggregate,
        "q_estimator": scorer.estimator.record(),
        **ranking_summary(scorer, scores, pick_from, intervals),
    }


# -- uploads -----------------------------------------------------------------------------------
PARQUET_MAGIC = b"PAR1"


def check_parquet_bytes(name: str, data: bytes) -> None:
    """Refuse anything that is not a Parquet file before it touches a reader (never a pickle)."""
    if not name.lower().endswith(".parquet"):
        raise DatasetError(f"{name!r} is not a .parquet file; datasets are accepted as Parquet only (never pickle),"
                           " as written by `xrl collect`")
    if len(data) < 12 or data[:4] != PARQUET_MAGIC or data[-4:] != PARQUET_MAGIC:
        raise DatasetError(f"{name!r} does not look like a Parquet file (no PAR1 marker); it may be truncated or"
                           " another format. Write datasets with `xrl collect`")


_MD_SPECIAL = re.compile(r"([\\`*_{}\[\]()#+!|<>~$]|:(?=//))")
_CODE_SPAN = re.compile(r"`[^`\n]*`")


def md_escape(text: str) -> str:
    """``text`` with the markdown-active characters escaped: it renders as itself (no links, images, HTML, math)."""
    text = str(text).replace("\n", " ").replace("\r", " ")
    return _MD_SPECIAL.sub(r"\\\1", text).replace("www.", "www\\.")


def safe_markdown(message: str) -> str:
    """A message for a markdown element: `code spans` kept (rendered literally), everything else escaped."""
    out, last = [], 0
    for m in _CODE_SPAN.finditer(message):
        out += [md_escape(message[last:m.start()]), m.group(0)]
        last = m.end()
    out.append(md_escape(message[last:]))
    return "".join(out)


def display_name(name: str, limit: int = 80) -> str:
    """An uploaded file's name as shown to the user: its last path part, printable, at most ``limit`` characters."""
    base = re.split(r"[\\/]", str(name))[-1]
    base = "".join(ch if ch.isprintable() else "?" for ch in base).strip() or "upload"
    return base if len(base) <= limit else base[: limit - 1] + "…"


def check_upload_size(name: str, n_bytes: int, limit_mb: float) -> None:
    if n_bytes > limit_mb * 1024 * 1024:
        raise InvalidParameterError(f"{name!r} is {n_bytes / 1024 / 1024:.1f} MB; the limit here is {limit_mb:g} MB")


def frozen_label(collected_at_timestep: int) -> str:
    return "frozen policy" if collected_at_timestep == FROZEN_POLICY else str(collected_at_timestep)
