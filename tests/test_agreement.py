"""Rank agreement across training (xrl_core.explain.agreement, `xrl agreement`): known answers on hand-made arrays,
and a small real run on the bundled Acrobot-v1 data with two checkpoints."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from xrl_core.explain import agreement as ag
from xrl_core.cli.main import main
from xrl_core.foundations.errors import InvalidParameterError
from xrl_core.explain.metric_choice import MetricChoice


def run(capsys, *argv):
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def policy(label, importance, critical, steps=None):
    importance = np.asarray(importance, np.float64)
    return ag.PolicyScores(label, 1, 100, importance, np.asarray(critical, np.int64),
                           np.asarray(importance if steps is None else steps, np.float64))


# -- the statistics -------------------------------------------------------------------------------
def test_identical_rankings_agree_fully():
    x = np.array([0.3, 1.2, 0.1, 0.8, 2.0, 0.5, 0.9, 1.5])
    ids = np.arange(8)
    rows = ag.bootstrap_indices(8, 200, 0)
    rho = ag.spearman_figure(x, x, rows)
    assert (rho.value, rho.low, rho.high, rho.widened) == (1.0, 1.0, 1.0, False)
    top = ag.top_k_shared(x, x, ids, 3)
    assert top["shared"] == 3 and top["share"] == 1.0 and top["chance"] == pytest.approx(3 / 8)
    d = ag.compare(policy("a", x, [2, 5, 0, 7, 3, 1, 4, 6]), policy("b", x, [2, 5, 0, 7, 3, 1, 4, 6]), ids,
                   np.full(8, 10), 3, 0, rows)
    assert d["critical_steps"]["share"]["value"] == 1.0 and d["same_scores"]


def test_reversed_rankings_give_minus_one_and_no_top_k_in_common():
    x = np.arange(10, dtype=np.float64)
    rho = ag.spearman_figure(x, -x, ag.bootstrap_indices(10, 200, 0))
    assert (rho.value, rho.low, rho.high) == (-1.0, -1.0, -1.0)
    top = ag.top_k_shared(x, -x, np.arange(10), 5)
    assert top["shared"] == 0 and top["share"] == 0.0
    assert top["p_chance_at_least"] == 1.0  # sharing at least none: always


def test_the_interval_contains_its_figure_and_is_deterministic():
    rng = np.random.default_rng(5)
    x = rng.normal(size=60)
    y = x + rng.normal(scale=1.5, size=60)
    one = ag.spearman_figure(x, y, ag.bootstrap_indices(60, 500, 7))
    again = ag.spearman_figure(x, y, ag.bootstrap_indices(60, 500, 7))
    other = ag.spearman_figure(x, y, ag.bootstrap_indices(60, 500, 8))
    assert one == again
    assert one.low <= one.value <= one.high and one.low < one.high
    assert (other.low, other.high) != (one.low, one.high) and other.value == one.value
    crit = ag.critical_agreement(rng.integers(0, 30, 60), rng.integers(0, 30, 60), np.full(60, 30), 5,
                                 ag.bootstrap_indices(60, 500, 7))
    share = crit["share"]
    assert share["low"] <= share["value"] <= share["high"]


def test_a_percentile_interval_that_misses_its_figure_is_widened_to_it():
    f = ag._interval(0.9, [0.1, 0.2, 0.3])
    assert f.widened and f.high == 0.9 and f.low == pytest.approx(0.105)


def test_a_constant_importance_has_no_rank_correlation():
    assert ag.spearman_figure(np.ones(5), np.arange(5.0), ag.bootstrap_indices(5, 10, 0)).value is None


def test_critical_steps_within_the_window_and_chance_by_hand():
    rows = ag.bootstrap_indices(5, 100, 0)
    d = ag.critical_agreement([0, 10, 20, 0, 7], [3, 16, 20, 0, 12], [30, 30, 30, 0, 30], 5, rows)
    # within 5: 3 apart, 6 apart (no), the same, no steps (left out), exactly 5 apart (yes)
    assert d["episodes"] == 4 and d["within"] == 3 and d["share"]["value"] == pytest.approx(3 / 4)
    # two steps drawn at random from an episode of L steps lie within w of each other with P = pairs / L^2
    assert ag.window_chance([1], 5) == 1.0
    assert ag.window_chance([3], 0) == pytest.approx(1 / 3)
    assert ag.window_chance([3], 1) == pytest.approx(7 / 9)
    assert ag.window_chance([3, 1], 1) == pytest.approx((7 / 9 + 1) / 2)


def test_chance_of_a_top_k_overlap_is_hypergeometric():
    assert ag.chance_overlap_at_least(1, 2, 10) == pytest.approx(1 - math.comb(8, 2) / math.comb(10, 2))
    assert ag.chance_overlap_at_least(2, 2, 10) == pytest.approx(1 / math.comb(10, 2))


def test_ties_in_the_top_k_go_to_the_lower_episode_id_as_in_the_ranking():
    x = np.array([1.0, 1.0, 1.0, 0.0])
    top = ag.top_k_shared(x, np.array([0.0, 1.0, 1.0, 0.0]), np.array([7, 3, 5, 1]), 2)
    assert top["shared"] == 2  # a's top 2: ids 3 and 5 of the three tied (not 7, first in the file); b's: 3 and 5


def test_scores_that_differ_only_somewhere_are_not_the_same():
    x = np.arange(4.0)
    a, b = policy("a", x, [0] * 4, [0.0, 1.0, 2.0]), policy("b", x, [0] * 4, [0.0, 1.0, 2.5])
    assert not ag.compare(a, b, np.arange(4), np.full(4, 3), 2, 1, ag.bootstrap_indices(4, 10, 0))["same_scores"]


def test_a_handful_of_checkpoints_spread_over_training():
    assert ag.spread_checkpoints(range(10), 4) == [0, 3, 6, 9]
    assert ag.spread_checkpoints([2, 5], 4) == [2, 5]
    assert ag.choose_checkpoints(None, [0, 1, 3, 4, 6]) == [0, 1, 4, 6]  # the 1st, 2nd, 4th and 5th of 5
    assert ag.choose_checkpoints("first,last", [0, 1, 3]) == [0, 3]


# -- what can be compared --------------------------------------------------------------------------
def test_a_metric_that_reads_only_the_critic_is_refused_in_one_line():
    with pytest.raises(InvalidParameterError, match="reads only the critic.*entropy, kl.*rollout"):
        ag.check_choice(MetricChoice.make("v_goal"))
    with pytest.raises(InvalidParameterError, match="reads only the critic"):
        ag.check_choice(MetricChoice.make("classic", q_estimator="lookahead"))
    for ok in (MetricChoice.make("entropy"), MetricChoice.make("kl:gaussian"),
               MetricChoice.make("v_goal", q_estimator="rollout")):
        ag.check_choice(ok)
    with pytest.raises(InvalidParameterError, match="policy=episode"):
        ag.check_choice(MetricChoice.make("classic", q_estimator="rollout", q_params={"policy": "episode"}))


# -- the command, on the bundled Acrobot-v1 data -----------------------------------------------------
ARGS = ("agreement", "--env", "Acrobot-v1", "--metric", "entropy", "--checkpoints", "first,last", "--episodes", 150,
        "--draws", 200)


def test_a_real_run_with_two_checkpoints(capsys):
    code, out, err = run(capsys, *ARGS, "--json")
    assert code == 0, err
    assert "scoring entropy under 2 checkpoints and the final agent" in err  # the progress bar
    d = json.loads(out)
    assert d["episodes"] == 150 and d["dataset_episodes"] == 1193 and len(d["episode_ids"]) == 150
    assert [p["policy"] for p in d["policies"]][-1] == "final agent" and len(d["policies"]) == 3
    first, last = d["policies"][0], d["policies"][1]
    assert first["training_step"] < last["training_step"]
    assert len(d["vs_final"]) == 2 and len(d["consecutive"]) == 1
    assert d["consecutive"][0]["a"] == first["policy"] and d["consecutive"][0]["b"] == last["policy"]
    for row in d["vs_final"] + d["consecutive"]:
        s = row["spearman"]
        assert -1 <= s["low"] <= s["value"] <= s["high"] <= 1
        assert row["top_k"]["k"] == 5 and row["top_k"]["chance"] == pytest.approx(5 / 150)
        c = row["critical_steps"]["share"]
        assert 0 <= c["low"] <= c["value"] <= c["high"] <= 1
        assert not row["same_scores"]  # entropy reads the policy: each checkpoint has its own
    # the same inputs give the same figures
    code, again, _ = run(capsys, *ARGS, "--json")
    a, b = json.loads(again), d
    a.pop("elapsed_s"), b.pop("elapsed_s")
    assert a == b


def test_the_text_output_names_the_tables_and_chance(capsys):
    code, out, err = run(capsys, *ARGS)
    assert code == 0, err
    assert "against the final agent" in out and "between consecutive checkpoints" in out
    assert "chance:" in out and "Spearman [95%]" in out and out.strip().splitlines()[-1].startswith("Against the final")


def test_the_command_refuses_a_critic_only_metric_before_loading_anything(capsys, monkeypatch):
    import xrl_core.cli.agreement_cmd as cmd

    monkeypatch.setattr(cmd, "load_agent_arg", lambda args: pytest.fail("loaded the agent"))
    code, out, err = run(capsys, "agreement", "--env", "Acrobot-v1", "--metric", "v_goal")
    assert code == 2 and out == "" and len(err.strip().splitlines()) == 1 and "reads only the critic" in err


@pytest.mark.parametrize("flag,value,words", [("--episodes", 1, "--episodes must be at least 2"),
                                              ("--draws", -1, "--draws must be at least 0"),
                                              ("--checkpoints", "9999", "there is no checkpoint 9999")])
def test_bad_inputs_are_one_line(capsys, flag, value, words):
    code, out, err = run(capsys, "agreement", "--env", "Acrobot-v1", "--metric", "entropy", flag, value)
    assert code == 2 and words in err and len(err.strip().splitlines()) == 1
