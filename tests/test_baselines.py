"""Chance, oracle, percentiles, V(s_final) diagnostics, bootstrap intervals and episode filters.

Known answers on hand-made arrays first; then the Scorer end to end on fakes and on a tiny real run.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from _metrics_fakes import FakeAgent, make_traj

from xrl_core.data.dataset import Dataset
from xrl_core.envs.spec import get_env_spec
from xrl_core.foundations.errors import DatasetError, InvalidParameterError
from xrl_core.metrics import Scorer, rank_order
from xrl_core.metrics import baselines as B
from xrl_core.metrics.agent_outputs import AgentOutputs, compute_agent_outputs
from xrl_core.metrics.intervals import bootstrap_intervals, resample_dataset, subset_outputs

RETURNS = np.array([10.0, 250.0, -50.0, 250.0, 210.0])
LENGTHS = np.array([100, 300, 80, 200, 400])
SUCCESS = RETURNS >= 200
IDS = np.array([7, 3, 9, 5, 1])


# -- chance and oracle --------------------------------------------------------------------------
def test_chance_is_k_times_the_success_rate_and_the_dataset_means():
    f = B.chance_figures(RETURNS, LENGTHS, SUCCESS, 2)
    assert f.k == 2
    assert f.success_count == pytest.approx(2 * 3 / 5)
    assert f.mean_return == pytest.approx(134.0)  # (10 + 250 - 50 + 250 + 210) / 5
    assert f.mean_length == pytest.approx(216.0)
    assert B.chance_figures(RETURNS, LENGTHS, SUCCESS, 50).k == 5  # k above n is n


def test_oracle_by_return_ties_go_to_the_shorter():
    order = B.oracle_order(RETURNS, LENGTHS, IDS)
    # 250 twice: index 3 (200 steps) before index 1 (300 steps); then 210, 10, -50
    np.testing.assert_array_equal(order, [3, 1, 4, 0, 2])
    f = B.oracle_figures(RETURNS, LENGTHS, SUCCESS, IDS, 2)
    assert (f.success_count, f.mean_return, f.mean_length) == (2.0, 250.0, 250.0)


def test_oracle_by_length_where_shorter_is_better():
    order = B.oracle_order(RETURNS, LENGTHS, IDS, shorter_is_better=True)
    np.testing.assert_array_equal(order, [2, 0, 3, 1, 4])
    base = B.baselines(get_env_spec("Acrobot-v1"), RETURNS, LENGTHS, SUCCESS, IDS, 2)
    assert base["oracle_by"] == "length" and base["oracle"]["mean_length"] == 90.0
    assert B.baselines(get_env_spec("LunarLander-v3"), RETURNS, LENGTHS, SUCCESS, IDS, 2)["oracle_by"] == "return"


def test_top_k_figures_of_given_indices():
    f = B.top_k_figures(RETURNS, LENGTHS, SUCCESS, [1, 2])
    assert (f.k, f.success_count, f.mean_return, f.mean_length) == (2, 1.0, 100.0, 190.0)
    assert B.top_k_figures(RETURNS, LENGTHS, SUCCESS, []).k == 0


# -- percentiles and V(s_final) -----------------------------------------------------------------
def test_percentile_counts_ties_and_the_value_itself():
    np.testing.assert_allclose(B.percentile_in([3.0, 1.0, 2.0, 2.0]), [100.0, 25.0, 75.0, 75.0])
    np.testing.assert_allclose(B.percentile_in(np.arange(100.0))[:3], [1.0, 2.0, 3.0])
    assert B.percentile_in([]).size == 0


def test_v_final_warning_only_when_all_top_k_are_in_the_lowest_5_percent():
    v = np.arange(1.0, 101.0)  # |V(o_T)| = 1..100: the lowest 5 % are the values 1..5
    importance = 1.0 / v  # ranks exactly like 1/|V(o_T)|
    d = B.v_final_diagnostics(v, importance, top_indices=[0, 1, 2, 3, 4])
    assert d["top_k_in_lowest"] == 5 and d["top_k_percentiles"] == [1.0, 2.0, 3.0, 4.0, 5.0]
    assert d["spearman_inverse"] == pytest.approx(1.0)
    assert d["warning"] and "lowest 5%" in d["warning"]
    d = B.v_final_diagnostics(v, importance, top_indices=[0, 1, 2, 3, 5])  # one at 6 %
    assert d["top_k_in_lowest"] == 4 and d["warning"] is None
    # a zero |V(o_T)| is floored like v_goal's guard, so the correlation stays defined
    assert B.v_final_diagnostics([0.0, 1.0, 2.0], [3.0, 2.0, 1.0], [0])["spearman_inverse"] == pytest.approx(1.0)


def _outputs(values_per_episode) -> AgentOutputs:
    values = np.concatenate([np.asarray(v, np.float64) for v in values_per_episode])
    offsets = np.zeros(len(values_per_episode) + 1, np.int64)
    offsets[1:] = np.cumsum([len(v) for v in values_per_episode])
    return AgentOutputs(np.zeros((len(values), 1), np.float32), values, np.zeros((len(values), 2)), offsets)


def test_value_trend_over_successful_episodes():
    out = _outputs([[5.0, 4.0, 3.0, 2.0, 99.0], [6.0, 4.0, 2.0, -7.0], [0.0, 1.0, 2.0, 3.0]])
    # episodes 0 and 1 succeed and terminated: o_T left out, V falls from 5.5 to 2 on average
    trend = B.value_trend(out, [True, True, False], terminated=[True, True, True])
    assert trend["episodes"] == 2 and trend["direction"] == "falls"
    assert trend["mean_spearman_v_t"] == pytest.approx(-1.0)
    assert (trend["mean_v_start"], trend["mean_v_last_nonterminal"], trend["mean_v_final"]) == (5.5, 2.0, 46.0)
    rises = B.value_trend(out, [False, False, True], terminated=[True, True, False])  # truncated: o_T kept
    assert rises["direction"] == "rises" and rises["mean_v_last_nonterminal"] == 3.0
    assert B.value_trend(out, [False, False, False], [True] * 3)["direction"] is None


def test_v_final_summary():
    s = B.v_final_summary([-1.0, 2.0, 3.0, -4.0], [True, False, True, False])
    assert s["all"]["median"] == 2.5 and s["successful"]["median"] == 2.0 and s["successful"]["n"] == 2
    assert B.v_final_summary([1.0], [False])["successful"] is None


# -- the Scorer's dataset constant and the constant-denominator identity ------------------------
def _lander_dataset(n: int = 12) -> Dataset:
    """LunarLander-shaped episodes (8-dim observations, 4 actions); every third one lands (return 250)."""
    rng = np.random.default_rng(1)
    trajs = []
    for i in range(n):
        T = 3 + i % 4
        first = rng.uniform(-1, 1, T + 1)
        rewards = np.full(T, 250.0 / T) if i % 3 == 0 else rng.normal(0, 10, T)
        traj = make_traj(i, first, rng.integers(0, 4, T), rewards, terminated=True, obs_dim=8,
                         collected_at_timestep=1000 * i)
        trajs.append(replace(traj, policy="stochastic" if i % 2 else "deterministic"))
    return Dataset(env_id="LunarLander-v3", trajectories=trajs, kind="training")


def test_scorer_median_success_constant_and_its_fallback():
    ds = _lander_dataset()
    agent = FakeAgent("LunarLander-v3")
    scorer = Scorer(agent, ds)
    v_final = np.abs(10.0 * np.array([t.observations[-1, 0] for t in ds.trajectories]))
    landed = [t.episode_return >= 200 for t in ds.trajectories]
    assert scorer.v_final["source"] == "successful episodes" and scorer.v_final["successes"] == sum(landed)
    assert scorer.v_final["success_median"] == pytest.approx(np.median(v_final[landed]), rel=1e-6)
    none = Dataset(env_id="LunarLander-v3", trajectories=[t for t, ok in zip(ds.trajectories, landed) if not ok])
    fallback = Scorer(agent, none).v_final
    assert fallback["source"].startswith("all episodes") and fallback["successes"] == 0
    assert fallback["success_median"] == pytest.approx(np.median(v_final[~np.array(landed)]), rel=1e-6)


def _mean_dq_abs_v(scorer: Scorer) -> np.ndarray:
    out = []
    for t in scorer.dataset.trajectories:
        inp = scorer.inputs(t)
        out.append(float(np.mean(inp.delta_q * np.abs(inp.v_t[:-1]))) if inp.T else 0.0)
    return np.array(out)


def test_a_constant_denominator_ranks_exactly_like_mean_dq_times_abs_v_on_a_real_dataset(tiny_run):
    from xrl_core.agents.agent import load_agent
    from xrl_core.data.dataset import load_dataset
    from xrl_core.explain.report import spearman

    run = tiny_run("Acrobot-v1")  # a real PPO and the episodes it played while it learned
    dataset = load_dataset(run.training_dataset)
    scorer = Scorer(load_agent(run.agent_path, "Acrobot-v1"), dataset)
    scores = scorer.score_dataset("v_goal:final=median_success")
    baseline = _mean_dq_abs_v(scorer)
    ids = scores.episode_ids
    np.testing.assert_array_equal(rank_order(scores.importance, ids), rank_order(baseline, ids))
    np.testing.assert_allclose(scores.importance * max(scorer.v_final["success_median"], 1e-3), baseline, rtol=1e-9)
    # the default (o_T) does not: its order is another one
    default = scorer.score_dataset("v_goal")
    assert spearman(default.importance, baseline) < 0.999


def test_the_same_identity_on_the_bundled_lunarlander_data():
    from xrl_core.agents.agent import load_agent
    from xrl_core.data.assets import bundled
    from xrl_core.data.dataset import load_dataset
    from xrl_core.foundations.errors import AssetNotFoundError

    try:
        b = bundled("LunarLander-v3")
        agent, dataset = load_agent(b.agent, "LunarLander-v3"), load_dataset(b.dataset("training"), "LunarLander-v3")
    except AssetNotFoundError:
        pytest.skip("the bundled LunarLander-v3 assets are not in this checkout")
    scorer = Scorer(agent, dataset)
    scores = scorer.score_dataset("v_goal:final=median_success")
    ids = scores.episode_ids
    np.testing.assert_array_equal(rank_order(scores.importance, ids), rank_order(_mean_dq_abs_v(scorer), ids))


# -- intervals ------------------------------------------------------------------------------------
def test_subset_outputs_equal_a_fresh_agent_pass_on_the_subset():
    ds = _lander_dataset()
    agent = FakeAgent("LunarLander-v3")
    full = compute_agent_outputs(agent, ds.trajectories)
    idx = [1, 4, 5, 9]
    sub = subset_outputs(full, idx)
    fresh = compute_agent_outputs(agent, [ds.trajectories[i] for i in idx])
    np.testing.assert_array_equal(sub.offsets, fresh.offsets)
    np.testing.assert_allclose(sub.values, fresh.values)
    np.testing.assert_array_equal(sub.observations, fresh.observations)


def test_intervals_are_deterministic_given_the_seed_and_refit_on_each_resample(monkeypatch):
    from xrl_core.metrics import intervals as I

    ds = _lander_dataset(30)
    scorer = Scorer(FakeAgent("LunarLander-v3"), ds)
    fitted_on = []
    real_scorer = I.Scorer

    def spy(agent, dataset, estimator, outputs=None):
        s = real_scorer(agent, dataset, estimator, outputs=outputs)
        fitted_on.append(s.estimator.record()["fitted_on"]["transitions"])
        return s

    monkeypatch.setattr(I, "Scorer", spy)
    metrics = ["v_goal", "classic", "v_goal:final=median_success"]
    a = bootstrap_intervals(scorer, metrics, k=3, draws=8, seed=4)
    rng = np.random.default_rng(4)  # a refit on each resample: its own transitions, episodes drawn with replacement
    lengths = ds.lengths()
    assert fitted_on == [int(lengths[np.sort(rng.integers(0, 30, size=30))].sum()) for _ in range(8)]
    monkeypatch.setattr(I, "Scorer", real_scorer)
    b = bootstrap_intervals(scorer, metrics, k=3, draws=8, seed=4)
    c = bootstrap_intervals(scorer, metrics, k=3, draws=8, seed=5)
    assert a.values == b.values
    assert a.values != c.values
    assert a.episodes == 30 and set(a.values) == {"chance", "oracle", *metrics}
    xs = np.array(a.values["v_goal"]["mean_return"])
    assert a.percentiles("v_goal", "mean_return") == pytest.approx(tuple(np.percentile(xs, [5, 95])))
    for label in a.values:  # each interval holds the full dataset's own figure
        for figure in B.FIGURES:
            lo, hi = a.range_of(label, figure)
            assert lo <= a.points[label][figure] <= hi
    d = a.to_dict()
    assert d["method"] == "bootstrap" and d["draws"] == 8 and d["seed"] == 4 and d["ranges"]["oracle"]["success_count"]


def test_an_interval_is_widened_to_its_figure_where_the_bootstrap_misses_it():
    from xrl_core.metrics.intervals import Intervals

    iv = Intervals(draws=3, seed=0, episodes=10, k=2, values={"m": {"mean_return": [1.0, 2.0, 3.0]}},
                   points={"m": {"mean_return": 5.0}})
    assert iv.percentiles("m", "mean_return") == pytest.approx((1.1, 2.9))
    assert iv.range_of("m", "mean_return") == pytest.approx((1.1, 5.0)) and iv.widened("m", "mean_return")
    iv.points["m"]["mean_return"] = 2.0
    assert iv.range_of("m", "mean_return") == pytest.approx((1.1, 2.9)) and not iv.widened("m", "mean_return")
    assert iv.to_dict()["widened"] == {}


def test_a_resample_renumbers_repeated_episodes_in_the_order_of_their_ids():
    ds = _lander_dataset(4)
    ids = [t.episode_id for t in ds.trajectories]
    sub = resample_dataset(ds, [3, 1, 1, 0])
    assert sorted(t.episode_id for t in sub.trajectories) == [0, 1, 2, 3]
    by_new_id = sorted(sub.trajectories, key=lambda t: t.episode_id)
    originals = [ids[i] for i in (3, 1, 1, 0)]
    assert [t.actions.tolist() for t in by_new_id] == [ds.by_id(e).actions.tolist() for e in sorted(originals)]


def test_intervals_refuse_bad_input():
    ds = _lander_dataset(4)
    scorer = Scorer(FakeAgent("LunarLander-v3"), ds)
    with pytest.raises(InvalidParameterError, match="draws"):
        bootstrap_intervals(scorer, ["v_goal"], draws=0)
    one = Dataset(env_id="LunarLander-v3", trajectories=ds.trajectories[:1])
    with pytest.raises(InvalidParameterError, match="at least 2 episodes"):
        bootstrap_intervals(Scorer(FakeAgent("LunarLander-v3"), one), ["v_goal"], draws=2)


# -- episode filters --------------------------------------------------------------------------------
def test_episode_filters():
    from xrl_core.data.episode_filter import filter_dataset, parse_filters

    ds = _lander_dataset()
    kept = filter_dataset(ds, parse_filters(["policy=stochastic"]))
    assert len(kept) == 6 and {t.policy for t in kept.trajectories} == {"stochastic"}
    assert kept.extra["filter"] == {"policy": "stochastic"}
    both = filter_dataset(ds, parse_filters(["policy=deterministic", "success=yes"]))
    assert [t.episode_id for t in both.trajectories] == [0, 6]
    late = filter_dataset(ds, parse_filters(["min_timestep=5000", "max_timestep=7000"]))
    assert [t.episode_id for t in late.trajectories] == [5, 6, 7]
    assert filter_dataset(ds, {}) is ds
    with pytest.raises(InvalidParameterError, match="its parameters: policy, source"):
        parse_filters(["colour=red"])
    with pytest.raises(InvalidParameterError, match="stochastic, deterministic"):
        parse_filters(["policy=greedy"])
    with pytest.raises(DatasetError, match="leaves none"):
        filter_dataset(ds, parse_filters(["source=frozen"]))


def test_the_guided_story_says_first_when_the_pick_failed():
    from xrl_core.envs.spec import get_env_spec
    from xrl_core.explain.sentences import pick_story

    spec = get_env_spec("LunarLander-v3")
    report = {"top_k": {"success_count": 0.0}, "baselines": {"chance": {"success_count": 0.6},
                                                             "oracle": {"success_count": 5.0}}}
    failed = {"episode_id": 7, "outcome": "crashed", "length": 131, "return": -18.8, "success": False}
    text = " ".join(pick_story(failed, report, 813, 5, "v_goal", spec))
    assert text.startswith("**First, what went wrong:**") and "0.6 successes" in text and "best 5 hold 5" in text
    won = {**failed, "outcome": "landed", "return": 250.0, "success": True}
    text = " ".join(pick_story(won, {**report, "top_k": {"success_count": 3.0}}, 813, 5, "v_goal", spec))
    assert "3 of the 5 episodes" in text and "more than 5 random episodes would (0.6" in text


def test_average_ranks_match_scipys_rankdata_on_ties_and_random_values():
    from scipy.stats import rankdata

    from xrl_core.metrics.baselines import average_ranks

    rng = np.random.default_rng(3)
    cases = [[3.0, 1.0, 2.0], [1.0, 1.0, 1.0], [2.0, 1.0, 2.0, 5.0, 1.0], [7.0]]
    cases += [rng.integers(0, 5, size=n).astype(float) for n in (2, 10, 57)] + [rng.normal(size=40)]
    for x in cases:
        np.testing.assert_array_equal(average_ranks(x), rankdata(x))
    assert average_ranks([10.0, 20.0, 20.0, 30.0]).tolist() == [1.0, 2.5, 2.5, 4.0]


def test_each_draw_is_its_resample_ranked_from_scratch():
    """Known answer for the intervals: draw d holds the figures of a Scorer built afresh on exactly the
    episodes ``default_rng(seed).integers`` drew for it, with replacement (its own agent pass, Q-table,
    V range and median |V(o_T)|), ranked by hand; chance and oracle are the resample's. A draw that kept
    anything of the full dataset (its V range for v_norm, its Q-table) ranks some resample differently."""
    ds = _lander_dataset(16)
    # One far-off final observation (V = -2000) sets the full dataset's V range; resamples without it have
    # their own, so v_norm ranks them otherwise than the full range would.
    obs = ds.trajectories[5].observations.copy()
    obs[-1, 0] = -200.0
    ds.trajectories[5] = replace(ds.trajectories[5], observations=obs)
    agent = FakeAgent("LunarLander-v3")
    metrics = ["classic", "v_norm", "bellman"]
    iv = bootstrap_intervals(Scorer(agent, ds), metrics, k=3, draws=5, seed=11)
    assert iv.episodes == 16
    rng = np.random.default_rng(11)
    original_ids = np.array([t.episode_id for t in ds.trajectories])
    for d in range(5):
        idx = np.sort(rng.integers(0, 16, size=16))
        # repeated episodes get new ids 0..15 in the order of their original ids (copies in turn)
        new_ids = np.empty(16, np.int64)
        new_ids[np.lexsort((np.arange(16), original_ids[idx]))] = np.arange(16)
        half = Dataset("LunarLander-v3", [replace(ds.trajectories[i], episode_id=int(e)) for i, e in zip(idx, new_ids)])
        fresh = Scorer(agent, half)
        R, L = half.returns(), half.lengths()
        S = R >= 200
        ids = [t.episode_id for t in half.trajectories]
        for m in metrics:
            imp = fresh.score_dataset(m).importance
            top = sorted(range(16), key=lambda i: (-imp[i], ids[i]))[:3]
            got = {f: iv.values[m][f][d] for f in B.FIGURES}
            assert got == pytest.approx({"success_count": S[top].sum(), "mean_return": R[top].mean(),
                                         "mean_length": L[top].mean()}), (d, m)
        assert iv.values["chance"]["success_count"][d] == pytest.approx(3 * S.mean())
        assert iv.values["chance"]["mean_return"][d] == pytest.approx(R.mean())
        best = sorted(range(16), key=lambda i: (-R[i], L[i], ids[i]))[:3]
        assert iv.values["oracle"]["mean_return"][d] == pytest.approx(R[best].mean())
        assert iv.values["oracle"]["mean_length"][d] == pytest.approx(L[best].mean())


# -- the paper's table on a hand-made dataset ----------------------------------------------------
class _FirstDimQ:
    """Q(o, k) = k * o[0] over Acrobot's 3 actions, so dQ(o) = 2 o[0] and classic's I_tau = mean_t 2 o_t[0]."""

    @staticmethod
    def make():
        from xrl_core.metrics.q_estimators import GAMMA_PARAM, QEstimator

        class FirstDimQ(QEstimator):
            name = "first_dim_test"
            PARAMS = (GAMMA_PARAM,)

            def q_observations(self, obs, v_obs):
                return np.asarray(obs, np.float64)[:, :1] * np.arange(3.0)[None, :]

        return FirstDimQ()


def _table_dataset() -> Dataset:
    # o_t[0] of the steps, then o_T[0]; V = 10 o[0], so |V(o_T)| = 1, 4, 2, 3
    # I_tau (classic) = 2 mean_t o_t[0] = 2, 6, 4, 0.5; returns -2, -3, -1, -4; lengths 2, 3, 1, 4
    # Acrobot: success = terminated, and episode 1 was truncated
    return Dataset("Acrobot-v1", [
        make_traj(0, [1.0, 1.0, 0.1], [0, 1], [-1.0, -1.0], terminated=True),
        make_traj(1, [3.0, 3.0, 3.0, 0.4], [0, 1, 2], [-1.0, -1.0, -1.0], truncated=True),
        make_traj(2, [2.0, 0.2], [2], [-1.0], terminated=True),
        make_traj(3, [0.25, 0.25, 0.25, 0.25, 0.3], [0, 0, 1, 2], [-1.0] * 4, terminated=True),
    ], kind="training")


def test_the_papers_table_row_and_its_baselines_by_hand():
    from xrl_core.explain.report import reproduce

    result = reproduce(FakeAgent(gamma=0.5), _table_dataset(), "training", q_estimator=_FirstDimQ.make(),
                       metrics=["classic"], k=2)
    row = result.rows["classic"]
    # ranking 1 (I 6), 2 (4), 0 (2), 3 (0.5); the top 2 are episodes 1 and 2
    assert row.top_episode_ids == (1, 2)
    assert (row.top5_mean_length, row.top5_mean_return) == (2.0, -2.0)
    assert (row.top_k_success_count, row.top5_success_rate) == (1, 0.5)
    # the paper's pick among the top 2: the higher return, episode 2
    assert (row.selected_episode_id, row.selected_return, row.selected_length) == (2, -1.0, 1)
    # Spearman: ranks of I (2, 4, 3, 1) against ranks of the return (3, 2, 4, 1): sum d^2 = 6, rho = 1 - 36/60
    assert row.spearman == pytest.approx(0.4)
    # against 1/|V(o_T)| = (1, 1/4, 1/2, 1/3), ranks (4, 1, 3, 2): sum d^2 = 14, rho = 1 - 84/60
    assert row.v_final["spearman_inverse"] == pytest.approx(-0.4)
    assert row.v_final["top_k_percentiles"] == [100.0, 50.0] and row.v_final["top_k_in_lowest"] == 0
    assert row.warning is None
    # chance: 2 x the success rate 3/4, the mean return and length; oracle: the 2 shortest (episodes 2 and 0)
    base = result.baselines
    assert base["k"] == 2 and base["oracle_by"] == "length"
    assert base["chance"] == pytest.approx({"k": 2, "success_count": 1.5, "mean_return": -2.5, "mean_length": 2.5})
    assert base["oracle"] == pytest.approx({"k": 2, "success_count": 2.0, "mean_return": -1.5, "mean_length": 1.5})
    # |V(o_T)| over all episodes (1, 4, 2, 3) and over the three successes (1, 2, 3)
    vf = result.diagnostics["v_final"]
    assert vf["all"]["median"] == pytest.approx(2.5) and vf["successful"]["median"] == pytest.approx(2.0)
    assert result.diagnostics["v_final_reference"]["success_median"] == pytest.approx(2.0)


def test_dq_coverage_counts_the_steps_where_every_action_has_the_same_q():
    cov = B.dq_coverage(3, 4)
    assert cov == {"steps": 4, "dq_zero_steps": 3, "dq_zero_share": 0.75, "warning": cov["warning"]}
    assert "75% of the 4 steps" in cov["warning"] and "other 25%" in cov["warning"]
    assert B.dq_coverage(2, 4)["warning"] is None  # one half is not above one half
    assert B.dq_coverage(0, 0) == {"steps": 0, "dq_zero_steps": 0, "dq_zero_share": None, "warning": None}


def test_ranking_summary_counts_dq_zero_steps_by_hand(tmp_path):
    """tiny_dataset's Q-table by hand (tests/test_q_estimators.py): the cell of o[0] = 0.25 saw
    actions 0 and 2 (Q 4.5 and 2.75: dQ = 1.75), the cell of 0.75 only action 1 (dQ = 0). Its
    four steps sit in cells L, H, L, L: one step of four has dQ = 0, in memory and streamed."""
    from _metrics_fakes import tiny_dataset

    from xrl_core.data.dataset import save_dataset
    from xrl_core.explain.report import ranking_summary
    from xrl_core.metrics.streaming import stream_scores

    ds, agent = tiny_dataset(), FakeAgent("Acrobot-v1")
    scorer = Scorer(agent, ds)
    scores = scorer.score_dataset("classic")
    np.testing.assert_allclose(np.concatenate([s.delta_q for s in scores.scores]), [1.75, 0.0, 1.75, 1.75])
    cov = ranking_summary(scorer, scores)["q_coverage"]
    assert cov == {"steps": 4, "dq_zero_steps": 1, "dq_zero_share": 0.25, "warning": None}
    path = save_dataset(ds, tmp_path / "d.parquet")
    assert stream_scores(agent, path, ["classic"], chunk_episodes=1)["classic"].export()["q_coverage"] == cov
