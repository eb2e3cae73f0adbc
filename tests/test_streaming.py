"""Streamed reads and streamed scoring give, bit for bit, what the whole-file path gives."""

import numpy as np
import pyarrow.parquet as pq
import pytest

from xrl_core.agents.agent import load_agent
from xrl_core.data.assets import bundled
from xrl_core.data.dataset import Dataset, load_dataset, save_dataset
from xrl_core.data.dataset.parquet import row_group_bounds
from xrl_core.data.dataset.stream import DatasetStream
from xrl_core.foundations.errors import DatasetError, InvalidParameterError
from xrl_core.metrics import Scorer, report_metrics
from xrl_core.metrics.streaming import _ExactPercentiles, stream_scores
from xrl_core.data.trajectory import Trajectory


def _bits(x) -> np.ndarray:
    return np.ascontiguousarray(np.asarray(x, np.float64)).view(np.int64)


def _same_bits(a, b) -> bool:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return a.shape == b.shape and np.array_equal(_bits(a), _bits(b))


def _traj(i, T, rng):
    return Trajectory(episode_id=i, seed=i, observations=rng.uniform(-1, 1, (T + 1, 6)).astype(np.float32),
                      actions=rng.integers(0, 3, T), rewards=-np.ones(T), terminated=bool(i % 2),
                      truncated=not bool(i % 2), collected_at_timestep=-1)


# -- reading ---------------------------------------------------------------------------------------
def test_row_groups_close_at_the_step_budget():
    assert row_group_bounds([10, 10, 10, 10], steps=22) == [(0, 2), (2, 4)]  # 11 rows an episode
    assert row_group_bounds([100], steps=22) == [(0, 1)]
    assert row_group_bounds([1, 1, 1], steps=1000) == [(0, 3)]


def test_writer_cuts_row_groups_and_old_readers_read_one_table(tmp_path, monkeypatch):
    import xrl_core.data.dataset.parquet as P

    monkeypatch.setattr(P, "ROW_GROUP_STEPS", 50)
    rng = np.random.default_rng(0)
    ds = Dataset("Acrobot-v1", [_traj(i, 20, rng) for i in range(9)])
    path = save_dataset(ds, tmp_path / "d.parquet")
    assert pq.ParquetFile(path).metadata.num_row_groups == 3  # 21 observation rows an episode: 3 episodes a group
    table = pq.read_table(path)  # a plain Parquet read sees one table
    assert table.num_rows == 9
    back = load_dataset(path)
    assert back.content_key() == ds.content_key()


@pytest.mark.parametrize("chunk", [1, 4, 1000])
def test_streamed_episodes_are_the_loaded_ones(tmp_path, monkeypatch, chunk):
    import xrl_core.data.dataset.parquet as P

    monkeypatch.setattr(P, "ROW_GROUP_STEPS", 64)
    rng = np.random.default_rng(1)
    ds = Dataset("Acrobot-v1", [_traj(i, int(T), rng) for i, T in enumerate(rng.integers(1, 40, 23))])
    path = save_dataset(ds, tmp_path / "d.parquet")
    stream = DatasetStream(path, "Acrobot-v1", chunk_episodes=chunk)
    chunks = list(stream.chunks())
    assert all(1 <= len(c) <= chunk for c in chunks)
    got = [t for c in chunks for t in c]
    assert [t.episode_id for t in got] == [t.episode_id for t in ds.trajectories]
    for a, b in zip(got, load_dataset(path).trajectories):
        for x, y in ((a.observations, b.observations), (a.actions, b.actions), (a.rewards, b.rewards)):
            assert x.dtype == y.dtype and np.array_equal(x, y)
    assert stream.content_key() == ds.content_key()


def test_stream_refuses_bad_input_before_reading(tmp_path):
    path = bundled("Acrobot-v1").dataset("training")
    with pytest.raises(DatasetError, match="not LunarLander-v3"):
        DatasetStream(path, "LunarLander-v3")
    with pytest.raises(InvalidParameterError, match="chunk_episodes"):
        DatasetStream(path, chunk_episodes=0)
    with pytest.raises(DatasetError, match="does not exist"):
        DatasetStream(tmp_path / "missing.parquet")


def test_stream_refuses_repeated_ids_across_chunks(tmp_path):
    rng = np.random.default_rng(2)
    trajs = [_traj(i, 5, rng) for i in range(4)]
    path = save_dataset(Dataset("Acrobot-v1", trajs), tmp_path / "d.parquet")
    table = pq.read_table(path)
    ids = table.column("episode_id").to_pylist()
    import pyarrow as pa

    table = table.set_column(0, "episode_id", pa.array([ids[0], ids[1], ids[2], ids[0]], pa.int64()))
    pq.write_table(table, tmp_path / "dup.parquet")
    with pytest.raises(DatasetError, match="ids repeat"):
        list(DatasetStream(tmp_path / "dup.parquet", chunk_episodes=2).chunks())


# -- exact percentiles -----------------------------------------------------------------------------
@pytest.mark.parametrize("n", [1, 2, 3, 100, 1001])
@pytest.mark.parametrize("percentiles", [(1.0, 99.0), (0.0, 100.0), (25, 75), (49.0, 51.0), (13.7, 86.3)])
def test_two_pass_percentiles_match_numpy_bit_for_bit(n, percentiles):
    rng = np.random.default_rng(n)
    x = np.concatenate([rng.normal(size=(n, 3)), rng.integers(-2, 3, (n, 1)), np.zeros((n, 1)),
                        rng.uniform(-1e-30, 1e-30, (n, 1))], axis=1).astype(np.float32)
    x[rng.random(x.shape) < 0.1] = -0.0
    pct = _ExactPercentiles(x.shape[1], percentiles)
    pieces = np.array_split(x, min(n, 7))
    for piece in pieces:
        pct.feed_high(piece)
    for piece in pieces:
        pct.feed_low(piece)
    for got, p in zip(pct.values(), percentiles):
        want = np.percentile(x, p, axis=0)
        assert got.dtype == want.dtype
        assert np.array_equal(got, want), (p, got, want)


# -- scoring ---------------------------------------------------------------------------------------
def _in_memory(env_id, path, q_estimator="tabular"):
    agent = load_agent(bundled(env_id).agent, env_id)
    scorer = Scorer(agent, load_dataset(path), q_estimator)
    return agent, scorer


def _check_equal(scorer, streamed, metrics):
    from xrl_core.explain.report import v_diagnostics

    record = scorer.record()
    assert next(iter(streamed.values())).diagnostics == v_diagnostics(scorer)
    for spec in metrics:
        want = scorer.score_dataset(spec)
        got = streamed[want.metric.label]
        assert got.record == record
        assert np.array_equal(got.episode_ids, want.episode_ids)
        assert _same_bits(got.importance, want.importance), want.metric.label
        assert _same_bits(got.returns, want.returns) and np.array_equal(got.lengths, want.lengths)
        assert np.array_equal(got.success, want.success)
        assert [r.to_dict() for r in got.ranking()] == [r.to_dict() for r in want.ranking()]
        assert got.select().episode_id == want.select().episode_id


@pytest.mark.parametrize("env_id", ["Acrobot-v1",
                                    pytest.param("LunarLander-v3", marks=pytest.mark.slow),
                                    pytest.param("LunarLanderContinuous-v3", marks=pytest.mark.slow)])
def test_streamed_scores_are_the_in_memory_ones_for_every_metric(env_id):
    path = bundled(env_id).dataset("training")
    agent, scorer = _in_memory(env_id, path)
    metrics = report_metrics()
    steps = {}
    streamed = stream_scores(agent, path, metrics, chunk_episodes=100,
                             on_score=lambda s: steps.setdefault((s.metric.label, s.episode_id), s.importance))
    _check_equal(scorer, streamed, metrics)
    # every step's I(s_t, a_t), not only I_tau
    for spec in metrics[:3] + metrics[-2:]:
        for s in scorer.score_dataset(spec).scores[::37]:
            assert _same_bits(steps[(spec.label, s.episode_id)], s.importance)


@pytest.mark.slow
def test_a_chunk_of_one_episode_gives_the_same_scores():
    env_id = "LunarLanderContinuous-v3"
    path = bundled(env_id).dataset("frozen")
    agent, scorer = _in_memory(env_id, path)
    metrics = report_metrics()
    _check_equal(scorer, stream_scores(agent, path, metrics, chunk_episodes=1), metrics)


def test_chunk_of_one_and_given_obs_range_on_a_small_file(tmp_path):
    env_id = "Acrobot-v1"
    ds = load_dataset(bundled(env_id).dataset("frozen"))
    small = save_dataset(Dataset(env_id, ds.trajectories[:12]), tmp_path / "small.parquet")
    agent = load_agent(bundled(env_id).agent, env_id)
    metrics = report_metrics()
    from xrl_core.metrics.q_estimators import TabularQ

    for make in (lambda: "tabular", lambda: TabularQ({"bins": 4}, obs_range=([-1.0] * 6, [1.0] * 6))):
        scorer = Scorer(agent, load_dataset(small), make())
        _check_equal(scorer, stream_scores(agent, small, metrics, q_estimator=make(), chunk_episodes=1), metrics)


@pytest.mark.slow
def test_lookahead_streams_as_it_scores_in_memory(tmp_path):
    env_id = "Acrobot-v1"  # the direct state route: a few short episodes branch in seconds
    ds = load_dataset(bundled(env_id).dataset("frozen"))
    short = sorted(ds.trajectories, key=lambda t: t.length)[:3]
    path = save_dataset(Dataset(env_id, short), tmp_path / "short.parquet")
    agent, scorer = _in_memory(env_id, path, "lookahead")
    metrics = ["v_goal", "bellman", "v_norm"]
    from xrl_core.metrics import MetricSpec

    specs = [MetricSpec.parse(m) for m in metrics]
    _check_equal(scorer, stream_scores(agent, path, specs, q_estimator="lookahead", chunk_episodes=2), specs)


def test_native_and_a_foreign_agent_are_refused():
    from xrl_core.foundations.errors import SpaceMismatchError

    path = bundled("Acrobot-v1").dataset("frozen")
    agent = load_agent(bundled("LunarLander-v3").agent, "LunarLander-v3")
    with pytest.raises(SpaceMismatchError, match="same env"):
        stream_scores(agent, path)
    agent = load_agent(bundled("Acrobot-v1").agent, "Acrobot-v1")
    with pytest.raises(InvalidParameterError, match="native"):
        stream_scores(agent, path, q_estimator="native")


# -- the command line ------------------------------------------------------------------------------
def _cli_json(capsys, *argv):
    import json

    from xrl_core.cli.main import main

    assert main(list(argv)) == 0
    return json.loads(capsys.readouterr().out)


def test_rank_stream_prints_the_in_memory_ranking(capsys):
    args = ["rank", "--env", "Acrobot-v1", "--dataset-kind", "frozen", "--top", "0", "--json"]
    whole = _cli_json(capsys, *args)
    streamed = _cli_json(capsys, *args, "--stream", "--chunk-episodes", "3")
    for key in ("env_id", "episodes", "trajectories", "selected", "metric", "q_estimator", "top_k", "baselines",
                "against_chance", "v_final", "diagnostics", "q_coverage", "warning"):
        assert streamed[key] == whole[key], key
    assert streamed["streamed"] == {"chunk_episodes": 3}


def test_rank_stream_refuses_filters_and_draws_in_one_line(capsys):
    from xrl_core.cli.main import main

    assert main(["rank", "--env", "Acrobot-v1", "--stream", "--draws", "2"]) != 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--stream" in err[0]


def test_flipped_bytes_are_refused_by_a_streamed_read_too(tmp_path):
    rng = np.random.default_rng(3)
    ds = Dataset("Acrobot-v1", [_traj(i, 60, rng) for i in range(4)])
    path = save_dataset(ds, tmp_path / "d.parquet")
    from _evil import flipped_pages

    refused = silent = 0
    for _ in flipped_pages(path):
        try:
            back = [t for c in DatasetStream(path, chunk_episodes=2).chunks() for t in c]
        except DatasetError as exc:
            assert "\n" not in str(exc)
            refused += 1
            continue
        silent += not all(np.array_equal(a.observations, b.observations) and np.array_equal(a.rewards, b.rewards)
                          for a, b in zip(ds.trajectories, back))
    assert silent == 0 and refused > 0
