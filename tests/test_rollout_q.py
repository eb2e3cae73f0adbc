"""The ``rollout`` Q-estimator: the counterfactual return of each action under the policy that acted.

Known answers: on a deterministic episode played by the policy that continues it, the taken action's
Q is the episode's own discounted return-to-go (to the end), or, with a horizon H, the record's
``sum_{i<H} gamma^i r_{t+i} + gamma^H V(o_{t+H})``; termination adds no V, truncation and the horizon
bootstrap it; sampled continuations are the counterfactual branches' (same seeds) averaged; the
numbers do not depend on the engine and come from the cache the second time.
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from xrl_core.agents.agent import load_agent
from xrl_core.data.assets import bundled
from xrl_core.data.dataset import Dataset, load_dataset
from xrl_core.foundations.errors import InvalidParameterError
from xrl_core.metrics import Scorer, action_indices, make_q_estimator
from xrl_core.metrics import rollout_q as rq
from xrl_core.engines.spec import BranchRollout, BranchSpec
from xrl_core.engines.jobs import run_branches


def _return_to_go(traj, gamma: float) -> np.ndarray:
    return np.array([rq.discounted_return(traj.rewards[t:], gamma) for t in range(traj.length)])


def _taken(q: np.ndarray, agent, traj) -> np.ndarray:
    return q[np.arange(traj.length), action_indices(agent.spec, traj.actions)]


@pytest.fixture(scope="module")
def acrobot():
    """The bundled Acrobot agent and its frozen data: deterministic episodes of that agent."""
    b = bundled("Acrobot-v1")
    agent = load_agent(b.agent, "Acrobot-v1")
    ds = load_dataset(b.dataset("frozen"), env_id="Acrobot-v1")
    return agent, ds, min(ds.trajectories, key=lambda t: t.length)


@pytest.fixture(scope="module")
def lander(tiny_run):
    """A tiny LunarLander agent's frozen data (short deterministic episodes of that agent)."""
    run = tiny_run("LunarLander-v3")
    agent = load_agent(run.agent_path, "LunarLander-v3")
    ds = load_dataset(run.frozen_dataset, env_id="LunarLander-v3")
    return agent, ds, min(ds.trajectories, key=lambda t: t.length)


@pytest.fixture(autouse=True)
def _private_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("XRL_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.delenv("XRL_NO_CACHE", raising=False)


@pytest.mark.parametrize("env", ["acrobot", "lander"])
def test_the_taken_actions_q_is_the_episodes_own_return_to_go(env, request):
    agent, ds, traj = request.getfixturevalue(env)
    assert traj.policy == "deterministic" and traj.terminated
    est = make_q_estimator("rollout", {"horizon": "none"}).fit(agent, ds)
    assert est.source.kind == "final"  # frozen data of the loaded agent, no checkpoints
    q = est.q_trajectory(traj, None)
    assert q.shape == (traj.length, agent.spec.n_actions)
    np.testing.assert_array_equal(_taken(q, agent, traj), _return_to_go(traj, est.gamma))
    assert np.ptp(q, axis=1).max() > 0  # the other actions led elsewhere


def test_with_a_horizon_the_taken_action_adds_the_critic_after_h_steps(acrobot):
    agent, ds, traj = acrobot
    h = 7
    est = make_q_estimator("rollout", {"horizon": h}).fit(agent, ds)
    got = _taken(est.q_trajectory(traj, None), agent, traj)
    v = np.asarray(agent.values(np.array(traj.observations, np.float32)), np.float64)
    g, T = est.gamma, traj.length
    want = [rq.discounted_return(traj.rewards[t:t + h], g) + (g ** h * v[t + h] if t + h < T else 0.0)
            for t in range(T)]  # the episode terminated at T: no V after it
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)


def test_termination_adds_nothing_truncation_and_the_horizon_bootstrap_v():
    """Known answers from hand-made branches: gamma 0.5, V(o) = 10 * o[0]."""
    from types import SimpleNamespace

    from _metrics_fakes import FakeAgent

    agent = FakeAgent(gamma=0.5)
    est = rq.RolloutQ({"horizon": 2}, policy_source=SimpleNamespace(kind="final")).fit(agent)
    obs = np.zeros((2, 6), np.float32)
    obs[-1, 0] = 1.0  # V of the last observation: 10

    def branch(k, terminated, truncated):
        return BranchRollout(BranchSpec.hold(0, k), np.zeros(2), np.array([1.0, 2.0]), obs, terminated, truncated)

    q = est.q_from_branches([branch(0, True, False), branch(1, False, True), branch(2, False, False)], 1)
    np.testing.assert_allclose(q, [[1 + 0.5 * 2, 1 + 0.5 * 2 + 0.25 * 10, 1 + 0.5 * 2 + 0.25 * 10]])


def test_sampled_continuations_are_the_branches_seeded_as_counterfactuals_are(lander):
    agent, ds, traj = lander
    n, h, seed = 3, 12, 5
    est = make_q_estimator("rollout", {"horizon": h, "samples": n, "seed": seed}).fit(agent, ds)
    q = est.q_trajectory(traj, None)
    t, K = traj.length // 2, agent.spec.n_actions
    specs = [BranchSpec.hold(t, k, 1, s, t + h) for k in range(K) for s in range(n)]
    played = run_branches(agent, traj, specs, stochastic=True, seed=seed, engine="inline", workers=1)
    np.testing.assert_array_equal(q[t], est.q_from_branches(played, 1)[0])
    mode = make_q_estimator("rollout", {"horizon": h}).fit(agent, ds).q_trajectory(traj, None)
    assert not np.array_equal(q, mode)


def test_the_numbers_do_not_depend_on_the_engine_and_are_cached_by_content(lander, monkeypatch):
    import xrl_core.engines.jobs as rollouts

    agent, ds, traj = lander
    params = {"horizon": 10, "hold": 2}
    inline = make_q_estimator("rollout", params).fit(agent, ds)
    inline.engine = "inline"
    tree = make_q_estimator("rollout", params).fit(agent, ds)
    tree.engine = "tree"
    monkeypatch.setenv("XRL_NO_CACHE", "1")
    q_inline, q_tree = inline.q_trajectory(traj, None), tree.q_trajectory(traj, None)
    np.testing.assert_array_equal(q_inline, q_tree)
    monkeypatch.delenv("XRL_NO_CACHE")
    assert np.array_equal(tree.q_trajectory(traj, None), q_tree)  # played, then stored

    def no_play(*a, **k):
        raise AssertionError("played again: the cache was not used")

    monkeypatch.setattr(rq, "run_branch_jobs", no_play)  # where the estimator looks it up
    assert np.array_equal(inline.q_trajectory(traj, None), q_tree)  # the other engine reads the same entry
    with pytest.raises(AssertionError, match="played again"):  # other parameters: another entry
        make_q_estimator("rollout", {**params, "horizon": 11}).fit(agent, ds).q_trajectory(traj, None)
    with pytest.raises(AssertionError, match="played again"):  # another trajectory: another entry
        other = dataclasses.replace(traj, rewards=traj.rewards + 1.0)
        inline.q_trajectory(other, None)


@pytest.mark.slow
def test_the_policy_that_acted_plays_on_a_checkpoints_deterministic_episode():
    """A deterministic training episode of checkpoint 3: continued by that checkpoint (the default),
    the taken action's Q is its return-to-go; continued by the final agent it is not."""
    b = bundled("LunarLander-v3")
    agent = load_agent(b.agent, "LunarLander-v3")
    ds = load_dataset(b.dataset("training"), env_id="LunarLander-v3")
    traj = ds.by_id(541)
    assert traj.policy == "deterministic" and traj.checkpoint_ids == (3,) and traj.terminated
    sub = Dataset(env_id=ds.env_id, trajectories=[traj], kind=ds.kind, path=ds.path, agent_sha256=ds.agent_sha256,
                  checkpoints=ds.checkpoints, metadata=ds.metadata)
    h = 40
    est = make_q_estimator("rollout", {"horizon": h}).fit(agent, sub)
    assert est.source.kind == "episode"
    got = _taken(est.q_trajectory(traj, None), agent, traj)
    v = np.asarray(agent.values(np.array(traj.observations, np.float32)), np.float64)
    g, T = est.gamma, traj.length
    want = [rq.discounted_return(traj.rewards[t:t + h], g) + (g ** h * v[t + h] if t + h < T else 0.0)
            for t in range(T)]
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-9)
    final = make_q_estimator("rollout", {"horizon": h, "policy": "final"}).fit(agent, sub)
    assert not np.allclose(_taken(final.q_trajectory(traj, None), agent, traj), want)


def test_rollout_importance_is_the_classic_delta_q_of_the_scorer(acrobot):
    agent, ds, traj = acrobot
    others = sorted(ds.trajectories, key=lambda t: t.length)[1:3]
    got = rq.rollout_importance(agent, ds, [traj.episode_id, *others], {"horizon": 5})
    assert sorted(got) == sorted([traj.episode_id, *(t.episode_id for t in others)])
    scorer = Scorer(agent, ds, "rollout", {"horizon": 5})
    for t in [traj, *others]:
        np.testing.assert_array_equal(got[t.episode_id], scorer.score_trajectory(t, "classic").delta_q)


def test_parameters_and_their_errors():
    assert make_q_estimator("rollout").params["horizon"] == rq.DEFAULT_HORIZON
    assert make_q_estimator("rollout", {"horizon": "none"}).params["horizon"] == 0
    assert make_q_estimator("rollout", {"horizon": "0"}).params["horizon"] == 0
    with pytest.raises(InvalidParameterError, match="hold .* longer than the horizon"):
        make_q_estimator("rollout", {"horizon": 3, "hold": 4})
    with pytest.raises(InvalidParameterError, match="policy"):
        make_q_estimator("rollout", {"policy": "mine"})
    with pytest.raises(InvalidParameterError, match="drop --stream"):
        make_q_estimator("rollout").fit(load_agent(bundled("Acrobot-v1").agent, "Acrobot-v1"))
    est = make_q_estimator("rollout")
    assert est.obs_only is False and est.branches is True


def test_the_cost_counts_steps_actions_samples_and_the_horizon():
    from xrl_core.envs.spec import get_env_spec

    spec = get_env_spec("LunarLander-v3")
    c = rq.rollout_cost(spec, [3, 100], {"horizon": 2, "samples": 2})
    assert c["branches"] == 103 * 4 * 2
    assert c["branch_steps"] == ((1 + 2 + 2) + (1 + 2 * 99)) * 4 * 2
    assert rq.rollout_cost(spec, [3], {"horizon": 0})["branch_steps"] == (1 + 2 + 3) * 4
    assert c["seconds"] == pytest.approx(c["branch_steps"] / c["steps_per_s"])


def test_rank_and_inspect_take_the_rollout_estimator_and_stream_refuses_it_in_one_line(acrobot, tmp_path, capsys):
    from xrl_core.cli.main import main
    from xrl_core.data.dataset import save_dataset

    agent, ds, _ = acrobot
    small = Dataset(env_id=ds.env_id, trajectories=sorted(ds.trajectories, key=lambda t: t.length)[:3], kind="frozen",
                    agent_sha256=ds.agent_sha256)
    path = tmp_path / "small.parquet"
    save_dataset(small, path)
    base = ["--env", "Acrobot-v1", "--dataset", str(path), "--q-estimator", "rollout", "--q-param", "horizon=5"]
    assert main(["rank", *base, "--json"]) == 0
    ranked = json.loads(capsys.readouterr().out)
    assert ranked["q_estimator"]["name"] == "rollout" and ranked["q_estimator"]["params"]["horizon"] == 5
    assert ranked["q_estimator"]["policy"] == "final"
    first = ranked["trajectories"][0]["episode_id"]
    assert main(["inspect", *base, "--trajectory", str(first), "--json"]) == 0
    steps = json.loads(capsys.readouterr().out)["steps"]
    want = rq.rollout_importance(agent, small, [first], {"horizon": 5})[first]
    np.testing.assert_array_equal([s["delta_q"] for s in steps], want)
    assert main(["rank", *base, "--stream"]) == 2
    captured = capsys.readouterr().err
    assert "drop --stream" in captured.strip().splitlines()[-1] and "rollout" in captured
    assert "%|" not in captured  # refused before the first pass (no progress drawn)


def test_trajectories_play_together_in_chunks_of_bounded_size_and_the_scorer_asks_once(acrobot, monkeypatch):
    import xrl_core.engines.jobs as rollouts

    agent, ds, _ = acrobot
    trajs = sorted(ds.trajectories, key=lambda t: t.length)[:3]
    small = Dataset(env_id=ds.env_id, trajectories=trajs, kind="frozen", agent_sha256=ds.agent_sha256)
    monkeypatch.setenv("XRL_NO_CACHE", "1")
    runs, real = [], rollouts.run_branch_jobs
    monkeypatch.setattr(rq, "run_branch_jobs", lambda agent, jobs, **k: runs.append(len(jobs)) or real(agent, jobs, **k))
    together = make_q_estimator("rollout", {"horizon": 5}).fit(agent, small).q_trajectories(trajs)
    assert runs == [3]
    monkeypatch.setattr(rq, "CHUNK_STEPS", 1)  # every trajectory a chunk of its own
    seen = []
    apart = make_q_estimator("rollout", {"horizon": 5}).fit(agent, small).q_trajectories(trajs, lambda d, n: seen.append((d, n)))
    assert runs == [3, 1, 1, 1]
    for a, b in zip(together, apart):
        np.testing.assert_array_equal(a, b)
    total = sum(t.length for t in trajs) * agent.spec.n_actions
    assert seen[-1] == (total, total) and [d for d, _ in seen] == sorted(d for d, _ in seen)
    runs.clear()
    monkeypatch.setattr(rq, "CHUNK_STEPS", 10**9)
    scores = Scorer(agent, small, "rollout", {"horizon": 5}).score_dataset("classic")
    assert runs == [3]  # every trajectory in one engine run, not one run each
    for s, q in zip(scores.scores, together):
        np.testing.assert_array_equal(s.inputs.q_t, q)
