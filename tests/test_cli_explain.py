"""``xrl explain`` end to end on a small real agent and dataset."""

import json

import numpy as np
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
    from xrl_core.data.dataset import load_dataset
    from xrl_core.envs.spec import get_env_spec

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
    (["--samples", "3"], "add --stochastic to sample them, or drop --samples"),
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
    assert code == 2 and "truncated or corrupt zip" in err and "save the agent again" in err and len(err.strip().splitlines()) == 1, err


def test_one_branch_reads_as_one(lander_files, capsys):
    code, out, _ = run(capsys, "explain", *lander_files, "--trajectory", "0", "--branch-steps", "0", "--actions", "1")
    assert code == 0 and "  1 alternative from 1 step (" in out  # was "1 branches from 1 steps"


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
    assert code != 0 and "--engine 'fast': choose one of auto, inline, tree" in err


def _resimulate(env_id, traj, actions, t, hold, policy=None):
    """Reset with the episode's seed, step the recorded prefix a_0..a_{t-1} and a_t held ``hold`` steps, then
    (``policy``: its mode, in the engines' padded batch) or the given ``actions`` to the end; the rewards."""
    from xrl_core.envs.spec import make_env
    from xrl_core.engines.lockstep import BATCH, act_rows

    env = make_env(env_id)
    obs, _ = env.reset(seed=int(traj.seed))
    rewards, k, done = [], 0, False
    while not done:
        if k < t:
            a = traj.actions[k]
        elif k < t + hold:
            a = traj.actions[t]
        elif policy is not None:
            a = act_rows(policy, np.asarray(obs)[None], None, BATCH, False)[0]
            assert a == actions[k], f"step {k}: the checkpoint plays {a}, the null branch has {actions[k]}"
        else:
            a = actions[k]
        obs, r, terminated, truncated, _ = env.step(a)
        rewards.append(float(r))
        done, k = terminated or truncated, k + 1
    env.close()
    return np.asarray(rewards, np.float64)


@pytest.mark.parametrize("hold", [1, 3])
def test_json_has_the_null_branch_per_branch_point_and_the_checkpoint_that_acted_replays_it(tiny_run, capsys, hold):
    """``branch_points[i].null``: the agent's own action, held as the alternatives are, then the checkpoint
    that played the episode (its mode here): re-simulated from the seed, the recorded prefix and a_t, with
    that checkpoint choosing every later action, it gives the action sequence and the return reported."""
    from xrl_core.agents.agent import load_agent
    from xrl_core.data.dataset import load_dataset
    from xrl_core.counterfactuals.policies import resolve_policy_source

    r = tiny_run("LunarLander-v3")
    ds = load_dataset(r.training_dataset)
    traj = max(ds.trajectories, key=lambda t: t.length)
    steps = [1, traj.length // 2, traj.length - 1]
    code, out, err = run(capsys, "explain", "--env", "LunarLander-v3", "--agent", str(r.agent_path), "--dataset",
                         str(r.training_dataset), "--trajectory", str(traj.episode_id), "--branch-steps",
                         ",".join(map(str, steps)), "--hold", str(hold), "--deterministic", "--with-actions", "--json")
    assert code == 0, err
    d = json.loads(out)
    assert d["played_by"]["kind"] == "episode" and "nulls" not in d
    assert [p["step"] for p in d["branch_points"]] == steps
    policies = resolve_policy_source(load_agent(r.agent_path, "LunarLander-v3"), ds, "episode").for_trajectory(traj)
    for p in d["branch_points"]:
        t, n = p["step"], p["null"]
        assert (n["hold"], n["policy_from"], n["samples"], n["low"]) == (hold, t + hold, 1, None)
        assert n["action"] == int(traj.actions[t]) and len(p["alternatives"]) == 3
        (roll,) = n["rollouts"]
        rewards = _resimulate("LunarLander-v3", traj, roll["actions"], t, hold, policies.for_step(t))
        assert len(rewards) == roll["length"] and np.array_equal(rewards, roll["rewards"])
        assert float(np.sum(rewards)) == roll["return"] == n["return"]
        for c in p["alternatives"]:  # each alternative against this null, by its own numbers
            assert c["null_return"] == n["return"] and c["return_change"] == pytest.approx(c["mean_return"] - n["return"])
    last = d["branch_points"][-1]["null"]["rollouts"][0]  # at T-1: the recorded ending itself
    assert last["return"] == pytest.approx(traj.episode_return, abs=1e-9) and last["length"] == traj.length
    s = d["summary"]
    assert s["against"] == "null" and s["rule"] == "near-tie"
    assert s["worse"] + s["equal"] + s["better"] == s["total"] == 3 * len(steps)
    assert "one rollout" in d["verdict"]


def test_sampled_episodes_get_sampled_null_branches_with_intervals(tiny_run, capsys):
    """By default a sampled (training) episode is played on by the sampled policy, 8 times each: the null
    carries its mean and interval, and each of its rollouts replays from the seed to its return."""
    from xrl_core.data.dataset import load_dataset

    r = tiny_run("LunarLander-v3")
    ds = load_dataset(r.training_dataset)
    traj = max(ds.trajectories, key=lambda t: t.length)
    code, out, err = run(capsys, "explain", "--env", "LunarLander-v3", "--agent", str(r.agent_path), "--dataset",
                         str(r.training_dataset), "--trajectory", str(traj.episode_id), "--branch-steps", "2",
                         "--with-actions", "--json")
    assert code == 0, err
    d = json.loads(out)
    (p,) = d["branch_points"]
    n = p["null"]
    assert d["config"]["stochastic"] is True and n["samples"] == 8 and len(n["rollouts"]) == 8
    returns = [x["return"] for x in n["rollouts"]]
    assert n["return"] == pytest.approx(np.mean(returns)) and n["low"] < n["return"] < n["high"]
    for x in n["rollouts"]:
        rewards = _resimulate("LunarLander-v3", traj, x["actions"], 2, 1)
        assert float(np.sum(rewards)) == x["return"]
    assert d["summary"]["rule"] == "interval" and all(c["low"] is not None for c in p["alternatives"])
    code, out, _ = run(capsys, "explain", "--env", "LunarLander-v3", "--agent", str(r.agent_path), "--dataset",
                       str(r.training_dataset), "--trajectory", str(traj.episode_id), "--branch-steps", "2")
    assert code == 0 and "8 sampled continuations each, 95% interval rule" in out and "[95% " in out


def test_a_second_run_says_its_branches_came_from_the_cache(lander_files, capsys, tmp_path, monkeypatch):
    """A cached result carries the computing run's timing: the CLI says so instead of passing it off as its own."""
    monkeypatch.setenv("XRL_CACHE_DIR", str(tmp_path / "cache"))
    args = ("explain", *lander_files, "--trajectory", "0", "--branch-steps", "0", "--deterministic")
    code, _, err = run(capsys, *args)
    assert code == 0 and "s of branching)" in err and "from the cache" not in err, err
    code, _, err = run(capsys, *args)
    assert code == 0 and "from the cache: the branches were played earlier" in err, err


def test_compare_agent_judges_a_second_agent_on_the_same_states(lander_files, capsys):
    """--compare-agent: both agents from each branch point by their own choice, the second judged against the
    first by the null-branch rule; the JSON holds each one's returns, which the verdict is made from."""
    from xrl_core.data.assets import bundled

    other = str(bundled("LunarLander-v3").agent)
    code, out, err = run(capsys, "explain", *lander_files, "--trajectory", "0", "--branch-steps", "0,2",
                         "--deterministic", "--compare-agent", other, "--json")
    assert code == 0, err
    rows = json.loads(out)["compare_agent"]["steps"]
    assert [r["step"] for r in rows] == [0, 2]
    for r in rows:
        mine, theirs = r["this agent"]["returns"], r["the other agent"]["returns"]
        assert len(mine) == len(theirs) == 1 and r["rule"] == "near-tie"
        assert r["difference"] == pytest.approx(theirs[0] - mine[0])
        assert r["compared"] in ("better", "worse", "equal")
    code, out, err = run(capsys, "explain", *lander_files, "--trajectory", "0", "--branch-steps", "0",
                         "--deterministic", "--compare-agent", other)
    assert code == 0 and "Against agent.zip" in out and "At step 0 the other agent" in out, out


def test_compare_agent_for_another_env_fails_before_any_work(lander_files, capsys, monkeypatch):
    from xrl_core.data.assets import bundled
    from xrl_core.metrics import Scorer

    monkeypatch.setattr(Scorer, "score_dataset", lambda *a, **k: pytest.fail("scored before refusing"))
    code, _, err = run(capsys, "explain", *lander_files, "--compare-agent", str(bundled("Acrobot-v1").agent))
    assert code == 2 and err.startswith("error:") and "Acrobot" not in err.split("error:")[0], err


def test_text_output_has_a_table_of_alternatives_per_branch_point(lander_files, capsys):
    """Issue 29: each branch point lists its alternatives: mean return, difference from the null branch, the
    interval where sampled (here one rollout each) and the verdict, the numbers the JSON holds."""
    code, out, err = run(capsys, "explain", *lander_files, "--trajectory", "0", "--branch-steps", "0,1",
                         "--deterministic")
    assert code == 0, err
    lines = out.splitlines()
    headers = [i for i, line in enumerate(lines) if line.split()[:3] == ["alternative", "return", "vs"]]
    assert len(headers) == 2
    code, js, _ = run(capsys, "explain", *lander_files, "--trajectory", "0", "--branch-steps", "0,1",
                      "--deterministic", "--json")
    points = json.loads(js)["branch_points"]
    for h, point in zip(headers, points):
        rows = lines[h + 1: h + 1 + len(point["alternatives"])]
        assert all("one rollout" in r for r in rows)
        for c in point["alternatives"]:
            assert any(r.split()[-1] == ("equal" if c["compared"] == "equal" else c["compared"])
                       and f"{c['return_change']:+.1f}" in r for r in rows), (c, rows)
