"""``xrl rank``, ``xrl inspect``, ``xrl reproduce`` on a tiny real agent posing as the bundled one."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from xrl_core.cli.main import main
from xrl_core.metrics import report_metrics

ENV = "Acrobot-v1"


@pytest.fixture(scope="module")
def bundled(tiny_run, tmp_path_factory):
    """An assets folder holding a 2048-step PPO and its datasets for Acrobot only."""
    run = tiny_run(ENV)
    root = tmp_path_factory.mktemp("assets")
    folder = root / ENV
    folder.mkdir()
    shutil.copy(run.agent_path, folder / "agent.zip")
    shutil.copy(run.training_dataset, folder / "training.parquet")
    shutil.copy(run.frozen_dataset, folder / "frozen.parquet")
    return root


@pytest.fixture
def xrl(bundled, monkeypatch, capsys):
    monkeypatch.setenv("XRL_ASSETS", str(bundled))

    def run(*argv):
        code = main(list(argv))
        out, err = capsys.readouterr()
        return code, out, err

    return run


def _episode_ids(bundled):
    from xrl_core.data.dataset import load_dataset

    return [t.episode_id for t in load_dataset(bundled / ENV / "training.parquet").trajectories]


def test_rank_json_sorted_by_importance(xrl, bundled):
    code, out, _ = xrl("rank", "--env", ENV, "--metric", "v_goal", "--top", "0", "--json")
    assert code == 0
    data = json.loads(out)
    rows = data["trajectories"]
    assert len(rows) == len(_episode_ids(bundled))
    for row in rows:
        assert {"episode_id", "importance", "return", "length"} <= set(row)
        assert np.isfinite(row["importance"])
    imp = [r["importance"] for r in rows]
    assert imp == sorted(imp, reverse=True)
    assert data["q_estimator"]["name"] == "tabular" and "gamma" in data["q_estimator"]["params"]
    assert data["selected"]["episode_id"] in [r["episode_id"] for r in rows[:5]]


def test_rank_top_and_text(xrl):
    code, out, _ = xrl("rank", "--env", ENV, "--metric", "kl:gaussian", "--top", "2", "--json")
    assert code == 0 and len(json.loads(out)["trajectories"]) <= 2
    code, out, _ = xrl("rank", "--env", ENV, "--metric", "naive", "--q-param", "bins=4")
    assert code == 0 and "paper's pick" in out and "naive" in out


@pytest.mark.parametrize("argv,needle", [
    (["--metric", "vgoal"], "Did you mean 'v_goal'"),
    (["--q-estimator", "tabluar"], "Valid names: tabular"),
    (["--q-estimator", "native"], "tabular or lookahead"),
    (["--param", "eps=-1"], "at least"),
    (["--param", "eps"], "NAME=VALUE"),
    (["--q-param", "bins=0"], "at least 1"),
])
def test_rank_bad_input_is_one_line_exit_2(xrl, argv, needle):
    code, out, err = xrl("rank", "--env", ENV, *argv)
    assert code == 2 and needle in err and "Traceback" not in err


def test_inspect_json_steps(xrl, bundled):
    eid = _episode_ids(bundled)[0]
    code, out, _ = xrl("inspect", "--env", ENV, "--trajectory", str(eid), "--metric", "v_goal", "--json")
    assert code == 0
    data = json.loads(out)
    steps = data["steps"]
    assert steps and [s["t"] for s in steps] == list(range(len(steps)))
    for s in steps:
        assert {"t", "action", "reward", "value", "probs", "q", "delta_q", "radical", "importance"} <= set(s)
        assert len(s["q"]) == 3 and len(s["probs"]) == 3
        assert s["importance"] == pytest.approx(s["delta_q"] * s["radical"])
    assert data["importance"] == pytest.approx(np.mean([s["importance"] for s in steps]))


def test_inspect_unknown_trajectory(xrl):
    code, _, err = xrl("inspect", "--env", ENV, "--trajectory", "987654", "--metric", "v_goal")
    assert code == 2 and "episode 987654 is not in this dataset" in err


def test_inspect_lookahead_text(xrl, bundled):
    from xrl_core.data.dataset import load_dataset

    ds = load_dataset(bundled / ENV / "frozen.parquet")
    shortest = min(ds.trajectories, key=lambda t: t.length)
    code, out, _ = xrl("inspect", "--env", ENV, "--dataset-kind", "frozen", "--trajectory", str(shortest.episode_id),
                       "--metric", "bellman", "--q-estimator", "lookahead")
    assert code == 0 and f"episode {shortest.episode_id}" in out and len(out.splitlines()) == shortest.length + 3  # title, Q names, header


def test_reproduce_env_json_shape(xrl):
    code, out, err = xrl("reproduce", "--env", ENV, "--json")
    assert code == 0
    data = json.loads(out)
    assert {"metrics", "baselines", "diagnostics", "intervals", "filter", "warnings"} <= set(data)
    assert data["intervals"] is None and data["filter"] is None
    assert list(data["metrics"]) == [s.label for s in report_metrics()]
    for row in data["metrics"].values():
        assert {"top5_mean_length", "top5_mean_return", "top5_success_rate", "spearman", "top_k_success_count",
                "spearman_inverse_v_final", "top_k_in_lowest_v_final", "warning"} <= set(row)
        assert row["spearman"] is None or -1.0 <= row["spearman"] <= 1.0
        assert 0.0 <= row["top5_success_rate"] <= 1.0
        assert row["top_k_success_count"] == round(row["top5_success_rate"] * row["top_k"])
        versus = row["against_chance"]  # P(k random episodes do at least as well), Holm over the table's metrics
        assert versus["holm_family"] == len(data["metrics"])
        assert versus["success_count"]["value"] == row["top_k_success_count"]
        for figure in ("success_count", "mean_return"):
            v = versus[figure]
            assert {"value", "expected", "band", "p", "p_holm"} <= set(v)
            assert 0.0 < v["p"] <= v["p_holm"] <= 1.0 and v["band"][0] <= v["expected"] <= v["band"][1]
    base = data["baselines"]
    assert base["oracle_by"] == "length"  # Acrobot: shorter is better
    assert base["chance"]["success_count"] == pytest.approx(base["k"] * data["dataset"]["success_rate"])
    band = base["chance_band"]
    assert band["success_count_method"] == "exact hypergeometric" and band["percentiles"] == [5, 95]
    for figure in ("success_count", "mean_return", "mean_length"):
        assert band[figure][0] <= base["chance"][figure] <= band[figure][1]
    assert {"v_final", "v_final_reference", "value_along_successes"} <= set(data["diagnostics"])


def test_reproduce_env_with_draws_and_a_filter(xrl):
    argv = ("reproduce", "--env", ENV, "--json", "--draws", "3", "--seed", "1", "--filter", "policy=stochastic")
    code, out, _ = xrl(*argv)
    assert code == 0
    data = json.loads(out)
    assert data["intervals"]["draws"] == 3 and data["intervals"]["seed"] == 1
    assert data["filter"] == {"policy": "stochastic"}
    for label, row in data["metrics"].items():
        for figure in ("success_count", "mean_return", "mean_length"):
            lo, hi = row["intervals"][figure]
            assert lo <= hi
    assert set(data["baselines"]["intervals"]) == {"chance", "oracle"}
    code, again, _ = xrl(*argv)
    assert json.loads(again)["metrics"] == data["metrics"]  # same seed, same numbers
    code, text, _ = xrl("reproduce", "--env", ENV, "--draws", "2")
    assert code == 0 and "chance (band)" in text and "oracle (by length)" in text and "bootstrap resamples" in text
    assert "P(random >= succ.)" in text


def test_rank_json_baselines_diagnostics_and_v_final_columns(xrl, bundled):
    code, out, _ = xrl("rank", "--env", ENV, "--metric", "v_goal", "--top", "0", "--json")
    assert code == 0
    data = json.loads(out)
    rows = data["trajectories"]
    for row in rows:
        assert row["v_final_abs"] >= 0 and 0 < row["v_final_percentile"] <= 100
    top = rows[:5]
    assert data["top_k"]["success_count"] == sum(r["success"] for r in top)
    assert data["top_k"]["mean_return"] == pytest.approx(np.mean([r["return"] for r in top]))
    k = min(5, len(rows))  # the tiny run may hold fewer than 5 episodes
    assert data["baselines"]["k"] == k and data["baselines"]["oracle_by"] == "length"
    shortest = sorted(r["length"] for r in rows)[:k]
    assert data["baselines"]["oracle"]["mean_length"] == pytest.approx(np.mean(shortest))
    v = data["v_final"]
    assert v["top_k_percentiles"] == [r["v_final_percentile"] for r in top]
    assert (data["warning"] is not None) == all(p <= 5 for p in v["top_k_percentiles"])
    assert data["intervals"] is None
    assert "value_along_successes" in data["diagnostics"]
    versus = data["against_chance"]  # one metric: nothing to adjust over
    assert versus["holm_family"] == 1 and versus["success_count"]["value"] == data["top_k"]["success_count"]
    assert versus["mean_return"]["p"] == versus["mean_return"]["p_holm"]
    assert data["baselines"]["chance_band"]["success_count"] == versus["success_count"]["band"]


def test_rank_draws_are_deterministic_given_the_seed(xrl):
    def ranges(seed):
        code, out, _ = xrl("rank", "--env", ENV, "--json", "--draws", "4", "--seed", str(seed))
        assert code == 0
        return json.loads(out)["intervals"]

    # Every episode of this tiny run ends alike, so a different seed cannot change the figures here;
    # test_baselines.py shows that it does on varied data.
    a, b = ranges(0), ranges(0)
    assert a == b and a["top_k"] and a["chance"] and a["oracle"]
    assert a["draws"] == 4 and a["episodes_per_draw"] >= 1 and a["seed"] == 0 and a["method"] == "bootstrap"


def test_rank_filter_ranks_a_subset(xrl, bundled):
    from xrl_core.data.dataset import load_dataset

    trajs = load_dataset(bundled / ENV / "training.parquet").trajectories
    for policy in ("stochastic", "deterministic"):
        wanted = {t.episode_id for t in trajs if t.policy == policy}
        if not wanted:
            continue
        for argv in (("--filter", f"policy={policy}"), ("--policy-filter", policy)):
            code, out, _ = xrl("rank", "--env", ENV, "--top", "0", "--json", *argv)
            assert code == 0
            data = json.loads(out)
            assert {r["episode_id"] for r in data["trajectories"]} == wanted
            assert data["filter"] == {"policy": policy} and data["episodes_before_filter"] == len(trajs)
    code, out, _ = xrl("rank", "--env", ENV, "--filter", "policy=stochastic", "--top", "3")
    assert code == 0 and "filter policy=stochastic" in out and "chance" in out


@pytest.mark.parametrize("argv,needle", [
    (["--filter", "colour=red"], "its parameters: policy"),
    (["--filter", "policy"], "NAME=VALUE"),
    (["--filter", "source=frozen"], "leaves none"),
    # What the dataset holds for the filter that emptied it (it listed the policy values whatever was filtered).
    (["--filter", "source=frozen"], "0 by the final agent"),
    (["--filter", "min_timestep=100000000"], "the training episodes began at timesteps 0.."),
    (["--draws", "-1"], "--draws"),
    (["--stream", "--policy-filter", "stochastic"], "drop --filter/--policy-filter and --draws"),  # no --sample option
])
def test_rank_bad_filter_or_draws_is_one_line_exit_2(xrl, argv, needle):
    code, out, err = xrl("rank", "--env", ENV, *argv)
    assert code == 2 and needle in err and "Traceback" not in err


def test_reproduce_all_envs_skips_missing_assets_and_writes_nothing(xrl, tmp_path):
    target = tmp_path / "RESULTS.md"
    code, out, err = xrl("reproduce", "--json", "--results", str(target))
    assert code == 0
    data = json.loads(out)
    assert set(data["envs"]) == {ENV} and set(data["envs"][ENV]) == {"training", "frozen"}
    assert "LunarLander-v3" in err and not target.exists()


def test_reproduce_results_with_env_is_an_error_not_ignored(xrl, tmp_path):
    # `xrl reproduce --env ID --results F.md` used to run, say nothing of F.md and write nothing.
    target = tmp_path / "R.md"
    code, out, err = xrl("reproduce", "--env", ENV, "--results", str(target))
    assert code == 2 and "--results" in err and "drop --env" in err and out == ""
    assert not target.exists()


def test_reproduce_runs_with_env_is_an_error_not_ignored(xrl, tmp_path):
    # `xrl reproduce --env ID --runs DIR` printed the env's table and never looked at DIR, even a missing one.
    code, out, err = xrl("reproduce", "--env", ENV, "--runs", str(tmp_path / "nope"))
    assert code == 2 and "--runs" in err and "drop --env" in err and out == ""


def test_reproduce_agent_without_env_is_an_error(xrl):
    code, _, err = xrl("reproduce", "--agent", "x.zip")
    assert code == 2 and "--env" in err


# -- docs/RESULTS.md -------------------------------------------------------------------------------
def test_results_page_from_small_data_keeps_the_reading(tmp_path):
    from _metrics_fakes import FakeAgent, tiny_dataset

    from xrl_core.explain.report import (
        READING_END,
        READING_START,
        reproduce,
        write_results,
    )

    ds = tiny_dataset()
    result = reproduce(FakeAgent(gamma=0.5), ds, "training")
    frozen = reproduce(FakeAgent(gamma=0.5), ds, "frozen")
    path = write_results([result, frozen], tmp_path / "RESULTS.md", "xrl reproduce")
    text = path.read_text()
    assert "Generated by `xrl reproduce`" in text
    assert "## Acrobot-v1: trajectories recorded during training" in text and "## Acrobot-v1: the frozen (final) policy" in text
    assert "Paper: Table 1 (Acrobot-v1)" in text
    # the paper's numbers stand beside ours in the during-training table only, and KL has none
    assert "| v_goal | " in text and "| 68.8 | -67.80 |" in text and "| kl:beta |" in text
    assert text.count("paper length") == 1
    # a hand-written reading survives regeneration
    edited = text.replace("_No reading written yet._", "We agree on Acrobot, not on LunarLander.")
    path.write_text(edited)
    text2 = write_results([result], path, "xrl reproduce").read_text()
    assert f"{READING_START}\nWe agree on Acrobot, not on LunarLander.\n{READING_END}" in text2


def test_spearman_is_never_nan():
    from xrl_core.explain.report import spearman

    assert spearman(np.array([1.0, 1.0, 1.0]), np.array([1.0, 2.0, 3.0])) is None
    assert spearman(np.array([1.0]), np.array([2.0])) is None
    assert spearman(np.array([1.0, 2.0, 3.0]), np.array([3.0, 2.0, 1.0])) == pytest.approx(-1.0)
    assert spearman(np.array([1.0, 2.0, 2.0, 4.0]), np.array([1.0, 3.0, 2.0, 4.0])) == pytest.approx(0.9486832980505138)


@pytest.mark.slow
def test_reproduce_writes_results_for_all_envs(tiny_run, tmp_path, monkeypatch, capsys):
    from xrl_core.envs.spec import ENVS

    for env_id in ENVS.names():
        run = tiny_run(env_id)
        folder = tmp_path / "assets" / env_id
        folder.mkdir(parents=True)
        shutil.copy(run.agent_path, folder / "agent.zip")
        shutil.copy(run.training_dataset, folder / "training.parquet")
        shutil.copy(run.frozen_dataset, folder / "frozen.parquet")
    monkeypatch.setenv("XRL_ASSETS", str(tmp_path / "assets"))
    target = tmp_path / "RESULTS.md"
    assert main(["reproduce", "--results", str(target)]) == 0
    text = target.read_text()
    for env_id in ENVS.names():
        assert f"## {env_id}: trajectories recorded during training" in text
        assert f"## {env_id}: the frozen (final) policy" in text


def test_results_page_flags_a_reading_written_for_other_agents(tmp_path):
    from _metrics_fakes import FakeAgent, tiny_dataset

    from xrl_core.explain.report import reproduce, results_markdown

    agent = FakeAgent(gamma=0.5)
    agent.sha256 = "a" * 64
    result = reproduce(agent, tiny_dataset(), "training")
    fresh = "Fine. <!-- reading:written-for Acrobot-v1=aaaaaaaaaaaa -->"
    old = "Old. <!-- reading:written-for Acrobot-v1=bbbbbbbbbbbb -->"
    assert "Stale reading" not in results_markdown([result], "xrl reproduce", fresh)
    assert "Stale reading:** the bundled agents of Acrobot-v1 changed" in results_markdown([result], "xrl reproduce", old)


def test_rank_json_is_byte_for_byte_the_dashboards_ranking_export(tiny_run, capsysbinary):
    """`xrl rank --top 0 --json` and the dashboard's download call one core function."""
    from xrl_core.agents.agent import load_agent
    from xrl_core.data.dataset import load_dataset
    from xrl_core.explain.exports import ranking_export
    from xrl_core.foundations.io import to_json_bytes
    from xrl_core.metrics import MetricSpec, Scorer

    r = tiny_run("Acrobot-v1")
    assert main(["rank", "--env", "Acrobot-v1", "--agent", str(r.agent_path), "--dataset", str(r.training_dataset),
                 "--top", "0", "--pick-from", "5", "--json"]) == 0
    cli_bytes = capsysbinary.readouterr().out
    agent = load_agent(r.agent_path, "Acrobot-v1")
    scorer = Scorer(agent, load_dataset(r.training_dataset, env_id="Acrobot-v1"), "tabular")
    scores = scorer.score_dataset(MetricSpec.parse("v_goal"))
    assert cli_bytes == to_json_bytes(ranking_export(scorer, scores, 5)) + b"\n"


@pytest.mark.parametrize("stream", [[], ["--stream"]])
def test_a_pick_from_larger_than_the_dataset_is_said_as_the_dataset(xrl, stream):
    # "best outcome among the top 500" beside "top 93: ..." for a 93-episode dataset.
    code, out, _ = xrl("rank", "--env", ENV, "--pick-from", "100000", "--top", "1", *stream)
    n = int(out.split(": ", 1)[1].split(" episodes")[0])
    assert code == 0 and f"best outcome among the top {n})" in out and f"top {n}: " in out


def test_inspect_names_the_actions(capsys):
    """Issue 29: the action column reads "torque +1", not 2, and the Q columns are named."""
    from xrl_core.cli.main import main

    assert main(["inspect", "--env", "Acrobot-v1", "--trajectory", "2186"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[1] == "Q(o_t, .) per action: torque -1 | no torque | torque +1"
    rows = [line.split() for line in out[3:]]
    assert rows and all(r[1] == "torque" and r[2] in ("-1", "+1") or r[1:3] == ["no", "torque"] for r in rows)
