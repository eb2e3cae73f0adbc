"""``xrl explain`` end to end on a small real agent and dataset."""

import json

import pytest

from xrl_core.cli.main import main


@pytest.fixture(scope="module")
def lander_files(tiny_run):
    run = tiny_run("LunarLander-v3")
    return ["--env", "LunarLander-v3", "--agent", str(run.agent_path), "--dataset", str(run.frozen_dataset)]


def run(capsys, *argv):
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def test_explain_json_shape(lander_files, capsys):
    code, out, _ = run(capsys, "explain", *lander_files, "--metric", "v_goal", "--branch-steps", "top:2", "--json")
    assert code == 0
    d = json.loads(out)
    assert {"episode_id", "original", "branches", "summary"} <= set(d)
    assert {"return", "length"} <= set(d["original"])
    assert len(d["branches"]) == 2 * 3
    for b in d["branches"]:
        assert {"step", "action", "return", "length", "terminated", "truncated"} <= set(b)
        assert isinstance(b["action"], int)
    s = d["summary"]
    assert s["worse"] + s["equal"] + s["better"] == len(d["branches"])


def test_explain_given_trajectory_and_steps(lander_files, capsys):
    code, out, _ = run(capsys, "explain", *lander_files, "--trajectory", "1", "--branch-steps", "0,3", "--actions", "0", "--json")
    d = json.loads(out)
    assert code == 0 and d["episode_id"] == 1
    assert [(b["step"], b["action"]) for b in d["branches"]] == [(0, 0), (3, 0)]


def test_compare_two_metrics(lander_files, capsys):
    code, out, _ = run(capsys, "explain", *lander_files, "--compare", "v_goal,classic", "--branch-steps", "top:1", "--json")
    d = json.loads(out)
    assert code == 0 and set(d["compare"]) == {"v_goal", "classic"}


def test_continuous_actions_are_lists(tiny_run, capsys):
    r = tiny_run("LunarLanderContinuous-v3")
    code, out, _ = run(capsys, "explain", "--env", "LunarLanderContinuous-v3", "--agent", str(r.agent_path),
                       "--dataset", str(r.frozen_dataset), "--branch-steps", "0", "--json")
    d = json.loads(out)
    assert code == 0 and len(d["branches"]) == 8
    assert all(isinstance(b["action"], list) and len(b["action"]) == 2 for b in d["branches"])
    # Each branch says whether its grid action does what the agent's own action did (same engines, throttles).
    from xrl_core.dataset import load_dataset
    from xrl_core.envs import get_env_spec

    taken = load_dataset(r.frozen_dataset).by_id(d["episode_id"]).actions[0]
    spec = get_env_spec("LunarLanderContinuous-v3")
    assert [b["same_as_taken"] for b in d["branches"]] == [spec.same_effect(b["action"], taken) for b in d["branches"]]


@pytest.mark.parametrize("extra, message", [
    (["--trajectory", "999"], "episode 999 is not in this dataset"),
    (["--trajectory", "0", "--branch-steps", "5000"], "outside episode"),
    (["--branch-steps", "0", "--actions", "9"], "not in LunarLander-v3's action set"),
    (["--metric", "vgoal"], "Did you mean 'v_goal'"),
    (["--q-estimator", "tabularr"], "unknown"),
    # These used to fail only after the whole dataset was scored, or named the wrong option.
    (["--branch-steps", "0", "--actions", "foo"], "--actions 'foo'"),
    (["--branch-steps", "0", "--actions", "-1"], "not in LunarLander-v3's action set"),
    (["--hold", "0"], "--hold must be at least 1"),
    (["--samples", "0"], "--samples must be at least 1"),
    (["--samples", "3"], "needs a stochastic policy"),
    (["--top", "0"], "--top must be at least 1"),
    (["--workers", "0"], "--workers must be at least 1"),
    (["--compare", "v_goal,clasic"], "Did you mean 'classic'"),
])
def test_bad_input(lander_files, capsys, extra, message):
    code, _, err = run(capsys, "explain", *lander_files, *extra)
    assert code == 2 and message in err and "Traceback" not in err


@pytest.mark.parametrize("extra", [
    ["--metric", "vgoal"], ["--trajectory", "999"], ["--trajectory", "0", "--branch-steps", "5000"],
    ["--hold", "0"], ["--top", "0"], ["--compare", "v_goal,clasic"], ["--branch-steps", "0", "--actions", "9"],
])
def test_bad_input_fails_before_scoring(lander_files, capsys, monkeypatch, extra):
    from xrl_core.metrics import Scorer

    def no_scoring(*a, **k):
        raise AssertionError("the dataset was scored before the input was checked")

    monkeypatch.setattr(Scorer, "score_dataset", no_scoring)
    code, _, err = run(capsys, "explain", *lander_files, *extra)
    assert code == 2 and err.startswith("error: ") and len(err.strip().splitlines()) == 1


def test_text_counts_by_length_are_words_not_a_dict(tiny_run, capsys):
    r = tiny_run("Acrobot-v1")
    code, out, _ = run(capsys, "explain", "--env", "Acrobot-v1", "--agent", str(r.agent_path),
                       "--dataset", str(r.frozen_dataset), "--trajectory", "0", "--branch-steps", "0")
    assert code == 0 and "; by length worse " in out and "{" not in out


def test_explain_takes_the_same_metric_options_as_rank(lander_files, capsys):
    code, out, _ = run(capsys, "explain", *lander_files, "--param", "eps=0.01", "--q-param", "bins=5",
                       "--aggregate", "max", "--branch-steps", "top:1", "--json")
    d = json.loads(out)
    assert code == 0 and d["metric"]["params"]["eps"] == 0.01
    assert d["scoring"]["q_estimator"]["params"]["bins"] == 5
    code, _, err = run(capsys, "explain", *lander_files, "--compare", "v_goal,classic", "--param", "eps=0.1")
    assert code == 2 and "--param applies to one --metric" in err


def test_equal_tolerance_moves_near_ties_to_equal(lander_files, capsys):
    base = ["explain", *lander_files, "--trajectory", "0", "--branch-steps", "0,1", "--json"]
    _, out, _ = run(capsys, *base)
    strict = json.loads(out)["summary"]
    _, out, _ = run(capsys, *base, "--equal-tol", "1e9")
    loose = json.loads(out)["summary"]
    assert loose["equal"] == loose["total"] == strict["total"]
    code, _, err = run(capsys, *base, "--equal-tol", "-1")
    assert code == 2 and "--equal-tol" in err


def test_a_wrong_or_cut_off_policy_file_is_named_with_the_fix(lander_files, tiny_run, tmp_path, capsys):
    # --policy with another env's agent said "the agent observes ... pass the env it was trained on", as if
    # --agent were wrong; a cut-off agent file said only "not a stable-baselines3 agent".
    acrobot = tiny_run("Acrobot-v1").agent_path
    code, _, err = run(capsys, "explain", *lander_files, "--branch-steps", "0", "--policy", str(acrobot))
    assert code == 2 and f"the agent {acrobot} observes Box(shape=(6,))" in err, err
    cut = tmp_path / "cut.zip"
    cut.write_bytes(acrobot.read_bytes()[:60_000])
    code, _, err = run(capsys, "explain", *lander_files, "--branch-steps", "0", "--policy", str(cut))
    assert code == 2 and "truncated or damaged" in err and len(err.strip().splitlines()) == 1, err


def test_one_branch_reads_as_one(lander_files, capsys):
    code, out, _ = run(capsys, "explain", *lander_files, "--trajectory", "0", "--branch-steps", "0", "--actions", "1")
    assert code == 0 and "  1 branch from 1 step: " in out  # was "1 branches from 1 steps"


def test_every_engine_gives_the_same_branches_and_a_bad_one_is_refused_first(lander_files, capsys, monkeypatch):
    monkeypatch.setenv("XRL_NO_CACHE", "1")  # the cache key leaves the engine out (same branches): play each
    outs = {}
    for engine in ("inline", "tree", "auto"):
        code, out, _ = run(capsys, "explain", *lander_files, "--trajectory", "1", "--engine", engine,
                           "--no-branch-importance", "--with-actions", "--json")
        assert code == 0
        outs[engine] = [(b["step"], b["action"], b["return"], b["actions"], b["rewards"])
                        for b in json.loads(out)["branches"]]
    assert outs["inline"] == outs["tree"] == outs["auto"] and outs["inline"]
    code, _, err = run(capsys, "explain", *lander_files, "--engine", "fast")
    assert code != 0 and "--engine 'fast': choose one of auto, inline, server, tree" in err
