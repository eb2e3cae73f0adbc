"""What a top-k figure should be read against, and what drives V-Goal: pure functions over arrays.

- **Chance**: the expected figures of k episodes drawn at random (without replacement) from the
  dataset: k x the success rate successes, the dataset's mean return, its mean length.
- **Oracle**: the figures of the k best episodes by outcome: highest return (ties: shorter, then
  lower episode id), or, where shorter is better (Acrobot), shortest length (ties: higher return,
  then lower id).
- **V(s_final) diagnostics**: each trajectory's |V(o_T)| and its percentile in the dataset,
  Spearman(I_tau, 1/|V(o_T)|), whether the top k all lie in the lowest 5 % of |V(o_T)|, and whether
  V rises or falls along successful episodes (is V a goal proximity here?).

Arrays are in dataset order; ``order`` or ``indices`` pick rows of them.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np

# The guard of v_goal's default denominator: 1/|V(o_T)| uses the same floor, so it stays finite.
V_FINAL_EPS = 1e-3
LOW_V_FINAL_PERCENT = 5.0


@dataclass(frozen=True)
class TopKFigures:
    """The three top-k figures of a group of k episodes (chance gives expected values)."""

    k: int
    success_count: float
    mean_return: float
    mean_length: float

    def to_dict(self) -> dict:
        return asdict(self)


FIGURES = ("success_count", "mean_return", "mean_length")


def average_ranks(x) -> np.ndarray:
    """Ranks 1..n of ``x``, ties given the mean of the ranks they span (scipy's ``rankdata``
    'average', without importing scipy.stats, which costs the dashboard's first page most of a second)."""
    x = np.asarray(x, np.float64)
    order = np.argsort(x, kind="mergesort")
    sorted_x = x[order]
    starts = np.flatnonzero(np.r_[True, sorted_x[1:] != sorted_x[:-1]])
    ends = np.r_[starts[1:], len(x)]  # one past the last index of each run of equal values
    mean_rank = (starts + 1 + ends) / 2.0  # the mean of ranks starts+1 .. ends
    ranks = np.empty(len(x), np.float64)
    ranks[order] = np.repeat(mean_rank, ends - starts)
    return ranks


def spearman(x, y) -> float | None:
    """Spearman's rank correlation (average ranks for ties); ``None`` where it is undefined
    (fewer than two values, or either side constant), never NaN."""
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    if len(x) < 2 or np.ptp(x) == 0 or np.ptp(y) == 0:
        return None
    rx, ry = average_ranks(x), average_ranks(y)
    rho = float(np.corrcoef(rx, ry)[0, 1])
    return rho if np.isfinite(rho) else None


def top_k_figures(returns, lengths, success, indices) -> TopKFigures:
    """Success count, mean return and mean length of the episodes at ``indices``."""
    idx = np.asarray(indices, np.int64)
    if idx.size == 0:
        return TopKFigures(0, 0.0, 0.0, 0.0)
    return TopKFigures(int(idx.size), float(np.sum(np.asarray(success, bool)[idx])),
                       float(np.mean(np.asarray(returns, np.float64)[idx])),
                       float(np.mean(np.asarray(lengths, np.float64)[idx])))


def chance_figures(returns, lengths, success, k: int) -> TopKFigures:
    """Expected figures of k episodes drawn uniformly at random without replacement."""
    n = len(returns)
    k = min(int(k), n)
    if n == 0:
        return TopKFigures(0, 0.0, 0.0, 0.0)
    return TopKFigures(k, float(k * np.mean(np.asarray(success, bool))), float(np.mean(returns)),
                       float(np.mean(np.asarray(lengths, np.float64))))


def oracle_order(returns, lengths, episode_ids, shorter_is_better: bool = False) -> np.ndarray:
    """Indices from best to worst outcome: by return (then shorter), or by length where shorter is better."""
    r = np.asarray(returns, np.float64)
    n = np.asarray(lengths, np.int64)
    ids = np.asarray(episode_ids, np.int64)
    if shorter_is_better:
        return np.lexsort((ids, -r, n))
    return np.lexsort((ids, n, -r))


def oracle_figures(returns, lengths, success, episode_ids, k: int, shorter_is_better: bool = False) -> TopKFigures:
    order = oracle_order(returns, lengths, episode_ids, shorter_is_better)
    return top_k_figures(returns, lengths, success, order[: int(k)])


def baselines(spec, returns, lengths, success, episode_ids, k: int) -> dict:
    """``{"k", "chance", "oracle", "oracle_by"}`` for a dataset, the two as :class:`TopKFigures` dicts."""
    k = min(int(k), len(returns))
    return {
        "k": k,
        "chance": chance_figures(returns, lengths, success, k).to_dict(),
        "oracle": oracle_figures(returns, lengths, success, episode_ids, k, spec.shorter_is_better).to_dict(),
        "oracle_by": "length" if spec.shorter_is_better else "return",
    }


# -- V(s_final) -------------------------------------------------------------------------------------
def percentile_in(values) -> np.ndarray:
    """Each value's percentile in the array: 100 x the share of values at or below it (ties count).

    The smallest of 100 distinct values is at 1 %, the largest at 100 %.
    """
    x = np.asarray(values, np.float64)
    if x.size == 0:
        return np.zeros(0)
    ranks = np.searchsorted(np.sort(x), x, side="right")
    return 100.0 * ranks / x.size


def v_final_abs(outputs) -> np.ndarray:
    """|V(o_T)| of every trajectory of a dataset, from its agent outputs (dataset order)."""
    return np.abs(np.asarray(outputs.values)[np.asarray(outputs.offsets[1:]) - 1])


def v_final_diagnostics(v_final, importance, top_indices, low_percent: float | None = None) -> dict:
    """How much |V(o_T)| drives a ranking.

    - ``spearman_inverse``: Spearman(I_tau, 1 / max(|V(o_T)|, 1e-3)) over the dataset (``None``
      where undefined);
    - ``top_k_percentiles``: the percentile of each top-k trajectory's |V(o_T)| in the dataset;
    - ``top_k_in_lowest``: how many of them lie at or below ``low_percent`` (default 5);
    - ``warning``: a sentence when all of them do (else ``None``).
    """
    low_percent = LOW_V_FINAL_PERCENT if low_percent is None else float(low_percent)
    v = np.abs(np.asarray(v_final, np.float64))
    pct = percentile_in(v)
    top = np.asarray(top_indices, np.int64)
    top_pct = pct[top]
    low = int(np.sum(top_pct <= low_percent))
    warning = None
    if top.size and low == top.size:
        warning = (f"all {top.size} top trajectories lie in the lowest {low_percent:g}% of |V(s_final)|"
                   f" (|V(o_T)| {v[top].min():.3g} to {v[top].max():.3g}, dataset median {np.median(v):.3g}):"
                   " the ranking is driven by the denominator, not by the episodes")
    return {
        "spearman_inverse": spearman(np.asarray(importance, np.float64), 1.0 / np.maximum(v, V_FINAL_EPS)),
        "top_k_v_final": [float(x) for x in v[top]],
        "top_k_percentiles": [float(x) for x in top_pct],
        "top_k_in_lowest": low,
        "low_percent": float(low_percent),
        "warning": warning,
    }


# Above this share of steps with dQ = 0, a ranking says that it rests on the other steps.
DQ_ZERO_WARN_SHARE = 0.5


def dq_coverage(dq_zero_steps: int, steps: int) -> dict:
    """How many steps of the dataset the Q-estimator leaves without a gap between actions.

    dQ = 0 at a step makes I(s, a) = 0 whatever the radical term, so a ranking over data where
    most steps have it rests on the few others: with tabular Q, a cell where the data holds one
    action (``mean_seen``), as in the data of a deterministic policy. ``warning``: a sentence when
    the share is above one half (else ``None``)."""
    share = dq_zero_steps / steps if steps else None
    warning = None
    if share is not None and share > DQ_ZERO_WARN_SHARE:
        warning = (f"dQ is 0 at {share:.0%} of the {steps:,} steps (the Q-estimator gives every action the same"
                   f" value there; with tabular Q, a cell where the data holds one action), so every score rests"
                   f" on the other {1 - share:.0%}: prefer the lookahead Q-estimator, or data with exploration"
                   " (a during-training dataset)")
    return {"steps": int(steps), "dq_zero_steps": int(dq_zero_steps), "dq_zero_share": share, "warning": warning}


def v_final_summary(v_final, success) -> dict:
    """The distribution of |V(o_T)| over the dataset and over its successful episodes."""
    v = np.abs(np.asarray(v_final, np.float64))
    s = np.asarray(success, bool)

    def describe(x: np.ndarray) -> dict | None:
        if x.size == 0:
            return None
        q = np.percentile(x, [5, 50, 95])
        return {"n": int(x.size), "p5": float(q[0]), "median": float(q[1]), "p95": float(q[2])}

    return {"all": describe(v), "successful": describe(v[s])}


def value_trend(outputs, success, terminated: Sequence[bool]) -> dict:
    """Does V rise or fall along successful episodes?

    Over the successful episodes with at least 3 non-terminal observations: the mean Spearman
    correlation of V(o_t) with t over o_0..o_{T-1} (o_T of a terminated episode is left out: the
    critic never learns it; a truncated episode keeps o_T), the mean V(o_0), the mean V of the
    last non-terminal observation, and the mean V(o_T). ``direction`` is ``rises`` when the mean
    correlation is above 0.1, ``falls`` below -0.1, else ``flat``; ``None`` without such episodes.
    """
    values = np.asarray(outputs.values, np.float64)
    offsets = np.asarray(outputs.offsets)
    per_episode = [episode_value_trend(values[offsets[i]:offsets[i + 1]], terminated[i])
                   for i in np.flatnonzero(np.asarray(success, bool))]
    return summarize_value_trend(per_episode)


def episode_value_trend(v: np.ndarray, terminated: bool) -> tuple | None:
    """One successful episode's part of :func:`value_trend`: (Spearman(V(o_t), t) or None, V(o_0),
    V of the last non-terminal observation, V(o_T)), or None with fewer than 3 non-terminal steps."""
    nonterminal = v[:-1] if terminated else v
    if len(nonterminal) < 3:
        return None
    return (spearman(np.arange(len(nonterminal), dtype=np.float64), nonterminal), nonterminal[0], nonterminal[-1], v[-1])


def summarize_value_trend(per_episode: Sequence) -> dict:
    """:func:`value_trend` from the episodes' :func:`episode_value_trend` parts, in dataset order."""
    rhos, start, end, last = [], [], [], []
    for part in per_episode:
        if part is None:
            continue
        rho, first, final_nonterminal, final = part
        if rho is not None:
            rhos.append(rho)
        start.append(first)
        end.append(final_nonterminal)
        last.append(final)
    if not start:
        return {"episodes": 0, "mean_spearman_v_t": None, "mean_v_start": None, "mean_v_last_nonterminal": None,
                "mean_v_final": None, "direction": None}
    mean_rho = float(np.mean(rhos)) if rhos else None
    direction = None if mean_rho is None else ("rises" if mean_rho > 0.1 else "falls" if mean_rho < -0.1 else "flat")
    return {"episodes": len(start), "mean_spearman_v_t": mean_rho, "mean_v_start": float(np.mean(start)),
            "mean_v_last_nonterminal": float(np.mean(end)), "mean_v_final": float(np.mean(last)),
            "direction": direction}
