"""Dataset round trip and refusal of corrupt, foreign, future or mismatched files."""

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from xrl_core.data.dataset import (
    COLUMNS,
    METADATA_KEY,
    SCHEMA_VERSION,
    Dataset,
    load_dataset,
    save_dataset,
)
from xrl_core.foundations.errors import DatasetError, OutputPathError, TrajectoryNotFoundError
from xrl_core.data.trajectory import Trajectory


def make_traj(episode_id, T, obs_dim=6, continuous=False, seed=0):
    rng = np.random.default_rng(episode_id)
    actions = rng.uniform(-1, 1, (T, 2)).astype(np.float32) if continuous else rng.integers(0, 3, T)
    return Trajectory(
        episode_id=episode_id, seed=seed + episode_id,
        observations=rng.normal(size=(T + 1, obs_dim)).astype(np.float32), actions=actions,
        rewards=rng.normal(size=T), terminated=bool(episode_id % 2), truncated=not bool(episode_id % 2),
        collected_at_timestep=1000 * episode_id,
    )


def test_round_trip_keeps_every_bit(tmp_path):
    ds = Dataset("Acrobot-v1", [make_traj(i, T) for i, T in enumerate([1, 5, 40])], kind="training", agent_sha256="abc")
    path = save_dataset(ds, tmp_path / "d.parquet")
    back = load_dataset(path, env_id="Acrobot-v1")
    assert back.kind == "training" and back.agent_sha256 == "abc"
    assert back.metadata["schema_version"] == 2  # every seed known: version 2, which older readers take
    assert {"gymnasium_version", "sb3_version"} <= set(back.metadata)
    for a, b in zip(ds.trajectories, back.trajectories):
        assert np.array_equal(a.observations, b.observations) and a.observations.dtype == b.observations.dtype
        assert np.array_equal(a.actions, b.actions)
        assert np.array_equal(a.rewards, b.rewards)
        assert (a.seed, a.terminated, a.truncated, a.collected_at_timestep) == (b.seed, b.terminated, b.truncated, b.collected_at_timestep)
    assert set(COLUMNS) <= set(pq.read_schema(path).names)


def test_continuous_round_trip(tmp_path):
    ds = Dataset("LunarLanderContinuous-v3", [make_traj(i, 7, obs_dim=8, continuous=True) for i in range(3)])
    back = load_dataset(save_dataset(ds, tmp_path / "c.parquet"))
    assert back.trajectories[1].actions.shape == (7, 2)
    assert np.array_equal(back.trajectories[1].actions, ds.trajectories[1].actions)


def test_columns_are_plain_nested_lists(tmp_path):
    path = save_dataset(Dataset("Acrobot-v1", [make_traj(0, 4)]), tmp_path / "d.parquet")
    row = pq.read_table(path).to_pylist()[0]
    assert len(row["observations"]) == 5 and len(row["observations"][0]) == 6
    assert row["return"] == pytest.approx(sum(row["rewards"]))


def test_another_env_is_refused(tmp_path):
    path = save_dataset(Dataset("Acrobot-v1", [make_traj(0, 4)]), tmp_path / "d.parquet")
    with pytest.raises(DatasetError, match="holds episodes of Acrobot-v1, not LunarLander-v3"):
        load_dataset(path, env_id="LunarLander-v3")


def test_corrupt_file_is_refused(tmp_path):
    path = save_dataset(Dataset("Acrobot-v1", [make_traj(0, 40)]), tmp_path / "d.parquet")
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(DatasetError, match="not a readable Parquet file"):
        load_dataset(path)
    (tmp_path / "junk.parquet").write_text("hello")
    with pytest.raises(DatasetError):
        load_dataset(tmp_path / "junk.parquet")


def test_foreign_parquet_is_refused(tmp_path):
    pq.write_table(pa.table({"x": [1, 2]}), tmp_path / "f.parquet")
    with pytest.raises(DatasetError, match="not an xrl dataset"):
        load_dataset(tmp_path / "f.parquet")


def test_future_schema_is_refused(tmp_path):
    path = save_dataset(Dataset("Acrobot-v1", [make_traj(0, 4)]), tmp_path / "d.parquet")
    table = pq.read_table(path)
    meta = json.loads(table.schema.metadata[METADATA_KEY])
    meta["schema_version"] = SCHEMA_VERSION + 1
    pq.write_table(table.replace_schema_metadata({METADATA_KEY: json.dumps(meta).encode()}), path)
    with pytest.raises(DatasetError, match="upgrade xrl"):
        load_dataset(path)


def test_inconsistent_rows_are_refused(tmp_path):
    path = save_dataset(Dataset("Acrobot-v1", [make_traj(0, 4)]), tmp_path / "d.parquet")
    table = pq.read_table(path)
    bad = table.set_column(COLUMNS.index("length"), "length", pa.array([5], pa.int64()))
    pq.write_table(bad, path)
    with pytest.raises(DatasetError, match="corrupt"):
        load_dataset(path)


def test_unwritable_output_loses_nothing(tmp_path):
    target = tmp_path / "keep.parquet"
    save_dataset(Dataset("Acrobot-v1", [make_traj(0, 4)]), target)
    before = target.read_bytes()
    with pytest.raises(OutputPathError):
        save_dataset(Dataset("Acrobot-v1", [make_traj(1, 4)]), tmp_path)  # a directory
    # A path under a regular file cannot be created, even by root.
    with pytest.raises(OutputPathError):
        save_dataset(Dataset("Acrobot-v1", [make_traj(1, 4)]), target / "x.parquet")
    assert target.read_bytes() == before
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".tmp.parquet")]


def test_failed_write_leaves_the_old_file(tmp_path, monkeypatch):
    target = tmp_path / "keep.parquet"
    save_dataset(Dataset("Acrobot-v1", [make_traj(0, 4)]), target)
    before = target.read_bytes()

    def boom(*a, **k):
        raise OSError("disk full")

    monkeypatch.setattr(pq.ParquetWriter, "write_table", boom)  # save_dataset writes row group by row group
    with pytest.raises(OSError):
        save_dataset(Dataset("Acrobot-v1", [make_traj(1, 9)]), target)
    assert target.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["keep.parquet"]


def test_unknown_episode_id_says_so():
    ds = Dataset("Acrobot-v1", [make_traj(0, 4), make_traj(3, 4)])
    with pytest.raises(TrajectoryNotFoundError, match="episode 7 is not in this dataset"):
        ds.by_id(7)


def test_flipped_bytes_in_a_data_page_are_refused(tmp_path):
    # Before page checksums, most corruptions inside a data page still decoded, to other numbers.
    ds = Dataset("Acrobot-v1", [make_traj(i, 60) for i in range(4)])
    path = save_dataset(ds, tmp_path / "d.parquet")
    from _evil import flipped_pages

    silent = 0
    for _ in flipped_pages(path):
        try:
            back = load_dataset(path)
        except DatasetError:
            continue
        silent += not all(np.array_equal(a.observations, b.observations) and np.array_equal(a.rewards, b.rewards)
                          for a, b in zip(ds.trajectories, back.trajectories))
    assert silent == 0


def _seedless(traj):
    from dataclasses import replace

    return replace(traj, seed=None)


def test_unknown_seeds_round_trip_as_version_3_and_are_not_replayable(tmp_path):
    from xrl_core.foundations.errors import NotReplayableError
    from xrl_core.envs.replay import restore_state, verify_replay

    trajs = [make_traj(0, 4), _seedless(make_traj(1, 3))]
    ds = Dataset("Acrobot-v1", trajs)
    back = load_dataset(save_dataset(ds, tmp_path / "d.parquet"))
    assert back.metadata["schema_version"] == 3 and SCHEMA_VERSION >= 3
    assert [t.seed for t in back] == [0, None] and back.unreplayable_ids == [1]
    assert back.content_key() == ds.content_key() != Dataset("Acrobot-v1", [trajs[0], make_traj(1, 3)]).content_key()
    for call in (lambda: restore_state(back.by_id(1), 1, "Acrobot-v1"), lambda: verify_replay(back.by_id(1), "Acrobot-v1")):
        with pytest.raises(NotReplayableError, match="episode 1 has no recorded reset seed"):
            call()


def test_a_null_seed_in_a_version_2_file_is_refused(tmp_path):
    path = save_dataset(Dataset("Acrobot-v1", [_seedless(make_traj(0, 4))]), tmp_path / "d.parquet")
    table = pq.read_table(path)
    meta = json.loads(table.schema.metadata[METADATA_KEY])
    meta["schema_version"] = 2
    pq.write_table(table.replace_schema_metadata({METADATA_KEY: json.dumps(meta).encode()}), path)
    with pytest.raises(DatasetError, match="no seed, which schema version 2 does not allow"):
        load_dataset(path)


# -- the episode scalars alone, and the content key remembered by file --------------------------------
ASSETS = Path(__file__).resolve().parent.parent / "assets"

def test_episode_facts_summarise_like_the_whole_file_on_every_bundled_dataset():
    import glob

    from xrl_core.data.dataset import load_dataset as load
    from xrl_core.data.dataset import read_episode_facts
    from xrl_core.data.summary import dataset_summary

    files = sorted(glob.glob(str(ASSETS / "*" / "*.parquet")))
    assert files
    for f in files:
        whole, facts = load(f), read_episode_facts(f)
        assert len(facts) == len(whole) and facts.total_steps == whole.total_steps
        assert facts.unreplayable_ids == whole.unreplayable_ids
        np.testing.assert_array_equal(facts.returns(), whole.returns())
        a, b = dataset_summary(whole), dataset_summary(facts)
        assert a == b, f


def test_episode_facts_refuse_what_load_dataset_refuses(tmp_path):
    from xrl_core.data.dataset import read_episode_facts

    (tmp_path / "junk.parquet").write_bytes(b"PAR1 not really")
    with pytest.raises(DatasetError):
        read_episode_facts(tmp_path / "junk.parquet")
    foreign = tmp_path / "foreign.parquet"
    pq.write_table(pa.table({"episode_id": [1], "return": [1.0]}), foreign)
    with pytest.raises(DatasetError):
        read_episode_facts(foreign)
    with pytest.raises(DatasetError, match="not Acrobot-v1"):
        read_episode_facts(ASSETS / "LunarLander-v3" / "frozen.parquet", "Acrobot-v1")


def test_the_content_key_is_remembered_by_the_files_sha256_and_recomputed_when_the_entry_is_tampered(tmp_path,
                                                                                                     monkeypatch):
    from xrl_core.foundations.cache import cache_dir
    from xrl_core.data.dataset import load_dataset as load
    from xrl_core.foundations.io import file_sha256
    from xrl_core.explain.ranking_store import dataset_content_key

    monkeypatch.setenv("XRL_CACHE_DIR", str(tmp_path / "cache"))
    path = ASSETS / "Acrobot-v1" / "frozen.parquet"
    loads = []

    def loader():
        loads.append(1)
        return load(path)

    sha = file_sha256(path)
    key = dataset_content_key(path, "Acrobot-v1", sha, loader)
    assert key == load(path).content_key() and len(loads) == 1
    assert dataset_content_key(path, "Acrobot-v1", sha, loader) == key and len(loads) == 1  # from disk
    for entry in (cache_dir() / "dataset_content_keys").glob("*.json"):
        entry.write_text(entry.read_text().replace(key, "0" * 16))  # the checksum no longer matches
    assert dataset_content_key(path, "Acrobot-v1", sha, loader) == key and len(loads) == 2
    assert dataset_content_key(path, "Acrobot-v1", "another-sha", loader) == key and len(loads) == 3
