"""What a top-k figure should be read against, and what drives V-Goal: pure functions over arrays.

- **Chance**: the expected figures of k episodes drawn at random (without replacement) from the
  dataset: k x the success rate successes, the dataset's mean return, its mean length; and their
  distribution (:class:`ChanceDistribution`): the 5-95 % band of each figure and P(k random
  episodes do at least as well as a ranking's top k), Holm-adjusted where several metrics are compared.
- **Oracle**: the figures of the k best episodes by outcome: highest return (ties: shorter, then
  lower episode id), or, where shorter is better (Acrobot), shortest length (ties: higher return,
  then lower id).
- **V(s_final) diagnostics**: each trajectory's |V(o_T)| and its percentile in the dataset,
  Spearman(I_tau, 1/|V(o_T)|), whether the top k all lie in the lowest 5 % of |V(o_T)|, and whether
  V rises or falls along successful episodes (is V a goal proximity here?).

Arrays are in dataset order; ``order`` or ``indices`` pick rows of them.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field

import numpy as np

from xrl_core.data.summary import format_share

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


def baselines(spec, returns, lengths, success, episode_ids, k: int, seed: int = 0,
              chance: "ChanceDistribution | None" = None) -> dict:
    """``{"k", "chance", "chance_band", "oracle", "oracle_by"}`` for a dataset: chance and oracle as
    :class:`TopKFigures` dicts, ``chance_band`` the 5-95 % band of k random episodes
    (:meth:`ChanceDistribution.to_dict`; ``chance``, if given, is that distribution, else it is drawn with ``seed``)."""
    k = min(int(k), len(returns))
    if chance is None:
        chance = chance_distribution(returns, lengths, success, k, seed)
    return {
        "k": k,
        "chance": chance_figures(returns, lengths, success, k).to_dict(),
        "chance_band": chance.to_dict(),
        "oracle": oracle_figures(returns, lengths, success, episode_ids, k, spec.shorter_is_better).to_dict(),
        "oracle_by": "length" if spec.shorter_is_better else "return",
    }


# -- chance as a distribution -----------------------------------------------------------------------
CHANCE_LOW, CHANCE_HIGH = 5, 95  # percent: the band's tails
CHANCE_DRAWS = 20_000  # Monte-Carlo draws of k episodes where C(n, k) is larger; exact enumeration below
TESTED_FIGURES = ("success_count", "mean_return")  # the figures compared with chance (higher is better)


def hypergeom_weights(n: int, successes: int, k: int) -> tuple[np.ndarray, list[int], int]:
    """The exact distribution of the successes among k of n episodes drawn without replacement, when
    ``successes`` of the n succeed: (support x, integer weights C(s, x) C(n - s, k - x), total C(n, k)).

    P(X = x) = weight / total, in integers (no rounding); scipy.stats.hypergeom(n, s, k) agrees (a test)."""
    n, successes, k = int(n), int(successes), int(k)
    if not 0 <= successes <= n or not 0 <= k <= n:
        raise ValueError(f"need 0 <= successes, k <= n; got n={n}, successes={successes}, k={k}")
    xs = np.arange(max(0, k - (n - successes)), min(k, successes) + 1)
    weights = [math.comb(successes, int(x)) * math.comb(n - successes, k - int(x)) for x in xs]
    return xs.astype(np.float64), weights, math.comb(n, k)


def discrete_band(support, weights, total: int | None = None, expectation: float | None = None,
                  low: int = CHANCE_LOW, high: int = CHANCE_HIGH) -> tuple[float, float]:
    """The central band of a discrete distribution (support sorted ascending, integer weights):
    ``lo`` = the smallest x with P(X <= x) > low %, ``hi`` = the smallest x with P(X <= x) >= high %,
    so that at most low % lies below ``lo`` and at most 100 - high % above ``hi`` (the band holds at
    least high - low % of the draws). Where ``expectation`` falls outside, the band is widened to the
    nearest support point on its side (successes so rare that the band is 0-0 while 0.05 are expected):
    a band printed beside the expectation contains it."""
    xs = np.asarray(support, np.float64)
    cum = np.cumsum(np.asarray(weights, dtype=object))  # Python integers: exact comparisons
    total = int(cum[-1]) if total is None else int(total)
    lo = xs[next(i for i, c in enumerate(cum) if 100 * c > low * total)]
    hi = xs[next(i for i, c in enumerate(cum) if 100 * c >= high * total)]
    if expectation is not None:
        e = float(expectation)
        if e < lo:
            lo = xs[xs <= e + 1e-12 * max(1.0, abs(e))].max()
        if e > hi:
            hi = xs[xs >= e - 1e-12 * max(1.0, abs(e))].min()
    return float(lo), float(hi)


def sample_k_subsets(n: int, k: int, draws: int, rng: np.random.Generator) -> np.ndarray:
    """``draws`` x ``k`` indices, each row k distinct episodes of n drawn uniformly without replacement.

    Where k is small beside n, rows are drawn with replacement and the rows holding a repeat drawn
    again (rejection: each accepted row is uniform over the k-subsets, in order); otherwise each row
    is the k smallest of n uniform keys."""
    if k * k < n:
        out = rng.integers(0, n, size=(draws, k))
        while True:
            s = np.sort(out, axis=1)
            bad = np.flatnonzero((s[:, 1:] == s[:, :-1]).any(axis=1))
            if bad.size == 0:
                return out
            out[bad] = rng.integers(0, n, size=(bad.size, k))
    rows = []
    for start in range(0, draws, 2048):
        keys = rng.random((min(2048, draws - start), n))
        rows.append(np.argpartition(keys, k - 1, axis=1)[:, :k] if k < n else np.tile(np.arange(n), (len(keys), 1)))
    return np.concatenate(rows)


@dataclass(frozen=True)
class ChanceDistribution:
    """The top-k figures of k episodes drawn at random without replacement from one dataset.

    Successes: the exact hypergeometric distribution. Mean return and mean length: every one of the
    C(n, k) k-subsets where C(n, k) <= ``CHANCE_DRAWS`` (``exact``), else ``CHANCE_DRAWS`` subsets
    drawn with ``numpy.random.default_rng(seed)`` (:func:`sample_k_subsets`); ``means`` holds each
    figure's values over them, sorted."""

    k: int
    n: int
    successes: int
    expected: dict  # figure -> its expectation (chance_figures)
    means: dict = field(repr=False)  # "mean_return" / "mean_length" -> sorted values over the subsets
    exact: bool = True
    seed: int = 0

    @property
    def draws(self) -> int:
        return int(len(self.means["mean_return"]))

    def band(self, figure: str) -> tuple[float, float] | None:
        """The 5-95 % band of a figure (:func:`discrete_band`), containing its expectation."""
        if self.k == 0:
            return None
        if figure == "success_count":
            xs, w, total = hypergeom_weights(self.n, self.successes, self.k)
            return discrete_band(xs, w, total, self.expected[figure])
        values, counts = np.unique(self.means[figure], return_counts=True)
        return discrete_band(values, counts.tolist(), expectation=self.expected[figure])

    def p_at_least(self, figure: str, observed: float) -> float | None:
        """P(k random episodes do at least as well as ``observed``: as many successes or more, as high a
        mean return or higher). Successes: the exact upper tail. Mean return: the share of all k-subsets
        (exact), or (1 + the draws at least as high) / (1 + draws) (Monte Carlo: never 0, a valid p-value)."""
        if self.k == 0:
            return None
        x = float(observed)
        if figure == "success_count":
            xs, w, total = hypergeom_weights(self.n, self.successes, self.k)
            return float(sum(wi for xi, wi in zip(xs, w) if xi >= x - 1e-9) / total)
        values = self.means[figure]
        # A mean of the same episodes summed in another order differs in the last bits: at least as high
        # allows for that.
        at_least = int(values.size - np.searchsorted(values, x - 1e-9 * max(1.0, abs(x)), side="left"))
        return at_least / values.size if self.exact else (1 + at_least) / (1 + values.size)

    def to_dict(self) -> dict:
        """``chance_band`` in JSON: each figure's [lo, hi], the percentiles, how it was computed."""
        return {**{f: (None if (b := self.band(f)) is None else list(b)) for f in FIGURES},
                "percentiles": [CHANCE_LOW, CHANCE_HIGH], "success_count_method": "exact hypergeometric",
                "mean_method": "exact: every k-subset" if self.exact else "Monte Carlo",
                "subsets": self.draws, "seed": None if self.exact else self.seed}


def chance_distribution(returns, lengths, success, k: int, seed: int = 0,
                        draws: int = CHANCE_DRAWS) -> ChanceDistribution:
    """The :class:`ChanceDistribution` of a dataset's arrays for k episodes."""
    r = np.asarray(returns, np.float64)
    ln = np.asarray(lengths, np.float64)
    s = np.asarray(success, bool)
    # One order whatever order the caller holds the episodes in (the Overview passes them ranked, the
    # Metric comparison in dataset order): the sampled subsets, and so the band and P, are the same everywhere.
    order = np.lexsort((s, ln, r))
    r, ln, s = r[order], ln[order], s[order]
    n = len(r)
    k = min(int(k), n)
    expected = chance_figures(r, ln, s, k).to_dict()
    if k == 0:
        return ChanceDistribution(0, n, int(s.sum()), expected, {"mean_return": np.zeros(0), "mean_length": np.zeros(0)})
    exact = math.comb(n, k) <= draws
    if exact:
        idx = np.array(list(itertools.combinations(range(n), k)), np.int64).reshape(-1, k)
    else:
        idx = sample_k_subsets(n, k, int(draws), np.random.default_rng(int(seed)))
    means = {"mean_return": np.sort(r[idx].mean(axis=1)), "mean_length": np.sort(ln[idx].mean(axis=1))}
    return ChanceDistribution(k, n, int(s.sum()), expected, means, exact, int(seed))


def holm(p) -> np.ndarray:
    """Holm's step-down adjustment of m p-values (any dependence between the tests).

    Sorted ascending, the i-th smallest (i = 1..m) becomes max over j <= i of (m - j + 1) p_(j), capped
    at 1: [0.01, 0.04, 0.03] -> [0.03, 0.06, 0.06]."""
    p = np.asarray(p, np.float64)
    m = p.size
    if m == 0:
        return p.copy()
    order = np.argsort(p, kind="stable")
    adjusted = np.minimum(1.0, np.maximum.accumulate((m - np.arange(m)) * p[order]))
    out = np.empty(m)
    out[order] = adjusted
    return out


def versus_chance(chance: ChanceDistribution, top: TopKFigures | Mapping) -> dict:
    """A top k against k random episodes, per tested figure: ``{"value", "expected", "band", "p"}``
    (``p``: :meth:`ChanceDistribution.p_at_least`), and ``"p_holm": p``, ``"holm_family": 1`` until
    :func:`add_holm` adjusts a table of them."""
    top = top.to_dict() if isinstance(top, TopKFigures) else top
    out = {}
    for figure in TESTED_FIGURES:
        band = chance.band(figure)
        p = chance.p_at_least(figure, top[figure])
        out[figure] = {"value": float(top[figure]), "expected": float(chance.expected[figure]),
                       "band": None if band is None else list(band), "p": p, "p_holm": p}
    out["holm_family"] = 1
    return out


def add_holm(per_metric: Mapping[str, dict]) -> None:
    """Holm-adjust, in place, the ``p`` of each tested figure over the metrics of one table
    (``{label: versus_chance(...)}``): ``p_holm`` and ``holm_family`` (the number of metrics adjusted over)."""
    labels = [label for label, v in per_metric.items() if v]
    for figure in TESTED_FIGURES:
        have = [label for label in labels if per_metric[label][figure]["p"] is not None]
        for label, q in zip(have, holm([per_metric[label][figure]["p"] for label in have])):
            per_metric[label][figure]["p_holm"] = float(q)
    for label in labels:
        per_metric[label]["holm_family"] = len(labels)


def _count(x: float) -> str:
    return f"{x:.0f}" if float(x).is_integer() else f"{x:.2f}"


def band_text(band, figure: str, digits: int = 1) -> str:
    """Chance's band as printed: ``0-4`` successes, ``-90.9 to -86.6`` for a mean."""
    if not band:
        return "n/a"
    if figure == "success_count":
        return "-".join(_count(b) for b in band)
    return f"{band[0]:.{digits}f} to {band[1]:.{digits}f}"


def p_text(v: dict | None) -> str:
    """P(k random episodes do at least as well), and Holm's adjustment beside it over several metrics."""
    if not v or v.get("p") is None:
        return "n/a"
    return format_share(v["p"]) + (f" (Holm {format_share(v['p_holm'])})" if v.get("p_holm") != v["p"] else "")


def chance_sentences(versus: Mapping, k: int) -> list[str]:
    """Two plain sentences from :func:`versus_chance` (with :func:`add_holm`'s adjustment where
    several metrics were compared), e.g. "1 success in the top 5; 5 random episodes do at least as
    well 88% of the time (chance band 0-4)"."""
    if not versus:
        return []
    m = versus.get("holm_family", 1)

    def tail(v: Mapping, band: str) -> str:
        holm_text = f"; Holm-adjusted over {m} metrics: {format_share(v['p_holm'])}" if m > 1 else ""
        return (f"{k} random episodes do at least as well {format_share(v['p'])} of the time"
                f" (chance band {band}{holm_text})")

    out = []
    s = versus.get("success_count")
    if s and s["p"] is not None:
        n = s["value"]
        out.append(f"{_count(n)} {'success' if n == 1 else 'successes'} in the top {k};"
                   f" {tail(s, '-'.join(_count(b) for b in s['band']))}")
    r = versus.get("mean_return")
    if r and r["p"] is not None:
        lo, hi = r["band"]
        out.append(f"top-{k} mean return {r['value']:.1f}; {tail(r, f'{lo:.1f} to {hi:.1f}')}")
    return out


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
