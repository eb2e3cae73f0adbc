"""Heavy jobs say their estimated time before they start, and above the threshold ask first (issue 29):
on a terminal a question, elsewhere a one-line refusal naming --yes; --yes skips the question."""

from __future__ import annotations

import io

import pytest

from xrl_core.counterfactuals import job_cost
from xrl_core.data.assets import bundled
from xrl_core.cli import confirm
from xrl_core.cli.main import main
from xrl_core.data.dataset import load_dataset


class Stdin(io.StringIO):
    """What the user types; a terminal or not."""

    def __init__(self, text: str = "", tty: bool = True) -> None:
        super().__init__(text)
        self.tty = tty

    def isatty(self) -> bool:
        return self.tty


def run(capsys, *argv):
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


@pytest.fixture
def small_job_is_heavy(monkeypatch):
    """Every estimate counts as heavy (and is printed), so a small real job goes through the question."""
    monkeypatch.setattr(confirm, "CONFIRM_ABOVE_S", 0.0)  # where the question reads it
    monkeypatch.setattr(confirm, "PRINT_ABOVE_S", 0.0)
    monkeypatch.setenv("XRL_NO_CACHE", "1")  # a lookahead cached by another test would cost nothing


@pytest.fixture(scope="module")
def short_acrobot_episode():
    ds = load_dataset(bundled("Acrobot-v1").dataset("training"))
    return min(ds.trajectories, key=lambda t: t.length).episode_id


def never_scored(monkeypatch):
    from xrl_core.metrics import importance

    monkeypatch.setattr(importance.Scorer, "score_dataset", lambda *a, **k: pytest.fail("the job started"))


def test_durations_as_a_person_reads_them():
    assert [job_cost.duration(s) for s in (0.2, 40, 89, 90, 600, 5399, 5400, 9000)] == \
        ["1 s", "40 s", "89 s", "2 min", "10 min", "90 min", "1.5 h", "2.5 h"]


def test_the_lookahead_estimate_counts_a_branch_per_action_not_taken():
    from xrl_core.agents.agent import load_agent

    b = bundled("LunarLander-v3")
    agent = load_agent(b.agent, "LunarLander-v3")
    ds = load_dataset(b.dataset("training"))
    trajs = ds.trajectories[:3]
    e = job_cost.lookahead_estimate(agent, trajs, {"route": "fork"})
    steps = sum(t.length for t in trajs)
    assert f"{steps:,} steps, {steps * 3:,} one-step branches" in e.what
    assert e.seconds == pytest.approx(steps * 3 * job_cost.FORK_S)


def test_rank_with_lookahead_on_the_whole_lunarlander_dataset_is_refused_without_a_terminal(capsys, monkeypatch):
    """The issue's case: `rank --q-estimator lookahead` silently started a job of some 40 minutes."""
    never_scored(monkeypatch)
    monkeypatch.setattr("sys.stdin", Stdin(tty=False))
    code, out, err = run(capsys, "rank", "--env", "LunarLander-v3", "--q-estimator", "lookahead")
    lines = err.strip().splitlines()
    assert code == 2 and out == "" and len(lines) == 1
    assert lines[0].startswith("error: not started: the lookahead Q of 813 episodes") and "min" in lines[0]
    assert "add --yes to start it without asking" in lines[0] and "--q-estimator tabular" in lines[0]


def test_on_a_terminal_the_user_is_asked_and_no_means_not_started(capsys, monkeypatch):
    never_scored(monkeypatch)
    monkeypatch.setattr("sys.stdin", Stdin("n\n"))
    code, out, err = run(capsys, "rank", "--env", "LunarLander-v3", "--q-estimator", "lookahead")
    assert code == 2 and out == ""
    assert "estimated time: the lookahead Q of 813 episodes" in err and "Start it? [y/N]" in err
    # (a terminal echoes the answer and its newline; this stdin does not)
    assert err.strip().endswith("[y/N] error: not started (declined at the prompt); --yes starts it without asking")


def test_yes_at_the_prompt_runs_the_job(capsys, monkeypatch, small_job_is_heavy, short_acrobot_episode):
    monkeypatch.setattr("sys.stdin", Stdin("y\n"))
    code, out, err = run(capsys, "inspect", "--env", "Acrobot-v1", "--trajectory", short_acrobot_episode,
                         "--q-estimator", "lookahead")
    assert code == 0, err
    assert "estimated time: the lookahead Q of 1 episode" in err and "Start it? [y/N]" in err
    assert f"episode {short_acrobot_episode}" in out


def test_the_yes_option_skips_the_question(capsys, monkeypatch, small_job_is_heavy, short_acrobot_episode):
    monkeypatch.setattr("sys.stdin", Stdin("", tty=False))  # nobody to ask: --yes must not ask
    code, out, err = run(capsys, "inspect", "--env", "Acrobot-v1", "--trajectory", short_acrobot_episode,
                         "--q-estimator", "lookahead", "--yes")
    assert code == 0, err
    assert "estimated time: the lookahead Q of 1 episode" in err and "Start it?" not in err


def test_a_job_under_the_threshold_states_its_time_and_starts(capsys, monkeypatch, short_acrobot_episode):
    monkeypatch.setattr(confirm, "PRINT_ABOVE_S", 0.0)
    monkeypatch.setenv("XRL_NO_CACHE", "1")
    monkeypatch.setattr("sys.stdin", Stdin("", tty=False))
    code, out, err = run(capsys, "inspect", "--env", "Acrobot-v1", "--trajectory", short_acrobot_episode,
                         "--q-estimator", "lookahead")
    assert code == 0, err
    assert "estimated time: the lookahead Q of 1 episode" in err and "Start it?" not in err


def test_tabular_has_no_estimate_and_says_nothing(capsys, monkeypatch, small_job_is_heavy, short_acrobot_episode):
    monkeypatch.setattr("sys.stdin", Stdin("", tty=False))
    code, out, err = run(capsys, "inspect", "--env", "Acrobot-v1", "--trajectory", short_acrobot_episode)
    assert code == 0 and "estimated time" not in err


def test_explain_states_its_branches_before_playing_them(capsys, monkeypatch, small_job_is_heavy,
                                                         short_acrobot_episode):
    from xrl_core.counterfactuals import records as counterfactuals

    monkeypatch.setattr(counterfactuals, "run_branches", lambda *a, **k: pytest.fail("a branch was played"))
    monkeypatch.setattr("sys.stdin", Stdin(tty=False))
    code, out, err = run(capsys, "explain", "--env", "Acrobot-v1", "--trajectory", short_acrobot_episode,
                         "--branch-steps", "0,1", "--deterministic")
    last = err.strip().splitlines()[-1]
    assert code == 2 and out == ""
    # 2 alternatives and the null branch from each of 2 steps, one rollout each
    assert last.startswith(f"error: not started: 6 branches of episode {short_acrobot_episode}") and "--yes" in last


def test_explain_with_yes_plays_them(capsys, monkeypatch, small_job_is_heavy, short_acrobot_episode):
    monkeypatch.setattr("sys.stdin", Stdin(tty=False))
    code, out, err = run(capsys, "explain", "--env", "Acrobot-v1", "--trajectory", short_acrobot_episode,
                         "--branch-steps", "0,1", "--deterministic", "--yes")
    assert code == 0, err
    assert f"estimated time: 6 branches of episode {short_acrobot_episode}" in err


def test_drift_states_its_rollouts(capsys, monkeypatch, small_job_is_heavy, short_acrobot_episode):
    monkeypatch.setattr("sys.stdin", Stdin(tty=False))
    code, out, err = run(capsys, "drift", "--env", "Acrobot-v1", "--trajectory", short_acrobot_episode, "--step", 0,
                         "--checkpoints", "first,last")
    # 2 checkpoints and the final agent, each every action (3) and its own choice
    assert code == 2 and f"not started: 12 branches of episode {short_acrobot_episode}" in err


def test_agreement_with_the_rollout_q_counts_each_policy(capsys, monkeypatch):
    monkeypatch.setattr("sys.stdin", Stdin(tty=False))
    never_scored(monkeypatch)
    code, out, err = run(capsys, "agreement", "--env", "Acrobot-v1", "--metric", "v_goal", "--q-estimator", "rollout")
    line = err.strip().splitlines()[-1]
    assert code == 2 and "the rollout Q of 1,193 episodes" in line and "each of the 5 policies" in line
    assert "--yes" in line and "--episodes N" in line


def test_a_long_training_states_its_time_and_without_a_terminal_is_refused_before_any_work(capsys, monkeypatch,
                                                                                         tmp_path):
    monkeypatch.setattr("sys.stdin", Stdin("", tty=False))
    out = tmp_path / "run"
    code, _, err = run(capsys, "train", "Acrobot-v1", "--timesteps", 2_000_000, "--out", out)
    assert code != 0 and err.count("\n") == 1, err
    assert "not started: training PPO for 2,000,000 steps (paper recipe) would take about" in err
    assert "add --yes" in err and "fewer --timesteps" in err
    assert not out.exists() or not any(out.iterdir())  # nothing written: refused before any work


def test_training_estimates_follow_the_recipe_rates():
    paper = job_cost.train_estimate("paper", 600_000)
    zoo = job_cost.train_estimate("zoo", 2_200_000)
    assert paper.seconds == pytest.approx(600_000 / job_cost.TRAIN_STEPS_PER_S["paper"])
    assert zoo.seconds == pytest.approx(2_200_000 / job_cost.TRAIN_STEPS_PER_S["zoo"])
    assert job_cost.train_estimate("paper", 10_000).seconds < job_cost.CONFIRM_ABOVE_S  # a quick run never asks


def test_yes_starts_a_long_training_without_asking(capsys, monkeypatch, tmp_path):
    from xrl_core.cli import foundation

    class Started(Exception):
        pass

    def started(*args, **kwargs):
        raise Started

    monkeypatch.setattr("sys.stdin", Stdin("", tty=False))
    monkeypatch.setattr(foundation, "train", started)  # where cmd_train looks it up
    with pytest.raises(Started):  # past the question, into the training itself
        foundation.cmd_train(foundation_args(tmp_path, yes=True))


def foundation_args(tmp_path, yes: bool):
    import argparse

    return argparse.Namespace(preset="paper", env_id="Acrobot-v1", timesteps=2_000_000, seed=0, record_every=1,
                              frozen_episodes=100, eval_episodes=20, out=str(tmp_path / "run"), overwrite=False,
                              yes=yes)
