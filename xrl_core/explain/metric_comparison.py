"""Every metric side by side on one dataset: the paper's tables as records, with baselines."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from xrl_core.envs.spec import get_env_spec
from xrl_core.explain.report import PAPER_TABLES, chance_of, dataset_baselines, metric_row, v_diagnostics
from xrl_core.foundations.progress import ProgressFn
from xrl_core.metrics import DEFAULT_TOP_K, Scorer, rank_order
from xrl_core.metrics.baselines import add_holm, p_text, v_final_abs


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
    """Every metric (kl once per reference) over the scorer's dataset: the paper's top-k table and more,
    each metric's top k against chance (``against_chance``; ``p_successes``, ``p_return`` as text),
    Holm-adjusted over the metrics."""
    env_id = scorer.dataset.env_id
    paper_env = get_env_spec(env_id).paper_table
    paper = PAPER_TABLES.get(paper_env, {})
    all_scores = scorer.score_metrics(aggregate=aggregate, progress=progress)
    rows, importance = [], {}
    first = None
    v_final = v_final_abs(scorer.outputs)
    chance = chance_of(scorer, top_k)
    for label, scores in all_scores.items():
        first = first or scores
        r = metric_row(scores, top_k, v_final, chance)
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
            "against_chance": r.against_chance,
        }
        if label in paper and top_k == 5:
            row["paper_top5_mean_length"], row["paper_top5_mean_return"] = paper[label]
        rows.append(row)
        importance[label] = scores.importance
    add_holm({row["metric"]: row["against_chance"] for row in rows})
    for row in rows:
        row["p_successes"] = p_text(row["against_chance"].get("success_count"))
        row["p_return"] = p_text(row["against_chance"].get("mean_return"))
    return Comparison(rows, importance, first.episode_ids, first.returns, first.lengths, top_k, paper_env,
                      baselines=dataset_baselines(scorer, top_k, chance=chance), diagnostics=v_diagnostics(scorer))
