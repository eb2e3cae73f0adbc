"""End to end through the CLI with every supported algorithm: SAC on Pendulum-v1, TD3 on the continuous
lander, DQN and A2C on CartPole-v1 (collect, rank, inspect, explain, render), agents trained here.

Pendulum-v1 and CartPole-v1 are not registered by xrl: their specs are derived from Gymnasium's."""

from __future__ import annotations

import json

import numpy as np
import pytest

from xrl_core.cli.main import main
from xrl_core.envs.spec import get_env_spec

pytestmark = pytest.mark.slow


def _train(algo: str, env_id: str, steps: int, out, **kwargs):
    import copy

    import stable_baselines3 as sb3
    import torch

    model = getattr(sb3, algo)("MlpPolicy", env_id, seed=0, device="cpu", **copy.deepcopy(kwargs))
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # small networks: more threads only contend (as xrl_core.training.presets does)
    try:
        model.learn(steps)
    finally:
        torch.set_num_threads(threads)
    path = out / f"{algo.lower()}.zip"
    model.save(path)
    return path, model


OFF_POLICY = {"learning_starts": 200, "batch_size": 64, "policy_kwargs": {"net_arch": [64, 64]}}
RUNS = {
    "SAC": ("Pendulum-v1", 1000, OFF_POLICY),
    "TD3": ("LunarLanderContinuous-v3", 1000, OFF_POLICY),
    "DQN": ("CartPole-v1", 1000, OFF_POLICY),
    "A2C": ("CartPole-v1", 1000, {"n_steps": 16, "policy_kwargs": {"net_arch": [64, 64]}}),
}


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    cache = {}

    def get(algo: str):
        if algo not in cache:
            env_id, steps, kwargs = RUNS[algo]
            out = tmp_path_factory.mktemp(algo.lower())
            path, model = _train(algo, env_id, steps, out, **kwargs)
            base = ["--env", env_id, "--agent", str(path)]
            assert main(["collect", *base, "--episodes", "3", "--seed", "5", "--out", str(out / "d.parquet"),
                         "--verify"]) == 0
            cache[algo] = (env_id, path, model, out, base + ["--dataset", str(out / "d.parquet")])
        return cache[algo]

    return get


def _json(capsys, *argv):
    capsys.readouterr()
    code = main(list(argv))
    out, err = capsys.readouterr()
    assert code == 0, err
    return json.loads(out)


@pytest.mark.parametrize("algo", list(RUNS))
def test_collected_actions_are_the_agents(trained, algo):
    from xrl_core.data.dataset import load_dataset

    env_id, _, model, out, _ = trained(algo)
    ds = load_dataset(out / "d.parquet", env_id=env_id)
    assert len(ds) == 3 and all(t.length > 0 for t in ds.trajectories)
    traj = ds.trajectories[0]
    expected, _ = model.predict(traj.observations[:-1], deterministic=True)
    np.testing.assert_allclose(np.asarray(traj.actions, np.float64).reshape(expected.shape), expected, atol=1e-6)


@pytest.mark.parametrize("algo", list(RUNS))
def test_rank_inspect_with_the_agents_own_q_where_it_has_one(trained, capsys, algo):
    from xrl_core.agents.agent import load_agent
    from xrl_core.data.dataset import load_dataset

    env_id, path, _, out, files = trained(algo)
    spec = get_env_spec(env_id)
    est = "tabular" if algo == "A2C" else "native"
    ranked = _json(capsys, "rank", *files, "--q-estimator", est, "--json")
    assert ranked["q_estimator"]["name"] == est and len(ranked["trajectories"]) == 3
    imp = [t["importance"] for t in ranked["trajectories"]]
    assert imp == sorted(imp, reverse=True) and all(np.isfinite(imp))
    ep = ranked["trajectories"][0]["episode_id"]
    steps = _json(capsys, "inspect", *files, "--trajectory", str(ep), "--q-estimator", est, "--json")["steps"]
    traj = load_dataset(out / "d.parquet", env_id=env_id).by_id(ep)
    assert len(steps) == traj.length
    q = np.array([s["q"] for s in steps])
    assert q.shape == (traj.length, spec.n_actions)
    if est == "native":  # the agent's own Q at every step; V is its max over the actions (or grid points)
        agent = load_agent(path, env_id)
        np.testing.assert_allclose(q, agent.q_values(traj.observations[:-1]), rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose([s["value"] for s in steps], q.max(axis=1), rtol=1e-6, atol=1e-6)
    p = np.array([s["probs"] for s in steps])
    np.testing.assert_allclose(p.sum(axis=1), 1.0)


@pytest.mark.parametrize("algo", list(RUNS))
def test_explain_and_render(trained, capsys, tmp_path, algo):
    env_id, _, _, _, files = trained(algo)
    spec = get_env_spec(env_id)
    d = _json(capsys, "explain", *files, "--branch-steps", "0", "--json")
    assert len(d["branches"]) == spec.n_actions - 1
    s = d["summary"]
    assert s["worse"] + s["equal"] + s["better"] == len(d["branches"])
    ep = d["episode_id"]
    assert main(["render", *files, "--trajectory", str(ep), "--step", "0", "--quiet", "--out",
                 str(tmp_path / "f.png")]) == 0
    assert (tmp_path / "f.png").stat().st_size > 0
    if algo == "SAC":
        assert main(["render", *files, "--trajectory", str(ep), "--step", "2", "--lead-in", "1", "--scale", "0.2",
                     "--quiet", "--out", str(tmp_path / "v.gif")]) == 0
        assert (tmp_path / "v.gif").read_bytes()[:3] == b"GIF"


def test_stochastic_collection_is_reproducible_and_samples(trained, tmp_path):
    from xrl_core.data.dataset import load_dataset

    env_id, _, _, out, files = trained("SAC")
    base = files[:4]
    for name in ("s1", "s2"):
        assert main(["collect", *base, "--episodes", "2", "--seed", "5", "--stochastic",
                     "--out", str(tmp_path / f"{name}.parquet")]) == 0
    s1, s2 = (load_dataset(tmp_path / f"{n}.parquet", env_id=env_id) for n in ("s1", "s2"))
    det = load_dataset(out / "d.parquet", env_id=env_id)
    assert np.array_equal(s1.trajectories[0].actions, s2.trajectories[0].actions)
    assert not np.array_equal(s1.trajectories[0].actions, det.trajectories[0].actions)


def test_td3_sampling_is_its_deterministic_policy(trained):
    from xrl_core.agents.agent import load_agent

    env_id, path, _, _, _ = trained("TD3")
    agent = load_agent(path, env_id)
    obs = np.random.default_rng(0).normal(size=(6, 8)).astype(np.float32)
    assert np.array_equal(agent.act(obs, deterministic=False, rng=np.random.default_rng(1)), agent.act(obs))
    p = agent.action_probs(obs)
    assert np.array_equal(p.max(axis=1), np.ones(6)) and np.array_equal(p.sum(axis=1), np.ones(6))
