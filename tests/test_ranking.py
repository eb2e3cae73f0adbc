"""Trajectory importance, ranking, the paper's selection rule, and the Scorer end to end on small data."""

from __future__ import annotations

import numpy as np
import pytest
from _metrics_fakes import FakeAgent, make_traj, real_prefix, tiny_dataset

from xrl_core.data.dataset import Dataset
from xrl_core.foundations.errors import (
    DatasetError,
    InvalidParameterError,
    SpaceMismatchError,
    TrajectoryNotFoundError,
    XRLError,
)
from xrl_core.metrics import (
    RankedTrajectory,
    Scorer,
    rank_order,
    report_metrics,
    score_dataset,
    score_trajectory,
    select_best,
    trajectory_importance,
)


def test_trajectory_importance_aggregates():
    x = np.array([1.0, 3.0, 2.0])
    assert trajectory_importance(x) == 2.0
    assert trajectory_importance(x, "sum") == 6.0
    assert trajectory_importance(x, "max") == 3.0
    assert trajectory_importance(np.zeros(0)) == 0.0
    with pytest.raises(InvalidParameterError, match="mean, sum, max"):
        trajectory_importance(x, "median")


def test_rank_order_descending_ties_to_lower_id():
    order = rank_order(np.array([1.0, 2.0, 2.0, 0.0]), np.array([5, 9, 3, 1]))
    np.testing.assert_array_equal(order, [2, 1, 0, 3])


def test_rank_order_refuses_nan():
    with pytest.raises(XRLError, match="non-finite"):
        rank_order(np.array([1.0, np.nan]), np.array([0, 1]))


def _ranked(returns, lengths):
    return [RankedTrajectory(rank=i + 1, episode_id=100 + i, importance=10.0 - i, episode_return=r, length=n, success=False)
            for i, (r, n) in enumerate(zip(returns, lengths))]


def test_select_best_highest_return_then_shortest():
    ranked = _ranked([10, 50, 50, 20, 5, 1000], [100, 300, 200, 50, 10, 5])
    pick = select_best(ranked, k=5)
    assert pick.episode_id == 102  # return 50 twice; 200 steps beats 300; the 1000 is outside the top 5
    assert select_best(ranked, k=6).episode_id == 105
    assert select_best(ranked, k=50).episode_id == 105
    assert select_best(_ranked([7, 7], [9, 9]), k=2).episode_id == 100  # full tie: the higher rank
    with pytest.raises(InvalidParameterError):
        select_best(ranked, k=0)
    with pytest.raises(DatasetError):
        select_best([], k=5)


# -- the Scorer on the hand-made dataset of test_q_estimators ------------------------------------
# Q-table (gamma 0.5, V = 10 o[0]): cell o[0]=0.25 -> [4.5, 3.625, 2.75]; cell o[0]=0.75 -> [2, 2, 2].
# Episode 0 visits (0.25, 0.75), o_T = 0.25: dQ = [1.75, 0], V = [2.5, 7.5 | 2.5]
# Episode 1 visits (0.25, 0.25), o_T = 0.75: dQ = [1.75, 1.75], V = [2.5, 2.5 | 7.5]
@pytest.fixture
def scorer():
    return Scorer(FakeAgent(gamma=0.5), tiny_dataset(), "tabular")


def test_per_step_values_by_hand(scorer):
    s0 = scorer.score_trajectory(0, "v_goal")
    np.testing.assert_allclose(s0.delta_q, [1.75, 0.0])
    np.testing.assert_allclose(s0.radical, [1.0, 3.0])  # |V(o_t) / V(o_T)| = 2.5/2.5, 7.5/2.5
    np.testing.assert_allclose(s0.importance, [1.75, 0.0])
    assert s0.trajectory_importance == pytest.approx(0.875)
    s1 = scorer.score_trajectory(1, "v_goal")
    np.testing.assert_allclose(s1.importance, [1.75 / 3, 1.75 / 3])


def test_bellman_through_the_scorer_uses_the_estimators_gamma_and_the_episode_end(scorer):
    # gamma 0.5 (the agent's). Episode 0 (terminated): t0 |4.5 - (1 + 0.5 * Q(s1, a1) = 2)| = 2.5;
    # t1 |2 - (2 + 0)| = 0 (nothing after termination). Episode 1 (truncated): t0 |4.5 - (3 + 0.5 * 2.75)| = 0.125;
    # t1 |2.75 - (-1 + 0.5 * V(o_T) = 3.75)| = 0 (V(o_T) bootstraps the cut).
    s0, s1 = scorer.score_trajectory(0, "bellman"), scorer.score_trajectory(1, "bellman")
    np.testing.assert_allclose(s0.radical, [2.5, 0.0])
    np.testing.assert_allclose(s1.radical, [0.125, 0.0], atol=1e-12)
    assert s0.trajectory_importance == pytest.approx(1.75 * 2.5 / 2)
    assert s1.trajectory_importance == pytest.approx(1.75 * 0.125 / 2)


def test_ranking_by_hand(scorer):
    vg = scorer.score_dataset("v_goal")
    assert [r.episode_id for r in vg.ranking()] == [0, 1]
    np.testing.assert_allclose(vg.importance, [0.875, 1.75 / 3])
    cl = scorer.score_dataset("classic")
    assert [r.episode_id for r in cl.ranking()] == [1, 0]  # dQ means 1.75 vs 0.875
    assert scorer.score_dataset("v_goal", aggregate="sum").importance[1] == pytest.approx(3.5 / 3)
    assert scorer.score_dataset("v_goal", aggregate="max").importance[0] == pytest.approx(1.75)
    r = cl.ranking()[0]
    assert (r.rank, r.episode_return, r.length, r.success) == (1, 2.0, 2, False)  # Acrobot: success = terminated
    assert cl.ranking()[1].success is True


def test_selection_among_top_k(scorer):
    cl = scorer.score_dataset("classic")
    assert cl.select(k=1).episode_id == 1
    # returns are 3 (episode 0) and 2 (episode 1): among both, episode 0 is the better outcome
    assert cl.select(k=2).episode_id == 0


def test_scores_carry_their_record(scorer):
    rec = scorer.score_dataset("kl:gaussian").record
    assert rec["q_estimator"]["name"] == "tabular" and rec["q_estimator"]["params"]["gamma"] == 0.5
    assert rec["dataset"] == tiny_dataset().content_key()
    assert rec["env_id"] == "Acrobot-v1"


def test_a_new_trajectory_is_scored_with_the_fitted_table(scorer):
    # same id as a dataset episode but other content: scored as a new trajectory
    branch = make_traj(0, [0.75, 0.25], [1], [0.0], terminated=True)
    s = scorer.score_trajectory(branch, "classic")
    np.testing.assert_allclose(s.inputs.q_t, [[2.0, 2.0, 2.0]])
    assert s.trajectory_importance == 0.0
    other = make_traj(7, [0.25, 0.25], [2], [1.0], terminated=True)
    np.testing.assert_allclose(scorer.score_trajectory(other, "classic").delta_q, [1.75])


def test_unknown_trajectory_id(scorer):
    with pytest.raises(TrajectoryNotFoundError, match="episode 42 is not in this dataset"):
        scorer.score_trajectory(42)


def test_agent_for_another_env():
    with pytest.raises(SpaceMismatchError, match="LunarLander-v3"):
        Scorer(FakeAgent("LunarLander-v3"), tiny_dataset())


def test_new_trajectory_of_another_shape(scorer):
    from xrl_core.data.trajectory import Trajectory

    bad = Trajectory(episode_id=5, seed=0, observations=np.zeros((2, 8), np.float32), actions=np.array([0]),
                     rewards=np.array([0.0]), terminated=True, truncated=False)
    with pytest.raises(DatasetError, match="shape"):
        scorer.score_trajectory(bad)


# -- never NaN -----------------------------------------------------------------------------------
def _flat_dataset():
    """Zero critic, one-hot policy, single-step and longer episodes: every degenerate case at once."""
    trajs = [make_traj(0, [0.5, 0.5], [1], [-1.0], terminated=True),
             make_traj(1, [0.5, 0.5, 0.5], [0, 2], [0.0, 0.0], truncated=True),
             make_traj(2, [0.5, 0.5], [2], [5.0], terminated=True)]
    return Dataset("Acrobot-v1", trajs)


def test_degenerate_dataset_gives_finite_rankings_for_every_metric():
    one_hot = lambda o: np.tile([0.0, 1.0, 0.0], (len(o), 1))  # noqa: E731
    agent = FakeAgent(gamma=0.99, value_fn=lambda o: np.zeros(len(o)), probs_fn=one_hot)
    scorer = Scorer(agent, _flat_dataset())
    for spec in report_metrics():
        scores = scorer.score_dataset(spec)
        assert np.all(np.isfinite(scores.importance)), spec.label
        assert len(scores.ranking()) == 3
        for s in scores.scores:
            assert np.all(np.isfinite(s.radical)) and np.all(np.isfinite(s.importance))


def test_single_step_episodes(scorer):
    ds = Dataset("Acrobot-v1", [make_traj(i, [0.1 * i, 0.2], [i % 3], [float(i)], terminated=True) for i in range(4)])
    sc = Scorer(FakeAgent(gamma=0.5), ds)
    for spec in report_metrics():
        scores = sc.score_dataset(spec)
        assert np.all(np.isfinite(scores.importance)) and all(s.length == 1 for s in scores.scores)


def test_one_call_helpers_match_the_scorer(scorer):
    ds = tiny_dataset()
    a = score_dataset(FakeAgent(gamma=0.5), ds, "naive")
    np.testing.assert_allclose(a.importance, scorer.score_dataset("naive").importance)
    b = score_trajectory(FakeAgent(gamma=0.5), ds, 1, "bellman")
    np.testing.assert_allclose(b.importance, scorer.score_trajectory(1, "bellman").importance)


def test_steps_for_inspect(scorer):
    from xrl_core.envs.spec import get_env_spec

    traj = tiny_dataset().by_id(0)
    steps = scorer.score_trajectory(0, "v_goal").steps(get_env_spec("Acrobot-v1"), traj.actions)
    assert [s["t"] for s in steps] == [0, 1]
    assert set(steps[0]) == {"t", "action", "action_index", "reward", "value", "probs", "q", "delta_q", "radical", "importance"}
    assert steps[0]["q"] == [4.5, 3.625, 2.75] and steps[1]["action"] == 1 and steps[0]["importance"] == 1.75


def test_critical_steps(scorer):
    s = scorer.score_trajectory(0, "v_goal")
    np.testing.assert_array_equal(s.critical_steps(1), [0])
    np.testing.assert_array_equal(s.critical_steps(5), [0, 1])


def test_agent_outputs_are_cached_per_agent_and_dataset():
    agent = FakeAgent(gamma=0.5)
    agent.sha256 = "f" * 64
    Scorer(agent, tiny_dataset())
    calls = agent.value_calls
    Scorer(agent, tiny_dataset())
    assert agent.value_calls == calls  # V of every dataset observation came from the disk cache


def test_lookahead_scorer_on_real_acrobot_steps():
    w = np.linspace(1.0, 2.0, 6)
    agent = FakeAgent(gamma=0.9, value_fn=lambda o: o @ w)
    ds = Dataset("Acrobot-v1", [real_prefix("Acrobot-v1", 6, seed=s, episode_id=s) for s in (1, 2)])
    scorer = Scorer(agent, ds, "lookahead")
    scores = scorer.score_dataset("v_goal")
    assert len(scores.ranking()) == 2 and np.all(np.isfinite(scores.importance))
    direct = scorer.estimator.q_trajectory(ds.trajectories[0], agent.values(ds.trajectories[0].observations))
    np.testing.assert_allclose(scores.scores[0].inputs.q_t, direct)


def test_a_torn_cache_file_is_recomputed_not_trusted(tmp_path, monkeypatch):
    from xrl_core.foundations.cache import cache_dir

    monkeypatch.setenv("XRL_CACHE_DIR", str(tmp_path / "cache"))
    agent = FakeAgent(gamma=0.5)
    agent.sha256 = "e" * 64
    first = Scorer(agent, tiny_dataset()).score_dataset("v_goal").importance
    for f in (cache_dir() / "agent_outputs").glob("*.npz"):
        f.write_bytes(b"not an npz")
    again = Scorer(agent, tiny_dataset()).score_dataset("v_goal").importance
    np.testing.assert_array_equal(first, again)
