"""Training records replayable episodes; collection writes replayable datasets."""

import numpy as np

from xrl_core.agents.agent import load_agent
from xrl_core.training.collect import TRAIN_SEED_LIMIT, collect
from xrl_core.data.dataset import load_dataset
from xrl_core.envs.replay import verify_replay


def test_tiny_training_run_is_replayable_and_ordered(tiny_run):
    run = tiny_run("Acrobot-v1")
    ds = load_dataset(run.training_dataset, env_id="Acrobot-v1")
    assert ds.kind == "training" and len(ds) >= 3
    ts = [t.collected_at_timestep for t in ds.trajectories]
    assert ts == sorted(ts) and ts[-1] > ts[0]
    assert all(t.seed < TRAIN_SEED_LIMIT for t in ds.trajectories)
    for traj in ds.trajectories:
        verify_replay(traj, "Acrobot-v1")
    m = run.manifest
    assert m["timesteps_done"] >= 2048 and m["final_evaluation"]["episodes"] == 2
    assert {"command", "seed", "versions", "wall_time_s", "hyperparameters"} <= set(m)


def test_training_records_continuous_actions_as_taken(tiny_run):
    run = tiny_run("LunarLanderContinuous-v3")
    ds = load_dataset(run.training_dataset)
    for traj in ds.trajectories[:5]:
        verify_replay(traj, "LunarLanderContinuous-v3")
    frozen = load_dataset(run.frozen_dataset)
    assert frozen.kind == "frozen" and all(t.collected_at_timestep == -1 for t in frozen.trajectories)


def test_collect_then_replay_every_episode(tiny_run):
    run = tiny_run("LunarLander-v3")
    agent = load_agent(run.agent_path, "LunarLander-v3")
    for stochastic in (False, True):
        ds = collect(agent, 3, seed=5, stochastic=stochastic)
        assert [t.seed for t in ds.trajectories] == [5, 6, 7]
        for traj in ds.trajectories:
            verify_replay(traj, "LunarLander-v3")
    again = collect(agent, 3, seed=5, stochastic=True)
    assert all(np.array_equal(a.actions, b.actions) for a, b in zip(ds.trajectories, again.trajectories))


def test_interrupted_training_keeps_what_it_had(tmp_path, monkeypatch):
    from xrl_core.training import presets as training

    calls = {"n": 0}

    def progress(done, total):
        calls["n"] += 1
        if done >= 1500:
            raise KeyboardInterrupt

    result = training.train("Acrobot-v1", 100_000, 0, tmp_path, frozen_episodes=2, progress=progress,
                            hyperparams={"n_steps": 256, "n_epochs": 1}, checkpoint_every=0)
    assert result.manifest["interrupted"] and result.manifest["timesteps_done"] < 100_000
    assert load_agent(result.agent_path, "Acrobot-v1")
    ds = load_dataset(result.training_dataset)
    assert ds.extra["complete"] is False and len(ds) >= 1
    for traj in ds.trajectories:
        verify_replay(traj, "Acrobot-v1")


def test_train_refuses_a_folder_that_holds_a_run_before_any_work(tmp_path, capsys):
    # `xrl train ... --out runs/cp` twice replaced the first run's agent and datasets without a word.
    from xrl_core.cli.main import main

    (tmp_path / "agent.zip").write_bytes(b"the first run's agent")
    (tmp_path / "manifest.json").write_text("{}")
    code = main(["train", "CartPole-v1", "--timesteps", "64", "--out", str(tmp_path)])
    err = capsys.readouterr().err
    assert code == 2 and len(err.strip().splitlines()) == 1
    assert "already holds a training run (agent.zip, manifest.json)" in err and "--overwrite" in err
    assert (tmp_path / "agent.zip").read_bytes() == b"the first run's agent"


def test_overwrite_replaces_the_whole_run_and_progress_counts_whole_rollouts(tmp_path):
    from xrl_core.training import presets as training

    (tmp_path / "frozen.parquet").write_bytes(b"the first run's frozen episodes")
    seen = []
    result = training.train("CartPole-v1", 100, 0, tmp_path, frozen_episodes=0, eval_episodes=1,
                            hyperparams={"n_steps": 64, "n_epochs": 1}, checkpoint_every=0, overwrite=True,
                            progress=lambda done, total: seen.append((done, total)))
    # No frozen episodes asked for: the old run's frozen.parquet must not sit beside the new agent.
    assert not (tmp_path / "frozen.parquet").exists() and result.frozen_dataset is None
    # PPO ran two whole 64-step rollouts; the bar's total says so instead of the 100 asked for.
    assert result.manifest["timesteps_done"] == 128 and seen[-1] == (128, 128)
