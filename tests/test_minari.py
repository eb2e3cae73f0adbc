"""Minari in and out: a round trip keeps every episode bit for bit, seeds travel both ways, foreign or broken
datasets are refused with one line, and seedless episodes rank but refuse replay. Nothing is downloaded:
every Minari dataset here is written by the test into a temp store."""

from __future__ import annotations

import json
import os
import shutil
from dataclasses import replace

import numpy as np
import pytest

pytest.importorskip("minari")

from xrl_core.cli.main import main as xrl
from xrl_core.data.dataset import Dataset, load_dataset, save_dataset
from xrl_core.foundations.errors import DatasetError, NotReplayableError, OutputPathError
from xrl_core.data.minari_io import EXPORT_FORMATS, export_minari, import_minari
from xrl_core.envs.replay import verify_replay


@pytest.fixture(autouse=True)
def _local_minari_store(tmp_path, monkeypatch):
    """Minari's data root points at a temp dir: no test sees (or writes) a user's store."""
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari_store"))


def _assets(env_id: str, kind: str, n: int) -> Dataset:
    from xrl_core.data.assets import bundled

    ds = load_dataset(bundled(env_id).dataset(kind))
    return Dataset(ds.env_id, ds.trajectories[:n], kind=ds.kind, agent_sha256=ds.agent_sha256, extra=ds.extra,
                   metadata=ds.metadata, path=ds.path, checkpoints=ds.checkpoints)


def _same_episodes(a: Dataset, b: Dataset) -> None:
    assert a.env_id == b.env_id and len(a) == len(b) and a.total_steps == b.total_steps
    assert a.content_key() == b.content_key()
    for x, y in zip(a, b):
        assert (x.episode_id, x.seed, x.terminated, x.truncated, x.collected_at_timestep, x.policy,
                x.checkpoint_ids, x.checkpoint_starts) == (y.episode_id, y.seed, y.terminated, y.truncated,
                                                           y.collected_at_timestep, y.policy, y.checkpoint_ids,
                                                           y.checkpoint_starts)
        assert x.observations.dtype == y.observations.dtype and np.array_equal(x.observations, y.observations)
        assert np.array_equal(x.actions, y.actions) and x.actions.dtype == y.actions.dtype
        assert np.array_equal(x.rewards, y.rewards) and x.episode_return == y.episode_return


@pytest.mark.parametrize("data_format", EXPORT_FORMATS)
@pytest.mark.parametrize("env_id,kind", [("Acrobot-v1", "training"), ("LunarLanderContinuous-v3", "frozen")])
def test_round_trip_keeps_every_episode_and_the_xrl_facts(tmp_path, data_format, env_id, kind):
    ds = _assets(env_id, kind, 6)
    # One episode without a seed travels as one (Minari's seed left out), not as a made-up seed.
    ds.trajectories[2] = replace(ds.trajectories[2], seed=None)
    out = export_minari(ds, tmp_path / "exported", data_format=data_format)
    back = import_minari(out)
    _same_episodes(ds, back)
    assert (back.kind, back.agent_sha256, back.checkpoints) == (ds.kind, ds.agent_sha256, ds.checkpoints)
    assert back.unreplayable_ids == [ds.trajectories[2].episode_id]
    assert back.extra["minari"]["episodes_without_seed"] == 1
    # ... and on through Parquet: xrl -> Minari -> xrl file is the same dataset.
    _same_episodes(ds, load_dataset(save_dataset(back, tmp_path / "back.parquet")))


def test_minari_itself_reads_the_export_with_its_seeds(tmp_path):
    import minari

    ds = _assets("Acrobot-v1", "frozen", 4)
    export_minari(ds, tmp_path / "minari_store" / "xrl" / "acro" / "frozen-v0", dataset_id="xrl/acro/frozen-v0")
    m = minari.load_dataset("xrl/acro/frozen-v0")  # resolved in the (temp) local store
    assert (m.total_episodes, m.total_steps) == (len(ds), ds.total_steps)
    assert m.spec.env_spec.id == "Acrobot-v1"
    seeds = [meta["seed"] for meta in m.storage.get_episode_metadata(range(len(ds)))]
    assert seeds == [t.seed for t in ds]
    for ep, traj in zip(m.iterate_episodes(), ds):
        assert np.array_equal(ep.observations, traj.observations) and np.array_equal(ep.actions, traj.actions)
        assert np.array_equal(ep.rewards, traj.rewards)
    assert m.storage.metadata["xrl"]["env_id"] == "Acrobot-v1"


def _foreign_dataset(dataset_id: str, seeds, steps: int = 25, data_format: str = "hdf5"):
    """A Minari dataset written by Minari's own API (no xrl metadata), from real Acrobot play."""
    import gymnasium as gym
    import minari
    from minari.data_collector.episode_buffer import EpisodeBuffer

    env = gym.make("Acrobot-v1")
    rng = np.random.default_rng(0)
    buffers = []
    for i, seed in enumerate(seeds):
        obs, _ = env.reset(seed=1000 + i)  # the seed the play used, stored only when `seed` says so
        observations, actions, rewards = [obs], [], []
        for _ in range(steps):
            a = int(rng.integers(3))
            obs, r, *_ = env.step(a)
            observations.append(obs), actions.append(a), rewards.append(r)
        buffers.append(EpisodeBuffer(id=i, seed=None if seed is None else 1000 + i, observations=np.array(observations),
                                     actions=np.array(actions), rewards=rewards, terminations=[False] * steps,
                                     truncations=[False] * steps, infos={}))
    return minari.create_dataset_from_buffers(dataset_id, buffers, env=env, algorithm_name="random",
                                              author="test", author_email="t@example.org", code_permalink="none",
                                              description="test", data_format=data_format, eval_env="Acrobot-v1")


def test_a_foreign_dataset_by_id_replays_where_it_has_seeds_and_says_where_it_does_not(tmp_path, capsys):
    from xrl_core.agents.agent import load_agent
    from xrl_core.data.assets import bundled
    from xrl_core.counterfactuals.records import CounterfactualConfig, generate_counterfactuals

    _foreign_dataset("test/acrobot/random-v0", seeds=[True, None, True])
    out = tmp_path / "imported.parquet"
    assert xrl(["import-minari", "test/acrobot/random-v0", "--out", str(out), "--verify"]) == 0
    assert "1 episode has no seed: it ranks, but cannot be replayed" in capsys.readouterr().err
    ds = load_dataset(out)
    assert [t.seed for t in ds] == [1000, None, 1002] and ds.unreplayable_ids == [1]
    assert xrl(["info", str(out)]) == 0
    assert "without a reset seed: 1 episodes" in capsys.readouterr().out
    verify_replay(ds.by_id(0), ds.env_id)  # exact: seed + actions reproduce every observation
    agent = load_agent(bundled("Acrobot-v1").agent, "Acrobot-v1")
    with pytest.raises(NotReplayableError, match="episode 1 has no recorded reset seed") as err:
        generate_counterfactuals(agent, ds.by_id(1), CounterfactualConfig(branch_steps=(3,)), workers=1)
    assert "\n" not in str(err.value)
    res = generate_counterfactuals(agent, ds.by_id(2), CounterfactualConfig(branch_steps=(3,)), workers=1)
    assert res.branches  # a seeded imported episode branches like any other


def test_the_cli_says_in_one_line_what_is_wrong(tmp_path, capsys):
    (tmp_path / "empty").mkdir()  # not tmp_path itself: an --out inside the source folder is refused first
    cases = [
        (["import-minari", "absent/data-v0", "--out", str(tmp_path / "a.parquet")], "not in the local Minari store"),
        (["import-minari", str(tmp_path / "empty"), "--out", str(tmp_path / "a.parquet")], "holds no Minari dataset"),
        (["import-minari", str(tmp_path / "x.txt"), "--out", str(tmp_path / "a.parquet")], "no such folder"),
    ]
    exported = export_minari(_assets("Acrobot-v1", "frozen", 2), tmp_path / "m")
    cases += [
        (["import-minari", str(exported), "--env", "LunarLander-v3", "--out", str(tmp_path / "a.parquet")],
         "holds episodes of Acrobot-v1, not LunarLander-v3"),
        (["import-minari", str(exported), "--out", str(tmp_path / "a.csv")], "give a name ending in .parquet"),
        (["export-minari", str(load_dataset.__module__), "--out", str(tmp_path / "n")], "does not exist"),
        (["export-minari", "assets/Acrobot-v1/frozen.parquet", "--out", str(exported)], "not an empty folder"),
    ]
    for argv, message in cases:
        assert xrl(argv) == 2, argv
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and message in err[0], (argv, err)


def _edit_metadata(data_dir, edit):
    path = data_dir / "metadata.json"
    meta = json.loads(path.read_text())
    edit(meta)
    path.write_text(json.dumps(meta))


@pytest.mark.parametrize("edit,message", [
    (lambda m: m.update(observation_space=json.dumps({"type": "Dict", "subspaces": {
        "a": {"type": "Box", "dtype": "float32", "shape": [6], "low": [-1] * 6, "high": [1] * 6}}})),
     "xrl reads flat Box observations"),
    (lambda m: m.update(action_space=json.dumps({"type": "Discrete", "dtype": "int64", "start": 0, "n": 5})),
     r"takes Discrete\(3\) actions"),
    (lambda m: m.update(minari_version="9.9.9"), "written by Minari 9.9.9"),
    (lambda m: m.update(data_format="zarr"), "unknown Minari data_format"),
    (lambda m: m.pop("observation_space"), "has no observation_space"),
    (lambda m: (m.pop("env_spec"), m.pop("xrl")), "pass --env ID"),
    (lambda m: m.update(env_spec=json.dumps({"id": "Pong-v5", "kwargs": {}})) or m.pop("xrl"),
     "which xrl does not support"),
    (lambda m: m.update(env_spec=json.dumps({**json.loads(m["env_spec"]), "kwargs": {"continuous": True}})),
     "was made with"),
    (lambda m: m.update(total_episodes=-3), "total_episodes"),
    (lambda m: m.update(total_episodes=0), "holds no episodes"),
    (lambda m: m["xrl"].update(env_id=7) or m.update(env_spec="{"), "env_spec is malformed"),
])
def test_foreign_or_unsupported_metadata_is_refused_before_any_episode_is_read(tmp_path, edit, message):
    out = export_minari(_assets("Acrobot-v1", "frozen", 2), tmp_path / "m")
    _edit_metadata(out / "data", edit)
    with pytest.raises(DatasetError, match=message):
        import_minari(out)


def test_episodes_with_bad_values_are_refused(tmp_path):
    ds = _assets("Acrobot-v1", "frozen", 2)
    bad = ds.trajectories[1]
    obs = bad.observations.copy()
    obs[3, 0] = np.nan
    ds.trajectories[1] = replace(bad, observations=obs)
    out = export_minari(ds, tmp_path / "m")
    with pytest.raises(DatasetError, match="non-finite observation"):
        import_minari(out)


def test_an_episode_that_goes_on_after_it_ended_is_refused(tmp_path):
    _foreign_dataset("test/acrobot/ragged-v0", seeds=[True], steps=6)
    import h5py

    path = tmp_path / "minari_store" / "test" / "acrobot" / "ragged-v0" / "data" / "main_data.hdf5"
    with h5py.File(path, "a") as f:
        term = f["episode_0/terminations"]
        term[2] = True
    with pytest.raises(DatasetError, match="goes on after it ended"):
        import_minari("test/acrobot/ragged-v0")


def test_export_is_atomic(tmp_path, monkeypatch):
    import minari.dataset.minari_storage as storage

    ds = _assets("Acrobot-v1", "frozen", 3)

    def boom(self, *a, **k):
        raise OSError(28, "No space left on device")

    for cls in storage.MinariStorage.__subclasses__():
        monkeypatch.setattr(cls, "update_episode_metadata", boom)
    monkeypatch.setattr("minari.dataset._storages.hdf5_storage.HDF5Storage.update_episode_metadata", boom)
    with pytest.raises(OutputPathError, match="disk filled up"):  # one line, not the OSError (issue 30)
        export_minari(ds, tmp_path / "m")
    assert os.listdir(tmp_path) == []  # neither the folder nor its temp copy is left


def test_import_writes_atomically_and_refuses_before_writing(tmp_path):
    src = export_minari(_assets("Acrobot-v1", "frozen", 2), tmp_path / "m")
    shutil.rmtree(src / "data")
    (src / "data").mkdir()
    out = tmp_path / "a.parquet"
    assert xrl(["import-minari", str(src), "--out", str(out)]) == 2
    assert not out.exists()


def _random_play(env_id: str, episodes: int, steps: int) -> Dataset:
    """Episodes of random play, recorded the way xrl records (seed, o_0..o_T, a_0..a_{T-1}, r_0..r_{T-1})."""
    import gymnasium as gym

    from xrl_core.data.trajectory import Trajectory

    env = gym.make(env_id)
    env.action_space.seed(0)
    trajs = []
    for i in range(episodes):
        obs, _ = env.reset(seed=100 + i)
        observations, actions, rewards, term, trunc = [obs], [], [], False, False
        while len(actions) < steps and not (term or trunc):
            a = env.action_space.sample()
            obs, r, term, trunc, _ = env.step(a)
            observations.append(obs), actions.append(a), rewards.append(r)
        trajs.append(Trajectory(episode_id=i, seed=100 + i, observations=np.asarray(observations, np.float32),
                                actions=np.asarray(actions), rewards=np.asarray(rewards, np.float64),
                                terminated=bool(term), truncated=bool(trunc)))
    env.close()
    return Dataset(env_id, trajs)


@pytest.mark.parametrize("env_id", ["CartPole-v1", "Pendulum-v1"])
def test_round_trip_on_an_env_xrl_derives(tmp_path, env_id):
    from xrl_core.envs.spec import get_env_spec
    from xrl_core.foundations.errors import XRLError

    try:
        get_env_spec(env_id)
    except XRLError:
        pytest.skip(f"this xrl derives no spec for {env_id} (the derived-env registry)")
    ds = _random_play(env_id, 3, 40)
    back = import_minari(export_minari(ds, tmp_path / "m"))
    _same_episodes(ds, back)
    for traj in back:
        verify_replay(traj, env_id)  # the seeds came back: the episodes replay exactly


def test_an_export_into_the_local_store_takes_the_id_minari_finds_it_by(tmp_path, capsys):
    # `xrl export-minari training.parquet --out <store>/xrl/acro/train-v0` wrote the id xrl/Acrobot-v1/training-v0
    # (from the file's name) into a folder Minari reads as xrl/acro/train-v0: minari.list_local_datasets()
    # skipped it as "misconfigured".
    import minari

    ds = _assets("Acrobot-v1", "frozen", 2)
    src = save_dataset(ds, tmp_path / "training.parquet")
    store = tmp_path / "minari_store"
    code = xrl(["export-minari", str(src), "--out", str(store / "xrl" / "acro" / "train-v0")])
    assert code == 0 and "as Minari dataset xrl/acro/train-v0" in capsys.readouterr().err
    assert list(minari.list_local_datasets()) == ["xrl/acro/train-v0"]
    # An id that contradicts the folder, or a folder of the store that is not an id: one line, nothing written.
    for argv, message in ((["--out", str(store / "xrl" / "acro" / "b-v0"), "--dataset-id", "xrl/other-v0"],
                           "drop --dataset-id"),
                          (["--out", str(store / "mydata")], "'mydata' is not an id")):
        code = xrl(["export-minari", str(src), *argv])
        err = capsys.readouterr().err
        assert code == 2 and message in err and len(err.strip().splitlines()) == 1, err
    assert not (store / "xrl" / "acro" / "b-v0").exists() and not (store / "mydata").exists()
    # Outside the store the default is unchanged.
    assert xrl(["export-minari", str(src), "--out", str(tmp_path / "elsewhere")]) == 0
    assert "as Minari dataset xrl/Acrobot-v1/training-v0" in capsys.readouterr().err
