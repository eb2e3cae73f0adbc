"""Q-estimators: the tabular Q-table on a hand-made dataset, lookahead against an independent
one-step computation, native's refusal of a critic-only agent, and bad input."""

from __future__ import annotations

import numpy as np
import pytest
from _metrics_fakes import FakeAgent, make_traj, one_step_q, real_prefix, tiny_dataset

from xrl_core.envs.spec import get_env_spec
from xrl_core.foundations.errors import (
    InvalidParameterError,
    ReplayMismatchError,
    UnknownNameError,
    UnsupportedSpaceError,
)
from xrl_core.metrics import Q_ESTIMATORS, action_indices, agent_gamma, make_q_estimator
from xrl_core.metrics import q_estimators as qe
from xrl_core.data.trajectory import Trajectory

UNIT_RANGE = (np.zeros(6), np.ones(6))  # bins of 1/2 on every dim: 0.25 -> bin 0, 0.75 -> bin 1


def _tabular(unseen="mean_seen", **params):
    est = qe.TabularQ({"bins": 2, "unseen": unseen, **params}, obs_range=UNIT_RANGE)
    return est.fit(FakeAgent(gamma=0.5), tiny_dataset())


def _obs(first: float, fill: float = 0.25) -> np.ndarray:
    o = np.full((1, 6), fill, np.float32)
    o[0, 0] = first
    return o


# Worked out by hand (gamma 0.5, V(o) = 10 * o[0]):
#   episode 0: (c0, a0) 1 + 0.5 * V(0.75) = 4.75;  (c1, a1) 2 + 0 (terminated) = 2
#   episode 1: (c0, a0) 3 + 0.5 * V(0.25) = 4.25;  (c0, a2) -1 + 0.5 * V(0.75) = 2.75 (truncated: bootstraps)
#   cell c0 (o[0] = 0.25): a0 = mean(4.75, 4.25) = 4.5, a1 unseen, a2 = 2.75
#   cell c1 (o[0] = 0.75): a1 = 2, a0 and a2 unseen
def test_tabular_cell_means_by_hand():
    est = _tabular()
    c0, c1 = est.cell_ids(_obs(0.25))[0], est.cell_ids(_obs(0.75))[0]
    row0 = est.table[np.searchsorted(est.cells, c0)]
    row1 = est.table[np.searchsorted(est.cells, c1)]
    np.testing.assert_allclose(row0, [4.5, (4.5 + 2.75) / 2, 2.75])  # mean_seen fills a1
    np.testing.assert_allclose(row1, [2.0, 2.0, 2.0])
    np.testing.assert_array_equal(est.counts[np.searchsorted(est.cells, c0)], [2, 0, 1])
    np.testing.assert_array_equal(est.counts[np.searchsorted(est.cells, c1)], [0, 1, 0])


@pytest.mark.parametrize("unseen,c0,c1", [
    ("mean_seen", [4.5, 3.625, 2.75], [2.0, 2.0, 2.0]),
    ("v", [4.5, 2.5, 2.75], [7.5, 2.0, 7.5]),  # V(o) of the observation asked about
    ("zero", [4.5, 0.0, 2.75], [0.0, 2.0, 0.0]),
])
def test_tabular_unseen_rules(unseen, c0, c1):
    est = _tabular(unseen)
    q = est.q_observations(np.concatenate([_obs(0.25), _obs(0.75)]), np.array([2.5, 7.5]))
    np.testing.assert_allclose(q, [c0, c1])


@pytest.mark.parametrize("unseen,expected", [("mean_seen", 7.0), ("v", 7.0), ("zero", 0.0)])
def test_tabular_cell_never_seen(unseen, expected):
    est = _tabular(unseen)
    q = est.q_observations(_obs(0.25, fill=0.75), np.array([7.0]))  # other dims in bin 1: a new cell
    np.testing.assert_allclose(q, [[expected] * 3])


def test_tabular_bins_are_equal_width_and_values_outside_the_range_fall_into_the_edge_bins():
    est = _tabular()  # bins of 1/2 over [0, 1] on every dimension
    cell = lambda x: int(est.cell_ids(_obs(x))[0])
    assert cell(0.0) == cell(0.49) == cell(-7.0) == cell(0.25)
    assert cell(0.5) == cell(1.0) == cell(3.0) == cell(0.75) != cell(0.25)
    # the taken actions' Q far outside the range are the edge cells' means
    q = est.q_observations(np.concatenate([_obs(-7.0), _obs(3.0)]), np.array([0.0, 0.0]))
    np.testing.assert_allclose(q, [[4.5, 3.625, 2.75], [2.0, 2.0, 2.0]])


def test_tabular_q_trajectory_uses_the_table():
    est = _tabular()
    traj = tiny_dataset().trajectories[0]
    q = est.q_trajectory(traj, FakeAgent().values(traj.observations))
    np.testing.assert_allclose(q, [[4.5, 3.625, 2.75], [2.0, 2.0, 2.0]])


def test_tabular_range_from_percentiles_and_record():
    ds = tiny_dataset()
    est = qe.TabularQ().fit(FakeAgent(gamma=0.5), ds)
    obs = np.concatenate([t.observations for t in ds.trajectories])
    np.testing.assert_allclose(est.low[0], np.percentile(obs[:, 0], 1))
    np.testing.assert_allclose(est.high[0], np.percentile(obs[:, 0], 99))
    # constant dims are widened to +-1/2 around their value
    np.testing.assert_allclose(est.low[1:], 0.25 - 0.5)
    np.testing.assert_allclose(est.high[1:], 0.25 + 0.5)
    rec = est.record()
    assert rec["name"] == "tabular"
    assert rec["params"] == {"bins": 10, "percentile_low": 1.0, "percentile_high": 99.0, "unseen": "mean_seen", "gamma": 0.5}
    assert rec["fitted_on"]["transitions"] == 4 and rec["fitted_on"]["dataset"] == ds.content_key()


def test_gamma_defaults_to_the_agents_own():
    assert agent_gamma(FakeAgent(gamma=0.999)) == 0.999
    assert agent_gamma(FakeAgent(gamma=None)) == 0.99
    assert qe.TabularQ().fit(FakeAgent(gamma=0.9), tiny_dataset()).gamma == 0.9
    assert qe.TabularQ({"gamma": 0.3}).fit(FakeAgent(gamma=0.9), tiny_dataset()).gamma == 0.3


def test_action_indices_match_grid_index():
    spec = get_env_spec("LunarLanderContinuous-v3")
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, size=(50, 2)).astype(np.float32)
    expected = [spec.grid_index(a) for a in actions]
    np.testing.assert_array_equal(action_indices(spec, actions), expected)
    np.testing.assert_array_equal(action_indices(get_env_spec("Acrobot-v1"), [2, 0, 1]), [2, 0, 1])


def test_continuous_tabular_uses_the_grid():
    agent = FakeAgent("LunarLanderContinuous-v3", gamma=0.5)
    obs = np.zeros((3, 8), np.float32)
    obs[:, 0] = [0.1, 0.2, 0.3]
    traj = Trajectory(episode_id=0, seed=0, observations=obs, actions=np.array([[0.9, -0.8], [0.1, 0.05]], np.float32),
                      rewards=np.array([1.0, 1.0]), terminated=True, truncated=False)
    from xrl_core.data.dataset import Dataset

    est = qe.TabularQ().fit(agent, Dataset("LunarLanderContinuous-v3", [traj]))
    q = est.q_trajectory(traj, agent.values(obs))
    assert q.shape == (2, 9)
    # (0.9, -0.8) is nearest grid point (+1, -1), index 6; (0.1, 0.05) nearest (0, 0), index 4
    assert q[0, 6] == pytest.approx(1.0 + 0.5 * 2.0) and q[1, 4] == pytest.approx(1.0)


# -- lookahead ----------------------------------------------------------------------------------
def _linear_agent(env_id: str, gamma: float = 0.9) -> FakeAgent:
    d = 6 if env_id.startswith("Acrobot") else 8
    w = np.linspace(1.0, 2.0, d)
    return FakeAgent(env_id, gamma=gamma, value_fn=lambda o: o @ w)


@pytest.mark.parametrize("route", ["restore", "fork"])
def test_lookahead_acrobot_matches_independent_one_step(route):
    traj = real_prefix("Acrobot-v1", 20)
    agent = _linear_agent("Acrobot-v1")
    est = make_q_estimator("lookahead", {"route": route}).fit(agent)
    q = est.q_trajectory(traj, agent.values(traj.observations))
    np.testing.assert_allclose(q, one_step_q("Acrobot-v1", traj, agent, 0.9), rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("env_id,steps", [("LunarLander-v3", 12), ("LunarLanderContinuous-v3", 5)])
def test_lookahead_lunar_lander_fork_matches_independent_one_step(env_id, steps):
    traj = real_prefix(env_id, steps)
    agent = _linear_agent(env_id)
    est = make_q_estimator("lookahead", {"route": "fork"}).fit(agent)
    q = est.q_trajectory(traj, agent.values(traj.observations))
    np.testing.assert_allclose(q, one_step_q(env_id, traj, agent, 0.9), rtol=1e-12, atol=1e-12)


def test_lookahead_terminal_branches_do_not_bootstrap():
    traj = real_prefix("LunarLander-v3", 400, seed=1)  # a random lander crashes well before 400 steps
    assert traj.terminated
    agent = _linear_agent("LunarLander-v3")
    est = make_q_estimator("lookahead", {"route": "fork"}).fit(agent)
    rewards, next_obs, terminated = est.branches(traj)
    q = est.q_trajectory(traj, agent.values(traj.observations))
    v_next = agent.values(next_obs.reshape(-1, 8)).reshape(terminated.shape)
    expected = rewards + 0.9 * np.where(terminated, 0.0, v_next)
    a = traj.actions
    # the taken action's Q is the recorded step: the last one terminated, so it is the reward alone
    assert q[-1, a[-1]] == pytest.approx(traj.rewards[-1])
    mask = np.ones_like(q, bool)
    mask[np.arange(traj.length), a] = False
    np.testing.assert_allclose(q[mask], expected[mask])
    # a lander about to crash crashes whatever it does in its last step
    assert terminated[-1][mask[-1]].all()


def test_lookahead_branches_are_cached(monkeypatch):
    traj = real_prefix("LunarLander-v3", 6)
    agent = _linear_agent("LunarLander-v3")
    est = make_q_estimator("lookahead", {"route": "fork"}).fit(agent)
    first = est.q_trajectory(traj, agent.values(traj.observations))

    def boom(*a, **k):
        raise AssertionError("branched again instead of reading the cache")

    monkeypatch.setattr(qe, "fork_branches", boom)
    np.testing.assert_array_equal(est.q_trajectory(traj, agent.values(traj.observations)), first)


@pytest.mark.parametrize("route", ["restore", "fork"])
def test_lookahead_refuses_a_trajectory_that_does_not_replay(route):
    traj = real_prefix("Acrobot-v1", 8)
    obs = traj.observations.copy()
    obs[5, 0] += 0.01
    bad = Trajectory(episode_id=9, seed=traj.seed, observations=obs, actions=traj.actions, rewards=traj.rewards,
                     terminated=False, truncated=False)
    agent = _linear_agent("Acrobot-v1")
    est = make_q_estimator("lookahead", {"route": route}).fit(agent)
    with pytest.raises(ReplayMismatchError):
        est.q_trajectory(bad, agent.values(bad.observations))


def test_lookahead_records_route_and_gamma():
    rec = make_q_estimator("lookahead").fit(_linear_agent("Acrobot-v1", gamma=0.95)).record()
    assert rec["name"] == "lookahead" and rec["params"]["gamma"] == 0.95 and rec["params"]["route"] == "auto"


# -- native -------------------------------------------------------------------------------------
def test_native_refuses_a_ppo_agent():
    with pytest.raises(UnsupportedSpaceError, match="tabular or lookahead"):
        make_q_estimator("native").fit(FakeAgent(algorithm="PPO"))


def test_native_reads_the_q_network():
    agent = FakeAgent(algorithm="DQN", q_fn=lambda o: np.stack([o[:, 0], 2 * o[:, 0], -o[:, 0]], axis=1))
    est = make_q_estimator("native").fit(agent)
    traj = make_traj(0, [1.0, 2.0, 3.0], [0, 1], [0.0, 0.0])
    np.testing.assert_allclose(est.q_trajectory(traj, agent.values(traj.observations)), [[1, 2, -1], [2, 4, -2]])


# -- bad input ----------------------------------------------------------------------------------
def test_unknown_estimator_lists_valid_names():
    with pytest.raises(UnknownNameError) as err:
        make_q_estimator("tabluar")
    msg = str(err.value)
    assert all(name in msg for name in ("tabular", "lookahead", "native")) and "Did you mean 'tabular'" in msg


@pytest.mark.parametrize("name,params,match", [
    ("tabular", {"bins": 0}, "at least 1"),
    ("tabular", {"bins": 2.5}, "whole number"),
    ("tabular", {"unseen": "max"}, "must be one of"),
    ("tabular", {"gamma": 1.5}, "at most 1"),
    ("lookahead", {"route": "teleport"}, "must be one of"),
    ("native", {"bins": 3}, "no parameter 'bins'"),
])
def test_bad_estimator_parameters(name, params, match):
    with pytest.raises(InvalidParameterError, match=match):
        make_q_estimator(name, params)


def test_tabular_needs_a_dataset_with_transitions():
    with pytest.raises(InvalidParameterError):
        qe.TabularQ().fit(FakeAgent())


def test_every_estimator_declares_parameters():
    for name, cls in Q_ESTIMATORS.items():
        assert cls.name == name and cls.__doc__
        assert any(p.name == "gamma" for p in cls.PARAMS)


@pytest.mark.parametrize("route", ["fork", "restore"])
def test_lookahead_steps_grid_actions_of_one_effect_once_with_the_same_bits(route, monkeypatch):
    """LunarLanderContinuous's grid holds 3 pairs of actions the env treats alike (main -1 or 0: engine
    off); each pair is stepped once and copied, and the branches equal stepping all 9, bit for bit."""
    from xrl_core.metrics import lookahead_pool

    env_id = "LunarLanderContinuous-v3"
    assert (lookahead_pool.same_as_earlier(get_env_spec(env_id)) >= 0).sum() == 3
    traj = real_prefix(env_id, 30 if route == "fork" else 8, seed=4)
    agent = _linear_agent(env_id)
    est = make_q_estimator("lookahead", {"route": route}).fit(agent)
    fewer = est._branch_all(traj)
    monkeypatch.setattr(lookahead_pool, "same_as_earlier", lambda spec: np.full(spec.n_actions, -1, np.int64))
    every = est._branch_all(traj)
    for a, b in zip(fewer, every):
        assert a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()
