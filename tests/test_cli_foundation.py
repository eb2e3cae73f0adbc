"""The xrl command: envs, collect, info; each bad input is one line on stderr and a non-zero exit."""

import json
import subprocess
import sys

import pytest

from xrl_core.cli.main import main
from xrl_core.data.dataset import load_dataset
from xrl_core.envs.replay import verify_replay


def run(capsys, *argv):
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def test_envs_json(capsys):
    code, out, _ = run(capsys, "envs", "--json")
    envs = json.loads(out)
    registered = {e["id"] for e in envs if not e["derived"]}
    assert code == 0 and registered == {"Acrobot-v1", "LunarLander-v3", "LunarLanderContinuous-v3"}
    llc = next(e for e in envs if e["id"] == "LunarLanderContinuous-v3")
    assert len(llc["action_grid"]) == 9
    # Without ids: the registered envs and the documented derived ones (docs/ENVS.md).
    derived = {e["id"] for e in envs if e.get("derived")}
    assert {"CartPole-v1", "MountainCar-v0", "Pendulum-v1", "BipedalWalker-v3"} <= derived


def test_collect_info_and_replay(tiny_run, tmp_path, capsys):
    run_ = tiny_run("LunarLander-v3")
    out_file = tmp_path / "d.parquet"
    code, _, err = run(capsys, "collect", "--agent", str(run_.agent_path), "--env", "LunarLander-v3",
                       "--episodes", "3", "--seed", "9", "--out", str(out_file))
    assert code == 0 and "wrote" in err
    ds = load_dataset(out_file, env_id="LunarLander-v3")
    assert len(ds) == 3
    for traj in ds.trajectories:
        verify_replay(traj, "LunarLander-v3")
    code, out, _ = run(capsys, "info", str(out_file), "--json")
    info = json.loads(out)
    assert code == 0 and info["episodes"] == 3 and info["sources"]["frozen_policy"] == 3
    assert info["steps"] == ds.total_steps
    code, out, _ = run(capsys, "info", str(out_file))
    assert "episodes 3" in out


@pytest.mark.parametrize(
    "argv_fn, message",
    [
        (lambda r, t: ["collect", "--agent", str(t / "nope.zip"), "--env", "LunarLander-v3", "--episodes", "1", "--out", str(t / "o.parquet")], "does not exist"),
        (lambda r, t: ["collect", "--agent", str(r.training_dataset), "--env", "LunarLander-v3", "--episodes", "1", "--out", str(t / "o.parquet")], "not a stable-baselines3 agent"),
        (lambda r, t: ["collect", "--agent", str(r.agent_path), "--env", "LunarLanderContinuous-v3", "--episodes", "1", "--out", str(t / "o.parquet")], "trained for another env"),
        (lambda r, t: ["collect", "--agent", str(r.agent_path), "--env", "NoSuchEnv-v0", "--episodes", "1", "--out", str(t / "o.parquet")], "unknown environment id"),
        (lambda r, t: ["collect", "--agent", str(r.agent_path), "--env", "LunarLander-v3", "--episodes", "1", "--out", str(r.agent_path / "o.parquet")], "cannot write"),
        (lambda r, t: ["info", str(r.agent_path)], "not a readable Parquet file"),
        (lambda r, t: ["collect", "--agent", str(r.agent_path), "--env", "LunarLander-v3", "--episodes", "1", "--out", str(t / "o.csv")], "ending in .parquet"),
        # A wrong --algo said "if it is another algorithm pass --algo", to a user who just had.
        (lambda r, t: ["collect", "--agent", str(r.agent_path), "--algo", "DQN", "--env", "LunarLander-v3", "--episodes", "1", "--out", str(t / "o.parquet")], "the file looks like PPO: pass --algo PPO, or drop --algo"),
    ],
)
def test_bad_input_is_one_clear_line(tiny_run, tmp_path, capsys, argv_fn, message):
    code, out, err = run(capsys, *argv_fn(tiny_run("LunarLander-v3"), tmp_path))
    assert code == 2
    assert message in err and "Traceback" not in err
    assert err.startswith("error: ") and err.strip().count("\n") == 0
    assert not (tmp_path / "o.parquet").exists()


def test_dataset_for_another_env_via_cli(tiny_run, capsys):
    acro = tiny_run("Acrobot-v1")
    from argparse import Namespace

    from xrl_core.cli.common import load_dataset_arg
    from xrl_core.foundations.errors import DatasetError

    with pytest.raises(DatasetError, match="not LunarLander-v3"):
        load_dataset_arg(Namespace(env="LunarLander-v3", dataset=str(acro.training_dataset), dataset_kind="training"))


def test_console_script_runs_as_a_process():
    proc = subprocess.run([sys.executable, "-m", "xrl_core.cli.main", "envs"], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0 and "Acrobot-v1" in proc.stdout
    proc = subprocess.run([sys.executable, "-m", "xrl_core.cli.main", "info", "/no/such.parquet"], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr and "does not exist" in proc.stderr


@pytest.mark.parametrize(
    "argv, message",
    [
        (["collect", "--env", "Acrobot-v1", "--episodes", "1", "--seed", "-1"], "--seed must be 0 or more"),
        (["train", "Acrobot-v1", "--timesteps", "0"], "--timesteps must be at least 1"),
        (["train", "Acrobot-v1", "--timesteps", "64", "--seed", "-1"], "--seed must be at least 0"),
        (["train", "Acrobot-v1", "--timesteps", "64", "--record-every", "0"], "--record-every must be at least 1"),
        (["train", "Acrobot-v1", "--timesteps", "64", "--frozen-episodes", "-2"], "--frozen-episodes must be at least 0"),
        (["train", "Acrobot-v1", "--timesteps", "64", "--eval-episodes", "0"], "--eval-episodes must be at least 1"),
        (["train", "Acrobt-v1", "--timesteps", "64"], "Did you mean 'Acrobot-v1'"),
    ],
)
def test_bad_collect_and_train_numbers_fail_before_any_work(tmp_path, capsys, argv, message):
    # A negative seed was a numpy traceback; --timesteps 0 and --eval-episodes 0 crashed after training had
    # already written agent.zip. Now each is one line and nothing is written.
    out = tmp_path / ("run" if argv[0] == "train" else "d.parquet")
    code, _, err = run(capsys, *argv, "--out", str(out))
    assert code == 2
    assert message in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert not out.exists()


def test_success_rate_reads_100_percent_only_when_every_episode_succeeded():
    # `xrl info --env Acrobot-v1` said "success rate 100% (terminated 1244, truncated 5)": 1244/1249 rounded.
    from xrl_core.data.summary import format_share

    assert format_share(1244 / 1249) == "99.6%"
    assert format_share(1.0) == "100%" and format_share(0.0) == "0%" and format_share(0.5) == "50%"
    assert format_share(0.003) == "0.3%"
    assert format_share(99999 / 100000) == ">99.9%" and format_share(1 / 100000) == "<0.1%"


def test_info_file_with_env_checks_the_env(tiny_run, capsys):
    acro = tiny_run("Acrobot-v1")
    code, out, _ = run(capsys, "info", str(acro.training_dataset), "--env", "Acrobot-v1", "--json")
    assert code == 0 and json.loads(out)["env_id"] == "Acrobot-v1"
    code, _, err = run(capsys, "info", str(acro.training_dataset), "--env", "LunarLander-v3")
    assert code == 2 and "not LunarLander-v3" in err


@pytest.mark.parametrize("argv, suggestion", [(["rnak"], "Did you mean 'rank'? See xrl --help"),
                                              (["rank", "--aggregate", "maxx"], "Did you mean 'max'? See xrl rank --help")])
def test_a_mistyped_command_or_choice_is_answered_with_did_you_mean(capsys, argv, suggestion):
    code, _, err = run(capsys, *argv)
    assert code == 2 and suggestion in err and len(err.strip().splitlines()) == 1
