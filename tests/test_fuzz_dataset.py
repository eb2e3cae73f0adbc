"""Property tests of the dataset codec: any valid dataset round-trips bit for bit; any corrupted one is
refused with a DatasetError (never another exception, never accepted)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from xrl_core.data.dataset import Dataset, load_dataset, save_dataset
from xrl_core.foundations.errors import DatasetError
from xrl_core.data.trajectory import Trajectory

ENVS = {"Acrobot-v1": (6, 3, False), "LunarLanderContinuous-v3": (8, 2, True)}
SETTINGS = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])

obs_values = st.floats(-10, 10, width=32, allow_subnormal=True)
reward_values = st.floats(-1e6, 1e6, allow_nan=False, allow_infinity=False)


@st.composite
def trajectories(draw, env_id: str, episode_id: int):
    obs_dim, n_actions, continuous = ENVS[env_id]
    T = draw(st.integers(1, 12))
    obs = draw(arrays(np.float32, (T + 1, obs_dim), elements=obs_values))
    if continuous:
        actions = draw(arrays(np.float32, (T, n_actions), elements=st.floats(-1, 1, width=32)))
    else:
        actions = draw(arrays(np.int64, (T,), elements=st.integers(0, n_actions - 1)))
    rewards = draw(arrays(np.float64, (T,), elements=reward_values))
    return Trajectory(episode_id=episode_id, seed=draw(st.integers(0, 2**63 - 1)), observations=obs, actions=actions,
                      rewards=rewards, terminated=draw(st.booleans()), truncated=draw(st.booleans()),
                      collected_at_timestep=draw(st.integers(-1, 2**40)),
                      policy=draw(st.sampled_from(["stochastic", "deterministic"])))


@st.composite
def datasets(draw):
    env_id = draw(st.sampled_from(sorted(ENVS)))
    ids = draw(st.lists(st.integers(-(2**62), 2**62), min_size=1, max_size=4, unique=True))
    return Dataset(env_id, [draw(trajectories(env_id, i)) for i in ids], kind=draw(st.sampled_from(["training",
                                                                                                     "collected"])))


@SETTINGS
@given(ds=datasets())
def test_codec_round_trip(tmp_path, ds):
    path = save_dataset(ds, tmp_path / "d.parquet")
    back = load_dataset(path, env_id=ds.env_id)
    assert back.content_key() == ds.content_key()
    for a, b in zip(ds.trajectories, back.trajectories):
        assert np.array_equal(a.observations, b.observations)
        assert np.array_equal(np.asarray(a.actions).reshape(b.actions.shape), b.actions)
        assert np.array_equal(a.rewards, b.rewards)
        assert (a.episode_id, a.seed, a.terminated, a.truncated, a.collected_at_timestep, a.policy) == (
            b.episode_id, b.seed, b.terminated, b.truncated, b.collected_at_timestep, b.policy)


CORRUPTIONS = ["obs_nan", "obs_inf", "obs_huge", "reward_nan", "reward_inf", "action_out", "action_nan",
               "seed_negative", "length_lies", "return_lies"]


@SETTINGS
@given(ds=datasets(), how=st.sampled_from(CORRUPTIONS), where=st.integers(0, 10**6))
def test_corrupted_values_are_refused_at_load(tmp_path, ds, how, where):
    import json

    import pyarrow as pa
    import pyarrow.parquet as pq

    path = save_dataset(ds, tmp_path / "d.parquet")
    table = pq.read_table(path)
    meta = table.schema.metadata
    rows = table.to_pylist()
    row = rows[where % len(rows)]
    T = row["length"]
    t = where % T
    continuous = ENVS[ds.env_id][2]
    if how.startswith("obs"):
        value = {"obs_nan": math.nan, "obs_inf": -math.inf, "obs_huge": 1e30}[how]
        row["observations"][t][where % len(row["observations"][t])] = value
    elif how.startswith("reward"):
        row["rewards"][t] = math.nan if how == "reward_nan" else math.inf
    elif how == "action_out":
        if continuous:
            row["actions"][t][0] = 5.0
        else:
            row["actions"][t] = 99
    elif how == "action_nan":
        if not continuous:
            return
        row["actions"][t][1] = math.nan
    elif how == "seed_negative":
        row["seed"] = -1 - where
    elif how == "length_lies":
        row["length"] = T + 1
    elif how == "return_lies":
        row["return"] = row["return"] + 1.0 + abs(row["return"])
    out = pa.Table.from_pylist(rows, schema=table.schema).replace_schema_metadata(meta)
    pq.write_table(out, path)
    assert json.loads(pq.read_schema(path).metadata[b"xrl"])["env_id"] == ds.env_id
    with pytest.raises(DatasetError):
        load_dataset(path)


@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(body=st.binary(max_size=400))
def test_random_bytes_are_refused_as_datasets(tmp_path, body):
    path = tmp_path / "d.parquet"
    path.write_bytes(b"PAR1" + body + b"PAR1")
    with pytest.raises(DatasetError):
        load_dataset(path)
