"""Plugins: a metric and an env spec from the user's own module show up in the CLI, its help and
the dashboard with no other change. Run in subprocesses, so the registries of this test session stay
as they are."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent

PLUGIN = textwrap.dedent('''
    """A newcomer's plugin: one radical term and one environment."""
    import numpy as np

    from xrl_core.envs.spec import EnvSpec, register_env
    from xrl_core.foundations.params import ParamSpec
    from xrl_core.metrics.radical import RadicalTerm, register_radical


    def value_gap(v_t, scale):
        """R = scale * |V(s_t) - mean_t V(s_t)| (a toy: how unusual the state's value is); v_t holds o_0..o_T."""
        v = v_t[:-1]
        return scale * np.abs(v - np.mean(v))


    register_radical(RadicalTerm("value_gap", value_gap, ("v_t",), (ParamSpec("scale", "float", 1.0, min=0.0),),
                                 title="Value gap", formula="scale * |V(s) - mean V|"))


    def _cartpole_outcome(terminated, truncated, last_reward):
        return "fell" if terminated else ("balanced" if truncated else "running")


    register_env(EnvSpec(id="CartPole-v1", action_kind="discrete", action_names=("push left", "push right"),
                         max_episode_steps=500, success_threshold=None, shorter_is_better=False,
                         state_route="replay", outcome=_cartpole_outcome, success_rule="truncated",
                         story="a cart must keep a pole upright by pushing left or right.",
                         outcome_colors={"balanced": (0, 158, 115), "fell": (213, 94, 0)}))
''')


@pytest.fixture(scope="module")
def plugin_env(tmp_path_factory):
    folder = tmp_path_factory.mktemp("plugin")
    (folder / "my_xrl_plugin.py").write_text(PLUGIN)
    env = dict(os.environ)
    env["XRL_PLUGINS"] = "my_xrl_plugin"
    env["PYTHONPATH"] = os.pathsep.join([str(folder), str(ROOT), env.get("PYTHONPATH", "")])
    return env


def xrl(env, *args):
    return subprocess.run([sys.executable, "-m", "xrl_core.cli.main", *args], env=env, capture_output=True, text=True,
                          timeout=300, cwd=ROOT)


def test_a_plugin_metric_is_in_the_help_and_ranks(plugin_env, tiny_run):
    assert "value_gap" in xrl(plugin_env, "rank", "--help").stdout
    run = tiny_run("Acrobot-v1")
    r = xrl(plugin_env, "rank", "--env", "Acrobot-v1", "--agent", str(run.agent_path), "--dataset",
            str(run.training_dataset), "--metric", "value_gap:scale=2", "--top", "2", "--json")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["metric"]["name"] == "value_gap" and out["metric"]["params"]["scale"] == 2.0, out["metric"]


def test_a_plugin_env_is_listed_with_its_own_success_rule(plugin_env):
    r = xrl(plugin_env, "envs", "--json")
    assert r.returncode == 0, r.stderr
    envs = {e["id"]: e for e in json.loads(r.stdout)}
    assert envs["CartPole-v1"]["success_rule"] == "truncated"
    from xrl_core.envs.spec import EnvSpec

    with pytest.raises(ValueError, match="success_rule"):
        EnvSpec("X-v0", "discrete", ("a",), 10, None, False, "replay", outcome=lambda *a: "", success_rule="maybe")


def test_the_dashboard_offers_a_plugin_metric_and_every_page_works_with_it(plugin_env):
    script = textwrap.dedent(f'''
        from streamlit.testing.v1 import AppTest
        from dashboard.pages import PAGES
        at = AppTest.from_file({str(ROOT / "dashboard" / "app.py")!r}, default_timeout=300).run()
        assert not at.exception, [e.value for e in at.exception]
        offered = any(o.startswith("value_gap") for o in at.selectbox(key="metric").options)
        at.selectbox(key="metric").set_value(next(o for o in at.selectbox(key="metric").options
                                                  if o.startswith("value_gap"))).run()
        for key, page in PAGES.items():  # every page on the bundled LunarLander data, the plugin's metric chosen
            at.switch_page(page).run()
            assert not at.exception, (key, [e.value for e in at.exception])
            assert not at.error, (key, [e.value for e in at.error])
            assert at.selectbox(key="metric").value.startswith("value_gap"), key
        print(offered)
    ''')
    r = subprocess.run([sys.executable, "-c", script], env=plugin_env, capture_output=True, text=True, timeout=600,
                       cwd=ROOT)
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.strip().splitlines()[-1] == "True"


def test_a_plugin_that_cannot_be_imported_is_one_line(plugin_env):
    env = {**plugin_env, "XRL_PLUGINS": "no_such_plugin_module"}
    r = xrl(env, "envs")
    assert r.returncode == 2 and "no_such_plugin_module" in r.stderr and "PYTHONPATH" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


def test_a_plugin_env_has_no_bundled_data_and_says_what_to_pass(plugin_env):
    """Registered is not bundled: a plugin's env has no assets, and the commands that would read them
    say so (the --agent and --dataset to pass), not "rebuild them with assets/build.py"."""
    for argv in (["info", "--env", "CartPole-v1"], ["rank", "--env", "CartPole-v1"]):
        r = xrl(plugin_env, *argv)
        assert r.returncode == 2 and "CartPole-v1 has no bundled agent" in r.stderr and "--agent ZIP" in r.stderr, r.stderr
        assert "assets/build.py" not in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr


@pytest.mark.parametrize("variable", ["XRL_ENV_MODULES", "XRL_PLUGINS"])
def test_a_users_env_named_once_in_a_variable_is_known_to_every_command(variable, tmp_path):
    """A module that registers its env with Gymnasium (tests/_one_decision_env.py), named once in the
    environment, not with --env-module on each command: train, collect, rank, inspect and explain
    take its id."""
    from _one_decision_env import ENV_ID

    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT / "tests"), str(ROOT), env.get("PYTHONPATH", "")])
    env.pop("XRL_ENV_MODULES", None)
    env.pop("XRL_PLUGINS", None)
    r = xrl(env, "rank", "--env", ENV_ID)
    assert r.returncode == 2 and "--env-module" in r.stderr, r.stderr  # unknown without the variable
    env[variable] = "_one_decision_env"
    run, out = tmp_path / "run", tmp_path / "collected.parquet"
    files = ["--agent", str(run / "agent.zip"), "--dataset", str(run / "training.parquet")]
    for argv in (["train", ENV_ID, "--timesteps", "256", "--out", str(run), "--frozen-episodes", "1",
                  "--eval-episodes", "1"],
                 ["collect", "--env", ENV_ID, "--agent", str(run / "agent.zip"), "--episodes", "2", "--out", str(out)],
                 ["rank", "--env", ENV_ID, *files, "--top", "2", "--json"],
                 ["inspect", "--env", ENV_ID, *files, "--trajectory", "0", "--json"],
                 ["explain", "--env", ENV_ID, *files, "--json"]):
        r = xrl(env, *argv)
        assert r.returncode == 0, (argv[0], r.stderr[-2000:])
    assert out.exists() and json.loads(r.stdout)


def test_plugins_from_entry_points_are_passed_to_the_processes_xrl_starts(tmp_path, monkeypatch):
    """A lean process (the walkers that fork env copies) imports only the plugins named in XRL_PLUGINS,
    so load_plugins leaves there those it found through the installed entry points too."""
    from xrl_core.foundations import plugins

    (tmp_path / "xrl_entry_point_plugin.py").write_text("")  # registers nothing: the name is what travels
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setenv("XRL_PLUGINS", "")
    monkeypatch.setattr(plugins, "plugin_names", lambda: ["xrl_entry_point_plugin"])
    assert "xrl_entry_point_plugin" in plugins.load_plugins()
    assert os.environ["XRL_PLUGINS"].split(",")[-1] == "xrl_entry_point_plugin"
    assert "xrl_entry_point_plugin" in plugins.load_listed_plugins()
