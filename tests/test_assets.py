"""The bundled agents and datasets: present, loadable, matching their env, replaying exactly."""

import numpy as np
import pytest

from xrl_core.agents.agent import load_agent
from xrl_core.data.assets import assets_root, bundled
from xrl_core.data.dataset import load_dataset
from xrl_core.envs.spec import ENVS, get_env_spec
from xrl_core.foundations.errors import AssetNotFoundError
from xrl_core.envs.replay import verify_replay


@pytest.mark.parametrize("env_id", ENVS.names())
def test_bundled_agent_loads_and_fits_its_env(env_id):
    agent = load_agent(bundled(env_id).agent, env_id)
    assert agent.algorithm == "PPO"
    manifest = bundled(env_id).manifest
    assert manifest["env_id"] == env_id and manifest["agent_sha256"] == agent.sha256


@pytest.mark.parametrize("env_id", ENVS.names())
@pytest.mark.parametrize("kind", ["training", "frozen"])
def test_bundled_datasets_replay_exactly(env_id, kind):
    ds = load_dataset(bundled(env_id).dataset(kind), env_id=env_id)
    assert ds.kind == kind
    rng = np.random.default_rng(0)
    for i in rng.choice(len(ds), size=min(4, len(ds)), replace=False):
        verify_replay(ds.trajectories[int(i)], env_id)


@pytest.mark.parametrize("env_id", ENVS.names())
def test_training_dataset_spans_training_and_holds_good_and_bad(env_id):
    ds = load_dataset(bundled(env_id).dataset("training"), env_id=env_id)
    ts = np.array([t.collected_at_timestep for t in ds.trajectories])
    assert ts.min() == 0 and ts.max() > 100_000
    r = ds.returns()
    if get_env_spec(env_id).success_threshold is not None:  # the LunarLanders
        assert (r < 0).sum() > 0 and (r >= 200).sum() >= 50
    else:
        assert r.min() <= -400 and r.max() >= -100
    frozen = load_dataset(bundled(env_id).dataset("frozen"), env_id=env_id)
    assert len(frozen) == 100 and all(t.collected_at_timestep == -1 for t in frozen.trajectories)


@pytest.mark.parametrize("env_id", ENVS.names())
def test_bundled_training_episodes_are_replayed_by_the_checkpoints_that_played_them(env_id):
    """Every episode names bundled checkpoints; a deterministic one is reproduced exactly by its
    checkpoint's mode, a sampled one's actions are all possible under its checkpoint."""
    from xrl_core.training.collect import run_episodes
    from xrl_core.counterfactuals.policies import resolve_policy_source

    b = bundled(env_id)
    ds = load_dataset(b.dataset("training"), env_id=env_id)
    source = resolve_policy_source(load_agent(b.agent, env_id), ds)
    assert source.kind == "episode" and all(t.checkpoint_ids for t in ds.trajectories)
    rng = np.random.default_rng(1)
    det = [t for t in ds.trajectories if t.policy == "deterministic"]
    for i in rng.choice(len(det), size=min(3, len(det)), replace=False) if det else []:
        traj = det[int(i)]
        again = run_episodes(source.for_trajectory(traj).for_step(0), env_id, [traj.seed], deterministic=True)[0]
        assert np.array_equal(again.actions, traj.actions), traj.episode_id
    sampled = [t for t in ds.trajectories if t.policy == "stochastic"]
    spec = get_env_spec(env_id)
    for i in rng.choice(len(sampled), size=3, replace=False):
        traj = sampled[int(i)]
        policies = source.for_trajectory(traj)
        for t in range(0, traj.length, 25):
            policy = policies.for_step(t)
            if spec.is_continuous:  # a Gaussian's density is positive everywhere: check it is finite
                import torch

                with torch.no_grad():
                    dist = policy.model.policy.get_distribution(policy._obs_tensor(traj.observations[t]))
                    logp = dist.log_prob(torch.as_tensor(traj.actions[t:t + 1])).item()
                assert np.isfinite(logp)
            else:
                assert policy.action_probs(traj.observations[t:t + 1])[0, int(traj.actions[t])] > 0


def test_assets_stay_small():
    total = sum(f.stat().st_size for f in assets_root().rglob("*") if f.is_file())
    assert total <= 40 * 2**20


def test_missing_assets_name_the_rebuild_command(tmp_path, monkeypatch):
    monkeypatch.setenv("XRL_ASSETS", str(tmp_path))
    with pytest.raises(AssetNotFoundError, match="assets/build.py"):
        bundled("Acrobot-v1").agent


@pytest.mark.parametrize("env_id", ENVS.names())
@pytest.mark.parametrize("kind", ["training", "frozen"])
def test_shipped_rankings_are_current(env_id, kind):
    """The first page reads assets/rankings/ by content key: each must exist for the code as it is
    (else `python assets/build.py --rankings`) and equal a fresh computation."""
    import json

    from xrl_core.explain.ranking_store import bundled_ranking

    b = bundled(env_id)
    key, fresh = bundled_ranking(load_agent(b.agent, env_id), load_dataset(b.dataset(kind), env_id=env_id))
    shipped = assets_root() / "rankings" / f"{key}.json"
    assert shipped.exists(), "stale shipped rankings: run `python assets/build.py --rankings`"
    from xrl_core.data.shipped import check_entry

    stored = check_entry(shipped.read_bytes(), "rankings", key)
    assert [r["episode_id"] for r in stored["rows"]] == [r["episode_id"] for r in fresh["rows"]]
    # V and pi are evaluated in float64 (xrl_core/agents/agent.py), so another CPU, BLAS or thread count moves
    # the importance by float64 rounding carried through the metric: float32's (u = 6e-8) moved it by up
    # to 1.5e-4 of its scale, so float64's (u = 1.1e-16) moves it by about 3e-13 (docs/METRICS.md,
    # "Precision"). 1e-9 leaves three orders of room for that and fails at float32's differences, which
    # this test saw between machines before (2529.0736 against 2529.1321, 2.3e-5).
    stored_imp = np.array([r["importance"] for r in stored["rows"]], dtype=np.float64)
    fresh_imp = np.array([r["importance"] for r in fresh["rows"]], dtype=np.float64)
    np.testing.assert_allclose(stored_imp, fresh_imp, rtol=1e-9, atol=1e-9 * np.abs(fresh_imp).max(initial=0.0))


def test_shipped_rankings_hold_no_machine_paths():
    """A path on the machine that built the assets means nothing elsewhere: bundled_ranking clears
    every one (the record's and the Q-estimator's fitted_on)."""
    import json

    def paths(value, where=""):
        if isinstance(value, dict):
            for k, v in value.items():
                if k.endswith("path") and v is not None:
                    yield f"{where}.{k}"
                yield from paths(v, f"{where}.{k}")
        elif isinstance(value, list):
            for i, v in enumerate(value):
                yield from paths(v, f"{where}[{i}]")

    found = {f.name: list(paths(json.loads(f.read_bytes().partition(b"\n")[2])))
             for f in (assets_root() / "rankings").glob("*.json")}
    assert found and not any(found.values()), found
