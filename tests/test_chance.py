"""Top-k against chance as a distribution: the band of k random episodes, P(they do at least as well),
Holm's adjustment, and the rule that every interval printed beside a figure contains it.

Known answers on hand-made inputs first; then the tables, CLI text and dashboard records on fakes.
"""

from __future__ import annotations

import itertools
import math
import re
from dataclasses import replace

import numpy as np
import pytest
from _metrics_fakes import FakeAgent, make_traj

from xrl_core.data.dataset import Dataset
from xrl_core.metrics import baselines as B


# -- successes: the exact hypergeometric ------------------------------------------------------------
def test_hypergeometric_band_and_tail_on_small_known_answers():
    # 4 episodes, 2 succeed, k = 2: P(0, 1, 2 successes) = 1/6, 4/6, 1/6
    xs, w, total = B.hypergeom_weights(4, 2, 2)
    assert xs.tolist() == [0, 1, 2] and w == [1, 4, 1] and total == 6
    d = B.chance_distribution(np.zeros(4), np.ones(4), [True, True, False, False], 2)
    assert d.band("success_count") == (0.0, 2.0)  # P(X <= 1) = 5/6 < 95 %
    assert d.p_at_least("success_count", 0) == 1.0
    assert d.p_at_least("success_count", 1) == pytest.approx(5 / 6)
    assert d.p_at_least("success_count", 2) == pytest.approx(1 / 6)
    # 10 episodes, 1 succeeds, k = 2: P(X = 1) = 9/45 = 0.2
    d = B.chance_distribution(np.zeros(10), np.ones(10), [True] + [False] * 9, 2)
    assert d.band("success_count") == (0.0, 1.0) and d.p_at_least("success_count", 1) == pytest.approx(0.2)
    # 20 episodes, 7 succeed, k = 5 (chance 1.75): P(X <= 3) = 0.9687 >= 95 %, P(X <= 0) = 0.083 > 5 %
    d = B.chance_distribution(np.zeros(20), np.ones(20), [True] * 7 + [False] * 13, 5)
    assert d.band("success_count") == (0.0, 3.0)
    assert d.p_at_least("success_count", 1) == pytest.approx(1 - math.comb(13, 5) / math.comb(20, 5))


def test_the_band_of_a_dataset_of_all_successes_is_k_to_k():
    d = B.chance_distribution(np.arange(10.0), np.ones(10), np.ones(10, bool), 5)
    assert d.band("success_count") == (5.0, 5.0) and d.p_at_least("success_count", 5) == 1.0
    none = B.chance_distribution(np.arange(10.0), np.ones(10), np.zeros(10, bool), 5)
    assert none.band("success_count") == (0.0, 0.0) and none.p_at_least("success_count", 1) == 0.0


def test_a_band_of_rare_successes_is_widened_to_hold_the_expectation():
    # 200 episodes, 2 succeed, k = 5: P(X >= 1) = 0.0495, so the central band alone is 0-0 while 0.05 are
    # expected; the band printed beside the expectation reaches 1.
    xs, w, total = B.hypergeom_weights(200, 2, 5)
    assert B.discrete_band(xs, w, total) == (0.0, 0.0)
    d = B.chance_distribution(np.zeros(200), np.ones(200), [True, True] + [False] * 198, 5)
    assert d.expected["success_count"] == pytest.approx(0.05)
    assert d.band("success_count") == (0.0, 1.0)


def test_the_hypergeometric_agrees_with_scipy():
    from scipy.stats import hypergeom

    rng = np.random.default_rng(0)
    for _ in range(40):
        n = int(rng.integers(1, 120))
        s, k = int(rng.integers(0, n + 1)), int(rng.integers(1, n + 1))
        xs, w, total = B.hypergeom_weights(n, s, k)
        h = hypergeom(n, s, k)
        np.testing.assert_allclose(np.array(w, float) / total, h.pmf(xs), rtol=1e-9, atol=1e-300)
        success = np.arange(n) < s
        d = B.chance_distribution(np.zeros(n), np.ones(n), success, k)
        for x in range(k + 1):
            assert d.p_at_least("success_count", x) == pytest.approx(h.sf(x - 1), abs=1e-12)
        lo, hi = d.band("success_count")
        e = k * s / n
        if lo <= e <= hi and B.discrete_band(xs, w, total) == (lo, hi):  # not widened: the plain quantiles
            assert lo == h.ppf(0.05 + 1e-12) and hi == h.ppf(0.95 - 1e-12)


# -- the mean return: every k-subset, or seeded Monte Carlo -------------------------------------------
def test_mean_return_band_and_tail_over_every_k_subset():
    d = B.chance_distribution([0.0, 1.0, 2.0, 3.0], np.ones(4), np.zeros(4, bool), 2)
    # the 6 pairs' means: 0.5, 1, 1.5, 1.5, 2, 2.5
    assert d.exact and d.draws == 6
    assert d.band("mean_return") == (0.5, 2.5)
    assert d.p_at_least("mean_return", 2.0) == pytest.approx(2 / 6)
    assert d.p_at_least("mean_return", 2.5) == pytest.approx(1 / 6)
    assert d.p_at_least("mean_return", 2.6) == 0.0
    # the same episodes' mean computed in another order counts as at least as high
    assert d.p_at_least("mean_return", np.mean([3.0, 2.0]) + 1e-14) == pytest.approx(1 / 6)
    assert d.to_dict()["mean_method"].startswith("exact") and d.to_dict()["seed"] is None


def test_monte_carlo_mean_return_is_seeded_and_close_to_the_exact_tail():
    rng = np.random.default_rng(5)
    returns = rng.normal(0, 100, 40)
    k = 4  # C(40, 4) = 91,390 subsets: more than the draws, so Monte Carlo
    a = B.chance_distribution(returns, np.ones(40), np.zeros(40, bool), k, seed=3)
    b = B.chance_distribution(returns, np.ones(40), np.zeros(40, bool), k, seed=3)
    c = B.chance_distribution(returns, np.ones(40), np.zeros(40, bool), k, seed=4)
    assert not a.exact and a.draws == B.CHANCE_DRAWS
    np.testing.assert_array_equal(a.means["mean_return"], b.means["mean_return"])
    assert not np.array_equal(a.means["mean_return"], c.means["mean_return"])
    means = np.array([returns[list(s)].mean() for s in itertools.combinations(range(40), k)])
    for observed in (0.0, 50.0, 90.0):
        exact = np.mean(means >= observed)
        assert a.p_at_least("mean_return", observed) == pytest.approx(exact, abs=0.01)
    assert a.p_at_least("mean_return", 1e9) == pytest.approx(1 / (1 + B.CHANCE_DRAWS))  # never 0
    lo, hi = a.band("mean_return")
    assert np.mean(means < lo) <= 0.06 and np.mean(means > hi) <= 0.06


@pytest.mark.parametrize("n,k", [(100, 5), (12, 5), (6, 6)])
def test_random_k_subsets_hold_k_distinct_episodes_drawn_evenly(n, k):
    idx = B.sample_k_subsets(n, k, 4000, np.random.default_rng(0))
    assert idx.shape == (4000, k)
    assert all(len(set(row)) == k for row in idx.tolist())
    counts = np.bincount(idx.ravel(), minlength=n) / 4000
    np.testing.assert_allclose(counts, k / n, atol=0.05 if k < n else 0)


# -- Holm ---------------------------------------------------------------------------------------
def test_holm_known_answers():
    np.testing.assert_allclose(B.holm([0.01, 0.04, 0.03]), [0.03, 0.06, 0.06])
    np.testing.assert_allclose(B.holm([0.5, 0.6]), [1.0, 1.0])  # capped at 1
    np.testing.assert_allclose(B.holm([0.2]), [0.2])
    np.testing.assert_allclose(B.holm([0.04, 0.01, 0.04, 0.5]), [0.12, 0.04, 0.12, 0.5])
    assert B.holm([]).size == 0


def test_add_holm_adjusts_each_figure_over_the_metrics():
    d = B.chance_distribution(np.arange(20.0), np.ones(20), np.arange(20) < 7, 5)
    table = {m: B.versus_chance(d, {"success_count": s, "mean_return": r})
             for m, s, r in (("a", 3, 15.0), ("b", 1, 12.0), ("c", 0, 5.0))}
    raw = {m: (v["success_count"]["p"], v["mean_return"]["p"]) for m, v in table.items()}
    assert table["a"]["holm_family"] == 1 and table["a"]["success_count"]["p_holm"] == raw["a"][0]
    B.add_holm(table)
    for j, figure in enumerate(B.TESTED_FIGURES):
        expected = B.holm([raw[m][j] for m in "abc"])
        assert [table[m][figure]["p_holm"] for m in "abc"] == pytest.approx(expected.tolist())
    assert {v["holm_family"] for v in table.values()} == {3}


def test_the_chance_sentences():
    d = B.chance_distribution(np.arange(20.0), np.ones(20), np.arange(20) < 7, 5)
    v = B.versus_chance(d, {"success_count": 1, "mean_return": 15.0})
    p_one = 1 - math.comb(13, 5) / math.comb(20, 5)  # 0.917
    assert B.chance_sentences(v, 5) == [
        "1 success in the top 5; 5 random episodes do at least as well 92% of the time (chance band 0-3)",
        "top-5 mean return 15.0; 5 random episodes do at least as well 1% of the time (chance band 5.8 to 13.2)"]
    assert v["success_count"]["p"] == pytest.approx(p_one)
    B.add_holm({"a": v, "b": B.versus_chance(d, {"success_count": 0, "mean_return": 9.0})})
    assert B.chance_sentences(v, 5)[0].endswith("(chance band 0-3; Holm-adjusted over 2 metrics: 100%)")


def test_the_fidelity_ranking_carries_the_chance_band_and_tails():
    from xrl_core.explain import fidelity

    importance = np.array([5.0, 4.0, 3.0, 2.0, 1.0])
    returns = np.array([-10.0, 250.0, 220.0, 300.0, 0.0])
    b = fidelity.ranking_baselines(importance, returns, np.array([100, 200, 300, 150, 90]), returns >= 200,
                                   np.arange(5), 2, shorter_is_better=False)
    # top 2 by importance: -10 and 250, one success of 3 in 5 episodes; P(X >= 1) = 1 - C(2, 2) / C(5, 2)
    s, r = b["against_chance"]["success_count"], b["against_chance"]["mean_return"]
    assert s["value"] == 1 and s["p"] == pytest.approx(0.9) and s["band"] == [0.0, 2.0]
    # mean return 120: 7 of the 10 pairs' means are at least that high
    assert r["value"] == pytest.approx(120.0) and r["p"] == pytest.approx(0.7)
    assert b["chance_band"]["success_count"] == [0.0, 2.0] and b["chance_band"]["mean_method"].startswith("exact")


# -- an interval printed beside a figure contains it ------------------------------------------------
def _dataset(n: int = 14) -> Dataset:
    rng = np.random.default_rng(2)
    trajs = []
    for i in range(n):
        T = 3 + i % 4
        rewards = np.full(T, 250.0 / T) if i % 3 == 0 else rng.normal(0, 10, T)
        trajs.append(make_traj(i, rng.uniform(-1, 1, T + 1), rng.integers(0, 4, T), rewards, terminated=True,
                               obs_dim=8, collected_at_timestep=1000 * i))
    return Dataset(env_id="LunarLander-v3", trajectories=trajs, kind="training")


NUMBER = r"-?\d+(?:\.\d+)?"
# "x [lo, hi]", "x [lo,hi]", "x [bootstrap 5-95%: lo to hi]", "x (lo to hi)", "x (a-b)", "x, band lo to hi"
PRINTED = [re.compile(rf"({NUMBER})\s*\[(?:bootstrap 5-95%: )?({NUMBER}),? (?:to )?({NUMBER})\*?\]"),
           re.compile(rf"({NUMBER})\s*\[({NUMBER}),({NUMBER})\]\*?"),
           re.compile(rf"({NUMBER}) \(({NUMBER}) to ({NUMBER})\)"),
           re.compile(rf"({NUMBER}) \((\d+)-(\d+)\)"),
           re.compile(rf"({NUMBER}), band ({NUMBER})(?: to |-)({NUMBER})")]


def _printed_intervals(text: str) -> list[tuple[float, float, float]]:
    found = []
    for pattern in PRINTED:
        found += [tuple(float(x) for x in m.groups()) for m in pattern.finditer(text.replace("\\*", "*"))]
    return found


def _reproduced_with_missed_points():
    """A table whose bootstrap draws all miss the full dataset's figures (the draws are replaced by
    values 10 above each figure), and whose chance band of rare successes needs widening."""
    from xrl_core.explain.report import reproduce

    ds = _dataset(120)
    # one landing among 120 episodes, k = 5: P(any in 5 random) = 5/120 < 5 %, so the band alone is 0-0
    # around 0.04 and is widened to 0-1
    trajs = [t if i == 0 else replace(t, rewards=np.minimum(t.rewards, 10.0)) for i, t in enumerate(ds.trajectories)]
    ds = replace(ds, trajectories=trajs)
    result = reproduce(FakeAgent("LunarLander-v3"), ds, metrics=["classic", "v_goal", "naive"], k=5, draws=3, seed=1)
    iv = result.intervals
    for label, figures in iv.points.items():
        for figure, point in figures.items():
            iv.values[label][figure] = [point + 10.0] * iv.draws
    return result


def test_every_interval_printed_beside_a_figure_contains_it(capsys):
    from xrl_core.explain import ui_records
    from xrl_core.cli.analysis import _print_result, summary_lines
    from xrl_core.explain.report import _table

    result = _reproduced_with_missed_points()
    iv = result.intervals
    assert all(iv.widened(label, f) for label in iv.points for f in B.FIGURES)  # every draw missed
    table = "\n".join(_table(result))
    _print_result(result)
    cli = capsys.readouterr().out
    summary = {"top_k": {"success_count": float(result.rows["classic"].top_k_success_count),
                         "mean_return": result.rows["classic"].top5_mean_return,
                         "mean_length": result.rows["classic"].top5_mean_length},
               "baselines": result.baselines, "against_chance": result.rows["classic"].against_chance,
               "intervals": {**iv.to_dict(), "top_k": iv.ranges("classic"),
                             "top_k_widened": iv.widened_figures().get("classic", [])},
               "v_final": result.rows["classic"].v_final, "diagnostics": result.diagnostics}
    rank_text = "\n".join(summary_lines(summary))
    report = {"top_k": summary["top_k"], "baselines": result.baselines,
              "against_chance": result.rows["classic"].against_chance}
    dashboard = " ".join(f"{r['top_k']} [{r['top_k_range'].replace(' – ', ', ')}]"
                         f" {r['oracle']} [{r['oracle_range'].replace(' – ', ', ')}]"
                         f" {r['chance']}, band {r['chance_band']}"
                         for r in ui_records.top_k_table(report, iv, "classic"))
    for name, text in (("RESULTS.md table", table), ("reproduce text", cli), ("rank text", rank_text),
                       ("dashboard records", dashboard)):
        printed = _printed_intervals(text)
        assert len(printed) >= 3, (name, text)
        outside = [(x, lo, hi) for x, lo, hi in printed if not lo - 0.051 <= x <= hi + 0.051]  # printed rounding
        assert not outside, (name, outside, text)
    assert "\\*" in table and "*" in cli  # the widened intervals are marked
    assert "0.04 (0-1)" in table  # chance's band of a rare success reaches past its expectation


def test_chance_does_not_depend_on_the_order_the_episodes_come_in():
    """The Overview passes the episodes ranked, the Metric comparison in dataset order: one band and P for both."""
    import numpy as np

    from xrl_core.metrics.baselines import chance_distribution

    rng = np.random.default_rng(3)
    r, ln = rng.normal(0, 100, 300), rng.integers(50, 500, 300).astype(float)
    s = r > 50
    a = chance_distribution(r, ln, s, 5, seed=0, draws=2000)
    perm = rng.permutation(300)
    b = chance_distribution(r[perm], ln[perm], s[perm], 5, seed=0, draws=2000)
    assert a.band("mean_return") == b.band("mean_return") and a.p_at_least("mean_return", 60.0) == b.p_at_least("mean_return", 60.0)
