"""Fidelity of importance metrics: the maths on hand-made arrays, then small real runs.

The real runs use the tiny PPO of conftest.tiny_run and a handful of episodes, so the file stays
well under a minute; timings are never asserted.
"""

from __future__ import annotations

import json
import math
import re

import numpy as np
import pytest

from xrl_core.explain import fidelity as fid
from xrl_core.foundations.errors import (
    DatasetError,
    InvalidParameterError,
    ReplayMismatchError,
    UnknownNameError,
)


# -- the maths -------------------------------------------------------------------------------------
def test_window_size_is_the_ceiling_of_the_share_and_at_least_one_step():
    assert fid.window_size(30, 0.1) == 3  # 0.1 * 30 is 3.0000000000000004 in floating point
    assert fid.window_size(31, 0.1) == 4
    assert fid.window_size(5, 0.1) == 1
    assert fid.window_size(7, 1.0) == 7
    assert fid.min_episode_length(0.1) == 10
    assert fid.min_episode_length(1.0) == 2
    for bad in (0, -0.1, 1.5, float("nan"), "x"):
        with pytest.raises(InvalidParameterError, match=r"\(0, 1\]"):
            fid.window_size(10, bad)


def test_critical_window_is_the_longest_run_among_the_top_steps():
    imp = np.array([0, 9, 0, 5, 6, 7, 0, 0, 8, 0], float)
    # Top 50 %: steps 1, 3, 4, 5, 8; runs [1], [3..5], [8]; the longest is 3..5.
    assert fid.critical_window(imp, 0.5) == (3, 5)
    # Top 10 %: step 1 alone.
    assert fid.critical_window(imp, 0.1) == (1, 1)
    # Equal lengths: the run of larger total importance wins, then the earlier one.
    assert fid.longest_run([1, 2, 6, 7], np.array([0, 1, 1, 0, 0, 0, 5, 5])) == (6, 7)
    assert fid.longest_run([1, 2, 6, 7], np.ones(8)) == (1, 2)
    # Ties in importance go to the earlier step, as TrajectoryScore.critical_steps orders them.
    assert list(fid.top_steps(np.array([1, 3, 3, 2]), 3)) == [1, 2, 3]
    # The deletion order breaks ties by the random order instead.
    assert list(fid.importance_order(np.array([0, 3, 0, 0, 3]), np.array([3, 4, 0, 2, 1]))) == [4, 1, 3, 0, 2]


def test_least_important_and_random_windows_have_the_given_length():
    imp = np.array([5, 4, 0, 1, 0, 3, 9], float)
    assert fid.least_important_window(imp, 3) == (2, 4)
    assert fid.least_important_window(np.zeros(5), 2) == (0, 1)  # ties: the earliest
    rng = np.random.default_rng(0)
    for _ in range(50):
        t0, t1 = fid.random_window(7, 3, rng)
        assert 0 <= t0 and t1 == t0 + 2 and t1 <= 6
    with pytest.raises(InvalidParameterError):
        fid.least_important_window(imp, 8)


def test_fidelity_score_follows_the_formula():
    # l/L = 10/100, |R' - R| / R_range = 50 / 200
    s = fid.fidelity_score(10, 100, 100.0, 50.0, 200.0)
    assert s == pytest.approx(math.log(0.1) - math.log(0.25 + 1e-12))
    # No change at all: the score is as bad as it gets for that length (log 1e-12).
    assert fid.fidelity_score(10, 100, 7.0, 7.0, 200.0) == pytest.approx(math.log(0.1) - math.log(1e-12))
    # Vectorized, and a bigger change scores lower (better).
    a, b = fid.fidelity_score([5, 5], [50, 50], [0, 0], [10, 100], 100.0)
    assert b < a
    assert fid.return_range(np.array([3.0, 3.0])) == 1.0 and fid.return_range(np.array([-2.0, 8.0])) == 10.0
    with pytest.raises(InvalidParameterError):
        fid.fidelity_score(0, 10, 0, 1, 1)


def test_intervals_bootstrap_and_wilson():
    iv = fid.bootstrap_mean(np.full(20, 3.0), n_boot=100, seed=1)
    assert (iv.mean, iv.low, iv.high, iv.n) == (3.0, 3.0, 3.0, 20)
    x = np.arange(50, dtype=float)
    a, b = fid.bootstrap_mean(x, n_boot=500, seed=2), fid.bootstrap_mean(x, n_boot=500, seed=2)
    assert a == b and a.low < a.mean == 24.5 < a.high
    assert fid.bootstrap_mean([], 10).mean is None
    w = fid.wilson_interval(5, 10)
    assert w.mean == 0.5 and w.low == pytest.approx(0.2366, abs=1e-4) and w.high == pytest.approx(0.7634, abs=1e-4)
    assert fid.wilson_interval(0, 0).n == 0


def test_deletion_counts_and_the_area_between_curves():
    assert [fid.deletion_count(100, f) for f in fid.DELETION_FRACTIONS] == [0, 5, 10, 20, 40]
    fr = [0.0, 0.1, 0.2]
    # metric minus random: 0, 0.2, 0.4 -> trapezoids 0.01 + 0.03
    assert fid.curve_area(fr, [0.0, 0.3, 0.5], [0.0, 0.1, 0.1]) == pytest.approx(0.04)
    both = fid.curve_area(fr, np.array([[0, 0.3, 0.5], [0, 0, 0]]), np.zeros((2, 3)))
    assert both.shape == (2,) and both[1] == 0


def test_ranking_baselines_against_chance_and_oracle():
    importance = np.array([5.0, 4.0, 3.0, 2.0, 1.0])
    returns = np.array([-10.0, 250.0, 220.0, 300.0, 0.0])
    lengths = np.array([100, 200, 300, 150, 90])
    success = returns >= 200
    ids = np.arange(5)
    b = fid.ranking_baselines(importance, returns, lengths, success, ids, 2, shorter_is_better=False)
    assert (b["top_k_successes"], b["oracle_successes"]) == (1, 2)
    assert b["chance_successes"] == pytest.approx(2 * 0.6)
    # Shorter is better: the oracle takes the two shortest episodes (90 and 100 steps), neither a success here.
    s = fid.ranking_baselines(importance, returns, lengths, success, ids, 2, shorter_is_better=True)
    assert s["oracle_successes"] == 0 and s["oracle_by"] == "length"


def test_config_and_metric_names_are_checked():
    with pytest.raises(InvalidParameterError, match="--episodes"):
        fid.FidelityConfig(episodes=0).validate()
    with pytest.raises(InvalidParameterError, match="--frac"):
        fid.FidelityConfig(frac=1.5).validate()
    with pytest.raises(InvalidParameterError, match="fractions"):
        fid.FidelityConfig(fractions=(0.1, 0.2)).validate()
    with pytest.raises(UnknownNameError, match="Valid names"):
        fid.parse_metrics("v_goal,nope")
    assert [m.label for m in fid.parse_metrics("v_goal, classic,v_goal")] == ["v_goal", "classic"]
    from xrl_core.metrics import report_metrics

    assert [m.label for m in fid.parse_metrics("all")] == [m.label for m in report_metrics()]


def test_other_actions_differ_from_the_agents_own_at_every_step():
    own = np.array([0, 1, 2, 3, 3, 0])
    off = np.array([1, 1, 3, 2, 1, 3])
    acts = fid.other_actions(own, off, 4)
    assert acts.tolist() == [1, 2, 1, 1, 0, 3] and np.all(acts != own)
    # every other action is reachable, each from one offset: uniform over the K - 1 others
    assert sorted(fid.other_actions(np.full(3, 2), np.array([1, 2, 3]), 4).tolist()) == [0, 1, 3]
    with pytest.raises(ValueError):
        fid.other_actions(own, np.zeros(6, int), 4)  # offset 0 would be the agent's own action
    with pytest.raises(InvalidParameterError, match="two actions"):
        fid.other_actions(own[:1], off[:1], 1)


def test_exceed_share_counts_ties_half_and_skips_missing_controls():
    crit = np.array([0.5, 0.0, 1.0, 0.3])
    controls = np.array([[0.1, 0.5, 0.9, np.nan],   # beats 1, ties 1, loses 1 -> 1.5 / 3
                         [0.0, 0.0, 0.0, 0.0],      # nothing changed anywhere: all ties -> 0.5
                         [2.0, 2.0, 2.0, 2.0],      # loses to all -> 0
                         [np.nan] * 4])             # no control: no share
    out = fid.exceed_share(crit, controls)
    assert out[:3].tolist() == [0.5, 0.5, 0.0] and np.isnan(out[3])


def test_position_matched_steps_keep_the_metrics_deciles():
    rng = np.random.default_rng(0)
    steps = np.array([0, 3, 9, 55, 99])  # deciles 0, 0, 0, 5, 9 of a 100-step episode
    for _ in range(20):
        drawn = fid.position_matched_steps(steps, 100, rng)
        assert len(drawn) == 5 and len(set(drawn.tolist())) == 5
        assert sorted((drawn * 10 // 100).tolist()) == [0, 0, 0, 5, 9]
    # an episode shorter than ten steps: bins of one step or none, still the same positions' bins
    assert fid.position_matched_steps([0, 4], 5, rng).tolist() == [0, 4]


def test_bootstrap_interval_on_known_answers():
    iv = fid.bootstrap_mean(np.array([1.0, 1.0, 1.0]), n_boot=100)
    assert (iv.mean, iv.low, iv.high) == (1.0, 1.0, 1.0)
    x = np.r_[np.zeros(50), np.ones(50)]
    iv = fid.bootstrap_mean(x, n_boot=4000, seed=1)
    # the mean of 100 fair coins: standard error 0.05, so the 95% interval is about 0.40..0.60
    assert iv.mean == 0.5 and 0.38 < iv.low < 0.42 and 0.58 < iv.high < 0.62
    assert fid.bootstrap_mean(x, n_boot=500, seed=1) == fid.bootstrap_mean(x, n_boot=500, seed=1)


def _window(mean, low, high, least=(0.7, 0.6, 0.8), zero=0.1, n=30):
    return {"window": {"controls": 10, "vs_random": {"share": {"mean": mean, "low": low, "high": high, "n": n}},
                       "vs_least": {"share": {"mean": least[0], "low": least[1], "high": least[2], "n": n}},
                       "statemask": {"median": {"metric": 3.0}, "zero_change": {"metric": zero}}}}


def test_verdict_sentences_follow_the_intervals_and_name_their_numbers():
    assert fid.verdict_kind(_window(0.7, 0.6, 0.8)) == "faithful"
    assert fid.verdict_kind(_window(0.7, 0.6, 0.8, least=(0.5, 0.4, 0.6))) == "partly"
    assert fid.verdict_kind(_window(0.3, 0.2, 0.4)) == "unfaithful"
    assert fid.verdict_kind(_window(0.52, 0.45, 0.6)) == "unclear"
    text = fid.verdict("v_goal", _window(0.7, 0.6, 0.8))
    assert "are ones that matter" in text and "70% (95% 60%-80%)" in text and "50% is chance" in text
    assert "not clearly more than its least-important" in fid.verdict("v_goal", _window(0.7, 0.6, 0.8, least=(0.5, 0.4, 0.6)))
    assert "not the ones that matter" in fid.verdict("v_goal", _window(0.3, 0.2, 0.4))
    assert "no evidence" in fid.verdict("v_goal", _window(0.52, 0.45, 0.6))
    # a run without power gives no verdict, whatever the metric's numbers say
    no_power = {"power": False, "line": "No power on this data: ..."}
    assert fid.verdict_kind(_window(0.9, 0.85, 0.95), no_power) == "no_power"
    assert "no verdict on v_goal" in fid.verdict("v_goal", _window(0.9, 0.85, 0.95), no_power)
    # The deletion sentence reads the position-matched area, and never prints "-0.000".
    def with_deletion(window, mean, low, high):
        return {**window, "deletion": {"area_position": {"mean": mean, "low": low, "high": high},
                                       "area": {"mean": 0.2, "low": 0.1, "high": 0.3}}}

    text = fid.verdict("v_goal", with_deletion(_window(0.52, 0.45, 0.6), -0.0001, 0.002, 0.01))
    assert "no evidence" in text and "The deletion test does find an effect" in text and "-0.000" not in text
    assert "0.000, 95% interval +0.002 to +0.010; against steps drawn anywhere +0.200" in text
    text = fid.verdict("v_goal", with_deletion(_window(0.7, 0.6, 0.8), 0.001, -0.01, 0.01))
    assert "are ones that matter" in text and "The deletion test does not back this" in text
    assert "agrees" in fid.verdict("v_goal", with_deletion(_window(0.7, 0.6, 0.8), 0.05, 0.01, 0.09))
    assert "points the other way" in fid.verdict("v_goal", with_deletion(_window(0.7, 0.6, 0.8), -0.05, -0.09, -0.01))
    one = fid.overall_sentence({"v_goal": _window(0.52, 0.45, 0.6)})
    assert one == ("v_goal does not pass the window test against both controls here; its critical window beats random"
                   " windows in 52% of comparisons.")
    two = fid.overall_sentence({"v_goal": _window(0.52, 0.45, 0.6), "classic": _window(0.5, 0.4, 0.6)})
    assert two.startswith("None of the 2 metrics passes against both controls here; ") and "most often for v_goal" in two
    power = {"power": True, "line": "The test has the power."}
    assert fid.overall_sentence({"v_goal": _window(0.7, 0.6, 0.8)}, power).startswith("The test has the power. v_goal passes")


def test_power_line_needs_the_reference_clear_of_chance_and_random_not():
    ref, rnd = {"mean": 0.8, "low": 0.7, "high": 0.9}, {"mean": 0.5, "low": 0.44, "high": 0.57}
    assert fid.power_check(ref, rnd)["power"] is True
    assert fid.power_check({**ref, "low": 0.49}, rnd)["power"] is False  # reference not clear of 0.5
    biased = fid.power_check(ref, {"mean": 0.6, "low": 0.52, "high": 0.68})  # random clear of 0.5: biased test
    assert biased["power"] is False and "biased" in biased["line"]
    assert fid.power_check(None, rnd)["power"] is None and "--reference none" in fid.power_check(None, rnd)["line"]
    # the line quotes the intervals it rests on
    assert "80% (95% 70%-90%)" in fid.power_check(ref, rnd)["line"]


# -- from probes to records to summaries, on hand-made outcomes --------------------------------------
def _episode(eid: int, length: int, ret: float, seed: int = 0):
    from xrl_core.data.trajectory import Trajectory

    return Trajectory(episode_id=eid, seed=seed, observations=np.zeros((length + 1, 6), np.float32),
                      actions=np.zeros(length, np.int64), rewards=np.full(length, ret / length),
                      terminated=True, truncated=False)


def _probe(test, condition, traj, steps, frac=None, metric="m", control=-1):
    forced = [(int(s), 1) for s in steps]
    return fid.Probe(test, metric, condition, traj.episode_id, fid._branch(steps[0], forced), (0,), frac,
                     int(steps[0]), int(steps[-1]), control)


def _outcome(ret: float, length: int):
    return fid.Outcome(np.zeros(length, np.int64), float(ret), int(length), True, False)


def test_records_and_summaries_by_hand():
    """Two episodes with made-up perturbed returns; every figure below is worked out by hand.
    R_range = 100. Episode 10: L = 20, R = 50; episode 11: L = 10, R = 0. Two random controls each."""
    from xrl_core.envs.spec import get_env_spec

    env = get_env_spec("LunarLander-v3")
    e10, e11 = _episode(10, 20, 50.0), _episode(11, 10, 0.0)
    plan = [  # (probe, perturbed return)
        (_probe("window", "metric", e10, [7, 8]), 30.0),              # |dR| / range = 0.2
        (_probe("window", "random", e10, [2, 3], control=0), 50.0),   # 0: the critical window exceeds it
        (_probe("window", "random", e10, [12, 13], control=1), 70.0), # 0.2: a tie, one half -> s = 0.75
        (_probe("window", "least", e10, [0, 1]), 40.0),               # 0.1: exceeded -> 1
        (_probe("window", "metric", e11, [4]), 0.0),                  # 0
        (_probe("window", "random", e11, [6], control=0), -50.0),     # 0.5
        (_probe("window", "random", e11, [7], control=1), 0.0),       # 0: a tie -> s = 0.25
        (_probe("window", "least", e11, [0]), 0.0),                   # 0: a tie -> 0.5
        (_probe("deletion", "metric", e10, list(range(10)), 0.5), 20.0),  # drop (R - R') / range = 0.3
        (_probe("deletion", "random", e10, list(range(10)), 0.5), 45.0),  # 0.05
        (_probe("deletion", "position", e10, list(range(10)), 0.5), 40.0),  # 0.1
        (_probe("deletion", "metric", e11, list(range(5)), 0.5), -10.0),  # 0.1
        (_probe("deletion", "random", e11, list(range(5)), 0.5), 10.0),   # -0.1
        (_probe("deletion", "position", e11, list(range(5)), 0.5), 0.0),  # 0
        (_probe("worse_rate", "top_steps", e10, [3]), 50.0 - 1e-7),   # within equal_tol: not worse
        (_probe("worse_rate", "top_steps", e10, [4]), 40.0),          # worse
        (_probe("worse_rate", "top_steps", e10, [5]), 60.0),          # better
        (_probe("worse_rate", "random_steps", e11, [2]), -1.0),       # worse
    ]
    trajs = {10: e10, 11: e11}
    records = [fid._record(p, trajs[p.episode_id], _outcome(r, 15), 100.0, "final", fid.FidelityConfig(), env) for p, r in plan]
    score = lambda l, L, change: math.log(l / L) - math.log(change + fid.SCORE_EPS)
    assert records[0]["score"] == pytest.approx(score(2, 20, 0.2)) and records[0]["window_length"] == 2
    assert records[1]["score"] == pytest.approx(score(2, 20, 0.0)) and records[2]["control"] == 1
    assert [r["score"] for r in records[8:14]] == pytest.approx([0.3, 0.05, 0.1, 0.1, -0.1, 0.0])
    assert [r["score"] for r in records[14:]] == [0.0, 1.0, 0.0, 1.0]
    assert records[8]["forced_steps"] == list(range(10)) and records[8]["branch_step"] == 0

    config = fid.FidelityConfig(fractions=(0.0, 0.5), n_boot=50)
    m = fid.summarize(records, ["m"], config, [10, 11], 100.0)["m"]
    w = m["window"]
    assert w["controls"] == 2
    assert w["vs_random"]["share"]["mean"] == pytest.approx((0.75 + 0.25) / 2) and w["vs_random"]["share"]["n"] == 2
    assert w["vs_least"]["share"]["mean"] == pytest.approx((1.0 + 0.5) / 2)
    assert w["vs_random"]["ties"] == pytest.approx((0.5 + 0.5) / 2) and w["vs_least"]["ties"] == 0.5
    # StateMask's score by its median, and the share of windows that changed nothing beside it
    assert w["statemask"]["median"]["metric"] == pytest.approx(np.median([score(2, 20, 0.2), score(1, 10, 0.0)]))
    assert w["statemask"]["zero_change"]["metric"] == 0.5 and w["statemask"]["zero_change"]["random"] == 0.5
    assert w["statemask"]["zero_change"]["least"] == 0.5
    # mean change per episode first (over its controls), then over episodes
    assert w["change"]["metric"]["mean"] == pytest.approx(0.1) and w["change"]["random"]["mean"] == pytest.approx((0.1 + 0.25) / 2)
    assert w["window_length"] == 1.5 and w["window_share"] == pytest.approx(0.1)
    d = m["deletion"]
    assert [iv["mean"] for iv in d["metric"]] == pytest.approx([0.0, 0.2])
    assert [iv["mean"] for iv in d["random"]] == pytest.approx([0.0, -0.025])
    assert [iv["mean"] for iv in d["position"]] == pytest.approx([0.0, 0.05])
    # per episode: trapezoid of (metric - control) over [0, 0.5]
    assert d["area"]["mean"] == pytest.approx((0.25 * 0.25 + 0.2 * 0.25) / 2)
    assert d["area_position"]["mean"] == pytest.approx((0.2 * 0.25 + 0.1 * 0.25) / 2)
    wr = m["worse_rate"]
    assert (wr["top_steps"]["mean"], wr["top_steps"]["n"], wr["top_steps"]["trajectories"]) == (pytest.approx(1 / 3), 3, 1)
    assert wr["random_steps"]["mean"] == 1.0 and wr["random_trajectories"]["n"] == 0


def test_worse_breaks_a_tie_in_return_by_length_where_shorter_is_better():
    from xrl_core.envs.spec import get_env_spec

    acrobot, lander = get_env_spec("Acrobot-v1"), get_env_spec("LunarLander-v3")
    e = _episode(3, 80, -79.0)
    p = _probe("worse_rate", "top_steps", e, [5])
    assert fid._record(p, e, _outcome(-79.0, 90), 100.0, "final", fid.FidelityConfig(), acrobot)["score"] == 1.0  # longer: worse
    assert fid._record(p, e, _outcome(-79.0, 70), 100.0, "final", fid.FidelityConfig(), acrobot)["score"] == 0.0  # sooner: not worse
    assert fid._record(p, e, _outcome(-79.0, 90), 100.0, "final", fid.FidelityConfig(), lander)["score"] == 0.0  # length ignored
    assert fid._record(p, e, _outcome(-85.0, 70), 100.0, "final", fid.FidelityConfig(), acrobot)["score"] == 1.0  # by return first


def test_worse_means_what_explain_counts_as_worse():
    """One rule for "worse": lower than the original's return by more than max(equal_tol, equal_rtol x |R|),
    as xrl explain's worse/equal/better counts (1% by default); equal_rtol=0 is the exact comparison."""
    from xrl_core.counterfactuals.records import contrastive_summary
    from xrl_core.envs.spec import get_env_spec

    lander = get_env_spec("LunarLander-v3")
    e = _episode(4, 50, 200.0)  # the 1% rule: within 2 points is a tie
    p = _probe("worse_rate", "top_steps", e, [5])
    near, far = _outcome(198.5, 50), _outcome(197.5, 50)
    assert fid._record(p, e, near, 100.0, "final", fid.FidelityConfig(), lander)["score"] == 0.0
    assert fid._record(p, e, far, 100.0, "final", fid.FidelityConfig(), lander)["score"] == 1.0
    assert fid._record(p, e, near, 100.0, "final", fid.FidelityConfig(equal_rtol=0.0), lander)["score"] == 1.0
    # and xrl explain's rule for one deterministic rollout puts the same two branches the same way
    from xrl_core.counterfactuals.records import equal_tolerance, judge_difference

    tol = equal_tolerance(fid.FidelityConfig().to_dict(), 200.0)
    assert judge_difference([198.5], [200.0], tol)["compared"] == "equal"
    assert judge_difference([197.5], [200.0], tol)["compared"] == "worse"
    with pytest.raises(InvalidParameterError, match="equal_rtol"):
        fid.FidelityConfig(equal_rtol=1.0).validate()


def test_probes_pick_the_windows_and_steps_of_the_definitions():
    """The window test's windows, the deletion curve's randomized steps and the worse-rate's branches,
    on a hand-made importance (L = 20, frac 0.1: windows of ceil(2) = 2 steps)."""
    from xrl_core.envs.spec import get_env_spec

    traj = _episode(4, 20, 10.0, seed=9)
    imp = np.array([5, 1, 1, 1, 0, 0, 0, 9, 8, 1, 1, 0.5, 1, 1, 1, 1, 2, 3, 4, 6], float)
    own = np.array([0, 1, 2] * 6 + [0, 1])
    config = fid.FidelityConfig(seed=2, controls=4)
    probes = fid._window_probes("m", traj, imp, config, 3, own)
    by = {(p.condition, p.control): p for p in probes}
    assert sorted(by) == [("least", -1), ("metric", -1)] + [("random", j) for j in range(4)]
    offsets = np.random.default_rng([2, 4, 0]).integers(1, 3, size=20)
    # the top 2 steps (7 and 8) are one run; the least-important 2 steps are 4..5 (sum 0, the earliest)
    assert (by["metric", -1].t0, by["metric", -1].t1) == (7, 8)
    assert (by["least", -1].t0, by["least", -1].t1) == (4, 5)
    for key, p in by.items():
        assert p.spec.step == p.t0 and p.t1 - p.t0 == 1
        # the same draws fill every window (the windows differ by position only), and never the agent's own action
        want = tuple((p.t0 + i, int((own[p.t0 + i] + offsets[i]) % 3)) for i in range(2))
        assert p.spec.forced == want, key
        assert all(k != own[s] for s, k in p.spec.forced)
    for j in range(4):
        t0 = by["random", j].t0
        assert t0 == fid.random_window(20, 2, np.random.default_rng([2, 4, 1, 2, j]))[0]
    dele = fid._deletion_probes("m", traj, imp, config, 3, own)
    offsets = np.random.default_rng([2, 4, 2]).integers(1, 3, size=20)
    by = {(p.condition, p.frac): p for p in dele}
    assert sorted(by) == [(c, f) for c in ("metric", "position", "random") for f in (0.05, 0.1, 0.2, 0.4)]
    # 20% of 20 steps: the 4 most important, 7, 8, 19, 0
    top4 = by[("metric", 0.2)]
    assert [s for s, _ in top4.spec.forced] == [0, 7, 8, 19] and top4.spec.step == 0
    assert all(k == (own[s] + offsets[s]) % 3 and k != own[s] for p in dele for s, k in p.spec.forced)
    random4 = np.sort(np.random.default_rng([2, 4, 3]).permutation(20)[:4])
    assert [s for s, _ in by[("random", 0.2)].spec.forced] == random4.tolist()
    # the position-matched control draws in the metric's deciles: 0 (steps 0-1), 3 (6-7), 4 (8-9), 9 (18-19)
    pos = [s for s, _ in by[("position", 0.2)].spec.forced]
    assert sorted(s * 10 // 20 for s in pos) == [0, 3, 4, 9]
    # the worse-rate: every action but the one taken (0 here), once, at each given step
    spec = get_env_spec("LunarLander-v3")
    worse = fid._worse_probes("m", spec, traj, [8, 7], "top_steps", ())
    # ... and each step's null branch: the action taken (0), then the same policy
    assert [(p.test, p.spec.step, p.spec.forced) for p in worse] == (
        [("worse_rate", 7, ((7, k),)) for k in (1, 2, 3)] + [("null", 7, ((7, 0),))]
        + [("worse_rate", 8, ((8, k),)) for k in (1, 2, 3)] + [("null", 8, ((8, 0),))])


# -- small real runs -------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def lander(tiny_run):
    from xrl_core.agents.agent import load_agent
    from xrl_core.data.dataset import load_dataset

    run = tiny_run("LunarLander-v3")
    return load_agent(run.agent_path, "LunarLander-v3"), load_dataset(run.training_dataset, env_id="LunarLander-v3")


SMALL = fid.FidelityConfig(episodes=3, seed=3, top_k=2, top_m=2, n_boot=200, controls=3, reference="none")


@pytest.fixture(scope="module")
def small_run(lander):
    agent, ds = lander
    return fid.run_fidelity(agent, ds, "v_goal,classic", SMALL, workers=1)


def _comparable(records):
    return [{k: (np.asarray(v).tolist() if k == "actions" else v) for k, v in r.items()} for r in records]


def test_same_seed_same_records_and_any_worker_count(lander, small_run):
    agent, ds = lander
    again = fid.run_fidelity(agent, ds, "v_goal,classic", SMALL, workers=2)
    assert _comparable(small_run.records) == _comparable(again.records)
    assert json.dumps(small_run.metrics, sort_keys=True) == json.dumps(again.metrics, sort_keys=True)
    other = fid.run_fidelity(agent, ds, "v_goal", fid.FidelityConfig(**{**SMALL.to_dict(), "seed": 4,
                                                                          "tests": ("window",)}), workers=1)
    assert other.episodes != small_run.episodes or _comparable(other.records) != _comparable(
        [r for r in small_run.records if r["test"] == "window" and r["metric"] == "v_goal"])


def test_records_describe_every_perturbation(small_run):
    res = small_run
    assert len(res.episodes) == 3 and set(res.metrics) == {"v_goal", "classic"}
    tests = {r["test"] for r in res.records}
    assert tests == {"window", "deletion", "worse_rate", "null"}
    # every worse-rate alternative names the null branch of its step, played from the same step, and is
    # judged against it: worse means lower than the null's return beyond the near-tie tolerance
    nulls = {(r["episode_id"], r["t0"]): r for r in res.records if r["test"] == "null"}
    for r in res.records:
        if r["test"] == "worse_rate":
            n = nulls[(r["episode_id"], r["t0"])]
            assert r["null_return"] == n["perturbed_return"] and r["null_length"] == n["perturbed_length"]
            tol = max(1e-6, 0.01 * abs(n["perturbed_return"]))
            assert r["score"] == float(r["perturbed_return"] < n["perturbed_return"] - tol)
    for r in res.records:
        assert r["forced_steps"] == sorted(r["forced_steps"]) and r["forced_steps"][0] == r["branch_step"]
        # The perturbed episode starts with the recorded prefix and takes the forced actions where forced.
        acts = np.asarray(r["actions"])
        for s, k in zip(r["forced_steps"], r["forced_actions"]):
            if s < len(acts):
                assert int(acts[s]) == k
        if r["test"] == "window":
            assert r["t1"] - r["t0"] + 1 == r["window_length"] == len(r["forced_steps"])
    windows = [r for r in res.records if r["test"] == "window" and r["metric"] == "v_goal"]
    assert {r["condition"] for r in windows} == set(fid.WINDOW_CONDITIONS)
    by_ep = {}
    for r in windows:
        by_ep.setdefault(r["episode_id"], set()).add(r["window_length"])
    assert all(len(v) == 1 for v in by_ep.values())  # controls have the metric window's length
    assert {r["control"] for r in windows if r["condition"] == "random"} == {0, 1, 2}
    # the calibration's random importance went through the same window test; no reference was asked for
    assert {r["metric"] for r in res.records} == {"v_goal", "classic", fid.RANDOM_LABEL}
    assert res.calibration["power"] is None and "random" in res.calibration and "reference" not in res.calibration
    m = res.metrics["v_goal"]
    assert m["window"]["vs_random"]["share"]["n"] == 3 and m["window"]["controls"] == 3
    assert len(m["deletion"]["metric"]) == len(fid.DELETION_FRACTIONS) and m["deletion"]["metric"][0]["mean"] == 0
    assert set(m["worse_rate"]) == set(fid.WORSE_CONDITIONS)
    assert m["ranking"]["k"] == 2 and isinstance(m["verdict"], str) and m["verdict"].startswith("On this data")


def test_recorded_perturbed_episodes_replay_to_their_return(small_run, lander, tmp_path):
    path = small_run.write_records(tmp_path / "fidelity.parquet")
    rows, meta = fid.read_records(path)
    assert meta["env_id"] == "LunarLander-v3" and len(rows) == len(small_run.records)
    picks = [r for r in rows if r["test"] == "window"][:2] + [r for r in rows if r["test"] == "deletion"][:1]
    for r in picks:
        out = fid.replay_record(r, "LunarLander-v3")
        assert out["return"] == r["perturbed_return"] and out["length"] == r["perturbed_length"]
    # Through the policy too: the same agent, from the recorded state, takes the recorded actions.
    agent, ds = lander
    for r in picks:
        again = fid.rerun_record(agent, ds.by_id(r["episode_id"]), r, policy="final")
        assert again["return"] == r["perturbed_return"] and again["length"] == r["perturbed_length"]
    tampered = {**picks[0], "perturbed_return": picks[0]["perturbed_return"] + 1}
    with pytest.raises(ReplayMismatchError):
        fid.rerun_record(agent, ds.by_id(picks[0]["episode_id"]), tampered, policy="final")
    with pytest.raises(ReplayMismatchError):
        fid.replay_record(tampered, "LunarLander-v3")
    with pytest.raises(DatasetError):
        fid.read_records(tmp_path / "missing.parquet")


def test_too_short_episodes_are_refused_before_any_rollout(lander):
    agent, ds = lander
    longest = max(t.length for t in ds.trajectories)
    cfg = fid.FidelityConfig(frac=1.0 / (longest + 5), episodes=2)
    with pytest.raises(DatasetError, match="long enough"):
        fid.run_fidelity(agent, ds, "v_goal", cfg)


def test_stored_results_are_verified_by_key(small_run, tmp_path, monkeypatch):
    monkeypatch.setenv("XRL_CACHE_DIR", str(tmp_path / "cache"))
    key = fid.result_key(small_run.agent_sha256, small_run.dataset["content_key"], ["v_goal", "classic"], SMALL, None)
    assert fid.stored_result(key) is None
    fid.store_result(small_run, key)
    d = fid.stored_result(key, small_run.agent_sha256, small_run.dataset["content_key"])
    assert d["metrics"]["v_goal"]["verdict"] == small_run.metrics["v_goal"]["verdict"] and d["key"] == key
    assert fid.stored_result(key, "another agent") is None
    # A file under the key whose content answers another key is not served.
    other = fid.result_key("x", "y", ["v_goal"], SMALL, None)
    (tmp_path / "cache" / "fidelity" / f"{other}.json").write_text(json.dumps({**d, "key": key}))
    assert fid.stored_result(other) is None


# -- the command line ------------------------------------------------------------------------------
def _cli(args, capsys):
    from xrl_core.cli.main import main

    code = main(args)
    out = capsys.readouterr()
    return code, out.out, out.err


@pytest.mark.parametrize("extra, message", [
    (["--frac", "0"], "(0, 1]"),
    (["--frac", "1.5"], "(0, 1]"),
    (["--episodes", "0"], "--episodes"),
    (["--metrics", "v_goal,nope"], "unknown metric"),
    (["--frac", "0.0001"], "long enough"),
    (["--out", "records.csv"], "Parquet"),
    (["--policy", "bogus"], "--policy"),
    (["--tests", "window,nope"], "unknown test"),
    (["--top-k", "0"], "--top-k must be at least 1"),
    (["--controls", "0"], "--controls"),
    (["--reference-horizon", "-1"], "--reference-horizon"),
    (["--seed", str(2**63)], "--seed"),
])
def test_cli_bad_input_is_one_line_and_exit_2(extra, message, lander, tmp_path, capsys, tiny_run):
    run = tiny_run("LunarLander-v3")
    args = ["fidelity", "--env", "LunarLander-v3", "--agent", str(run.agent_path), "--dataset",
            str(run.training_dataset), "--metrics", "v_goal"] + extra
    code, out, err = _cli(args, capsys)
    assert code == 2 and message in err and len(err.strip().splitlines()) == 1 and out == ""


def test_cli_json_and_records(tiny_run, tmp_path, capsys):
    run = tiny_run("LunarLander-v3")
    out_file = tmp_path / "f.parquet"
    code, out, err = _cli(["fidelity", "--env", "LunarLander-v3", "--agent", str(run.agent_path), "--dataset",
                           str(run.training_dataset), "--metrics", "v_goal", "--episodes", "2", "--tests", "window",
                           "--json", "--out", str(out_file), "--workers", "1", "--reference", "none"], capsys)
    assert code == 0, err
    d = json.loads(out)
    assert d["env_id"] == "LunarLander-v3" and "v_goal" in d["metrics"] and d["records_file"] == str(out_file)
    rows, _ = fid.read_records(out_file)
    # per episode: the critical window, 10 random controls and the least-important one, for v_goal and the
    # calibration's random importance
    assert len(rows) == 2 * 2 * 12 and d["calibration"]["power"] is None


def test_cli_text_names_the_verdict(tiny_run, capsys):
    run = tiny_run("LunarLander-v3")
    code, out, err = _cli(["fidelity", "--env", "LunarLander-v3", "--agent", str(run.agent_path), "--dataset",
                           str(run.training_dataset), "--metrics", "v_goal,classic", "--episodes", "2", "--tests",
                           "window,deletion", "--workers", "1", "--reference", "none"], capsys)
    assert code == 0, err
    assert "window test" in out and "deletion curve" in out and "[v_goal] On this data" in out
    assert "fidelity: perturbed rollouts" in err  # the progress bar, on stderr


def test_cli_counts_records_and_rollouts_apart(tiny_run, tmp_path, capsys):
    # "wrote 590 perturbed rollouts" beside "413 perturbed rollouts": two metrics share the rollouts that
    # perturb the same steps, and the file holds one record per test, metric and condition.
    run = tiny_run("LunarLander-v3")
    out_file = tmp_path / "f.parquet"
    code, out, err = _cli(["fidelity", "--env", "LunarLander-v3", "--agent", str(run.agent_path), "--dataset",
                           str(run.training_dataset), "--metrics", "v_goal,v_goal:final=last_nonterminal",
                           "--episodes", "2", "--tests", "window", "--workers", "1", "--out", str(out_file),
                           "--reference", "none"], capsys)
    assert code == 0, err
    rows, _ = fid.read_records(out_file)
    distinct = int(re.search(r"(\d+) distinct perturbed rollouts in", out).group(1))
    assert distinct < len(rows) == 2 * 3 * 12  # both readings pick the same windows
    assert f"wrote {len(rows)} records to {out_file} (one per test, metric and condition; they share {distinct}" in err
    # The table's metric column fits the longest label: header and rows line up.
    lines = out.split("window test")[1].strip().splitlines()[1:4]
    assert lines[2].startswith("v_goal:final=last_nonterminal ") and len({len(x) for x in lines}) == 1, lines


def test_records_of_continuous_actions_round_trip(tmp_path):
    rec = {name: 0 for name in fid.RECORD_COLUMNS}
    rec.update(test="window", metric="v_goal", condition="metric", policy="final", frac=None, rng_seed=[0, 1, 0],
               forced_steps=[2, 3], forced_actions=[4, 8], terminated=True, truncated=False, score=0.5,
               original_return=1.0, perturbed_return=2.0,
               actions=np.array([[0.5, -1.0], [1.0, 0.0], [-1.0, 1.0]], np.float32))
    other = {**rec, "actions": np.array([[0.25, 0.75]], np.float32), "frac": 0.05, "test": "deletion"}
    path = fid.write_records([rec, other], tmp_path / "c.parquet", "LunarLanderContinuous-v3", {"note": "x"})
    rows, meta = fid.read_records(path)
    assert meta["env_id"] == "LunarLanderContinuous-v3" and meta["note"] == "x"
    assert rows[0]["actions"] == [[0.5, -1.0], [1.0, 0.0], [-1.0, 1.0]] and rows[1]["actions"] == [[0.25, 0.75]]
    assert rows[0]["frac"] is None and rows[1]["frac"] == 0.05 and rows[0]["forced_actions"] == [4, 8]


@pytest.mark.parametrize("env_id", ["Acrobot-v1", "LunarLander-v3", "LunarLanderContinuous-v3"])
@pytest.mark.parametrize("kind", ["training", "frozen"])
def test_shipped_fidelity_results_are_current(env_id, kind):
    """The dashboard's fidelity page reads assets/fidelity/ by content key: each bundled dataset must have
    its result for the code and assets as they are (else `python docs/fidelity.py`)."""
    from xrl_core.data.assets import bundled
    from xrl_core.data.dataset import load_dataset
    from xrl_core.foundations.io import file_sha256
    from xrl_core.metrics import report_metrics

    b = bundled(env_id)
    ds = load_dataset(b.dataset(kind), env_id=env_id)
    key = fid.result_key(file_sha256(b.agent), ds.content_key(), [m.label for m in report_metrics()],
                         fid.FidelityConfig(), fid.default_policy_choice(ds))
    assert fid.is_shipped(key), "stale shipped fidelity results: run `python docs/fidelity.py`"
    stored = fid.stored_result(key, file_sha256(b.agent), ds.content_key())
    assert stored is not None and set(stored["metrics"]) == {m.label for m in report_metrics()}


def test_the_shipped_fidelity_of_a_bundled_dataset_is_found_for_the_guided_demo_and_the_report():
    from xrl_core.data.assets import bundled
    from xrl_core.data.dataset import load_dataset
    from xrl_core.explain.fidelity import known_fidelity
    from xrl_core.foundations.io import file_sha256

    b = bundled("LunarLander-v3")
    ds = load_dataset(b.dataset("training"), env_id="LunarLander-v3")
    found = known_fidelity(file_sha256(b.agent), ds, "v_goal")
    assert found is not None and found["origin"] == "shipped with the bundled data"
    assert "v_goal" in found["verdict"] and found["rows"][0]["metric"] == "v_goal"
    assert known_fidelity(file_sha256(b.agent), ds, "v_goal", top_k=7) is None  # other settings: not measured


def test_episodes_without_a_seed_are_skipped_and_a_dataset_of_only_those_is_refused():
    from dataclasses import replace

    from _metrics_fakes import make_traj

    from xrl_core.data.dataset import Dataset
    from xrl_core.foundations.errors import DatasetError

    trajs = [make_traj(i, [0.5] * 41, [0] * 40, [1.0] * 40, truncated=True, seed=i) for i in range(3)]
    trajs[1] = replace(trajs[1], seed=None)
    config = fid.FidelityConfig(frac=0.1, episodes=None, seed=0)
    chosen, skipped = fid.select_episodes(Dataset("Acrobot-v1", trajs, kind="collected"), config)
    assert [t.episode_id for t in chosen] == [0, 2] and skipped == 1
    seedless = [replace(t, seed=None) for t in trajs]
    with pytest.raises(DatasetError, match="no episode of this dataset has a recorded seed"):
        fid.select_episodes(Dataset("Acrobot-v1", seedless, kind="collected"), config)


def test_a_worse_rate_trajectory_without_a_seed_is_refused_before_any_rollout_with_the_fix():
    """The window and deletion tests skip seedless episodes; the worse-rate branches the ranking's own top k,
    so a seedless one among them is refused up front, saying which tests still run."""
    from dataclasses import replace

    from _metrics_fakes import FakeAgent, make_traj

    from xrl_core.data.dataset import Dataset
    from xrl_core.foundations.errors import NotReplayableError

    trajs = [make_traj(i, [0.5] * 41, [0] * 40, [1.0] * 40, truncated=True, seed=i) for i in range(4)]
    trajs[0] = replace(trajs[0], seed=None)  # all tie in importance: episode 0 ranks first
    ds = Dataset("Acrobot-v1", trajs, kind="collected")
    config = fid.FidelityConfig(episodes=None, top_k=2, top_m=1, n_boot=10)
    with pytest.raises(NotReplayableError, match=r"episode 0 is one of the trajectories the worse-rate.*--tests window,deletion"):
        fid.run_fidelity(FakeAgent(), ds, "classic", config, workers=1)
