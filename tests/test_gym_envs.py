"""Any Gymnasium env with zero code: derived specs, exact-state routes, a user's env module, and the
whole pipeline (collect, rank, inspect, explain, render) on classic control, Box2D and MuJoCo envs
with small PPO agents trained here."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from _metrics_fakes import RandomPolicy

from xrl_core.cli.main import main
from xrl_core.training.collect import run_episodes
from xrl_core.data.dataset import load_dataset
from xrl_core.envs.spec import (
    ENV_MODULES_VAR,
    MAX_FULL_GRID_DIMS,
    box_action_grid,
    get_env_spec,
    grid_point_names,
    make_env,
)
from xrl_core.foundations.errors import (
    NondeterministicEnvError,
    UnknownNameError,
    UnsupportedEnvError,
    UnsupportedSpaceError,
)
from xrl_core.envs.replay import restore_state, verify_replay
from xrl_core.envs.state_routes import ROUTES, probe_routes

ROOT = Path(__file__).resolve().parent.parent
HAS_MUJOCO = True
try:
    import mujoco  # noqa: F401
except ImportError:  # the [mujoco] extra is part of [test]; without it the MuJoCo cases skip
    HAS_MUJOCO = False
needs_mujoco = pytest.mark.skipif(not HAS_MUJOCO, reason="needs the [mujoco] extra")

# id -> (action kind, K, success rule, state route), as docs/ENVS.md reports them.
EXPECTED = {
    "CartPole-v1": ("discrete", 2, "truncated", "classic_state"),
    "MountainCar-v0": ("discrete", 3, "terminated", "classic_state"),
    "MountainCarContinuous-v0": ("continuous", 3, "terminated", "classic_state"),
    "Pendulum-v1": ("continuous", 3, "return_at_least", "classic_state"),
    "BipedalWalker-v3": ("continuous", 81, "return_at_least", "replay"),
    "InvertedPendulum-v5": ("continuous", 3, "truncated", "mujoco_state"),
}
DERIVED_IDS = [pytest.param(i, marks=needs_mujoco) if i == "InvertedPendulum-v5" else i for i in EXPECTED]


def run(capsys, *argv):
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def one_line_error(code, err, *needles):
    assert code == 2, err
    assert err.startswith("error: ") and err.strip().count("\n") == 0, err
    for needle in needles:
        assert needle in err, err


# -- derived specs ---------------------------------------------------------------------------------

@pytest.mark.parametrize("env_id", DERIVED_IDS)
def test_a_derived_spec_reads_the_env(env_id):
    kind, k, rule, route = EXPECTED[env_id]
    spec = get_env_spec(env_id)
    gspec = gym.spec(env_id)
    assert spec.derived and spec.replay_exact
    assert (spec.action_kind, spec.n_actions, spec.success_rule, spec.state_route) == (kind, k, rule, route)
    assert spec.max_episode_steps == gspec.max_episode_steps
    env = make_env(env_id)
    if spec.is_continuous:
        assert spec.action_grid.shape == (k, env.action_space.shape[0])
        assert all(env.action_space.contains(a) for a in spec.action_grid)
        low, high = env.action_space.low, env.action_space.high
        assert np.array_equal(spec.action_grid.min(axis=0), low) and np.array_equal(spec.action_grid.max(axis=0), high)
    else:
        # Named where xrl knows the family (CartPole, MountainCar: Gymnasium's documentation), else numbered.
        known = {"CartPole-v1": ("push left", "push right"),
                 "MountainCar-v0": ("accelerate left", "no acceleration", "accelerate right")}
        assert env.action_space.n == k
        assert spec.action_names == known.get(env_id, tuple(f"action {i}" for i in range(k)))
    env.close()
    if rule == "return_at_least":
        expected = gspec.reward_threshold if gspec.reward_threshold is not None else -200.0  # Pendulum: xrl's own
        assert spec.success_threshold == expected
    assert get_env_spec(env_id) is spec  # cached
    assert spec.to_dict()["derived"] is True
    assert spec.observation_dim == env.observation_space.shape[0]


def test_declared_outcomes():
    cart = get_env_spec("CartPole-v1")
    assert cart.outcome(True, False, 1.0) == "fell" and cart.outcome(False, True, 1.0) == "balanced"
    assert cart.is_success(500.0, False) and not cart.is_success(30.0, True)
    car = get_env_spec("MountainCar-v0")
    assert car.outcome(True, False, -1.0) == "goal reached" and car.shorter_is_better
    assert car.is_success(-120.0, True) and not car.is_success(-200.0, False)
    walker = get_env_spec("BipedalWalker-v3")
    assert walker.outcome(True, False, -100.0) == "fell"
    assert walker.outcome(True, False, 2.5) == "reached the end" and walker.outcome(False, True, 0.1) == "time limit"
    assert walker.outcome_color("fell") != walker.outcome_color("reached the end")
    pend = get_env_spec("Pendulum-v1")
    assert pend.action_names == ("[-2.0]", "[0.0]", "[2.0]")
    assert pend.is_success(-150.0, False) and not pend.is_success(-900.0, False)


def test_the_grid_is_capped_for_many_dimensions():
    full = box_action_grid(-np.ones(MAX_FULL_GRID_DIMS), np.ones(MAX_FULL_GRID_DIMS))
    assert full.shape == (3 ** MAX_FULL_GRID_DIMS, MAX_FULL_GRID_DIMS)
    low, high = np.array([-0.4] * 6, np.float32), np.array([0.4] * 6, np.float32)
    axes = box_action_grid(low, high)
    assert axes.shape == (13, 6) and np.array_equal(axes[0], np.zeros(6))
    # Every other point moves one dimension alone to its low or its high.
    moved = axes[1:] != 0
    assert np.all(moved.sum(axis=1) == 1) and {float(v) for v in axes[1:][moved]} == {np.float32(-0.4), np.float32(0.4)}
    unbounded = box_action_grid(np.array([-np.inf, 0.0]), np.array([np.inf, 1.0]))
    assert {tuple(r) for r in unbounded} >= {(-1.0, 0.0), (1.0, 1.0), (0.0, 0.5)}
    assert grid_point_names(np.array([[-2.0, 0.05]], np.float32)) == ("[-2.0, 0.05]",)


@pytest.mark.parametrize("env_id, space", [("FrozenLake-v1", "Discrete(16)"), ("CarRacing-v3", "(96, 96, 3)")])
def test_unsupported_spaces_are_one_line_naming_the_space(env_id, space, capsys):
    with pytest.raises(UnsupportedSpaceError, match="flat Box observations"):
        get_env_spec(env_id)
    code, _, err = run(capsys, "envs", env_id)
    one_line_error(code, err, env_id, space, "Discrete or one-dimensional Box actions")


def test_unknown_ids_stay_one_line(capsys):
    with pytest.raises(UnsupportedEnvError, match="no time limit"):
        get_env_spec("Blackjack-v1")
    code, _, err = run(capsys, "envs", "CartPol-v1")
    one_line_error(code, err, "unknown environment id", "Did you mean 'CartPole-v1'", "Acrobot-v1", "--env-module")
    # An id may name a module for gym.make to import; xrl never imports on a dataset's or a user's id alone.
    with pytest.raises(UnknownNameError, match="--env-module"):
        get_env_spec("json:CartPole-v1")


def test_a_derived_env_names_what_to_pass_instead_of_bundled_assets(capsys):
    code, _, err = run(capsys, "rank", "--env", "CartPole-v1")
    one_line_error(code, err, "CartPole-v1 has no bundled agent", "--agent ZIP", "xrl train CartPole-v1")


def test_xrl_envs_all_lists_every_gymnasium_id(capsys):
    code, out, _ = run(capsys, "envs", "--all", "--json")
    rows = {r["id"]: r for r in json.loads(out)}
    assert code == 0 and set(gym.registry) <= set(rows)
    assert rows["CartPole-v1"]["derived"] and rows["Acrobot-v1"]["derived"] is False
    assert "observes Discrete(16)" in rows["FrozenLake-v1"]["unsupported"]


# -- exact-state routes ----------------------------------------------------------------------------

@pytest.mark.parametrize("env_id", ["CartPole-v1", "MountainCar-v0", "MountainCarContinuous-v0", "Pendulum-v1",
                                    "Acrobot-v1", pytest.param("InvertedPendulum-v5", marks=needs_mujoco)])
def test_direct_routes_continue_exactly_like_the_recording(env_id):
    route = get_env_spec(env_id).state_route
    assert route != "replay"
    for traj in run_episodes(RandomPolicy(env_id, 3), env_id, seeds=[21, 22]):
        verify_replay(traj, env_id)
        for t in sorted({0, 1, traj.length // 2, traj.length - 1, traj.length}):
            env, obs = restore_state(traj, t, env_id, route=route)
            assert np.array_equal(obs, traj.observations[t])
            for i in range(t, traj.length):
                obs, reward, terminated, truncated, _ = env.step(traj.actions[i])
                assert np.array_equal(np.asarray(obs, np.float32), traj.observations[i + 1]), (env_id, t, i)
                assert reward == traj.rewards[i]
            if t < traj.length:  # the time limit counts from the episode's start
                assert (terminated, truncated) == (traj.terminated, traj.truncated)
            env.close()


def test_a_route_is_only_offered_where_it_applies():
    cart, walker = make_env("CartPole-v1"), make_env("BipedalWalker-v3")
    assert ROUTES["classic_state"].supports(cart) and not ROUTES["classic_state"].supports(walker)
    assert not ROUTES["mujoco_state"].supports(cart) and ROUTES["replay"].supports(walker)
    cart.close()
    walker.close()
    assert probe_routes(get_env_spec("BipedalWalker-v3")) == ("replay", True)


# -- a user's own env: --env-module, plugins, and a nondeterministic one --------------------------

ENV_MODULE = textwrap.dedent('''
    """A user's envs: a CartPole of their own, and one whose physics draws unseeded noise."""
    import numpy as np
    import gymnasium as gym
    from gymnasium.envs.classic_control.cartpole import CartPoleEnv


    class NoisyCartPole(CartPoleEnv):
        """Not deterministic under seed + action replay: its noise is not drawn from self.np_random."""

        def step(self, action):
            obs, reward, terminated, truncated, info = super().step(action)
            self.state = self.state + np.random.default_rng().normal(0, 1e-4, 4)
            return np.array(self.state, dtype=np.float32), reward, terminated, truncated, info


    gym.register("{name}/MyCartPole-v0", entry_point=CartPoleEnv, max_episode_steps=100)
    gym.register("{name}/NoisyCartPole-v0", entry_point=NoisyCartPole, max_episode_steps=100)
    class _Idle(gym.Env):
        def reset(self, *, seed=None, options=None):
            super().reset(seed=seed)
            return self.observation_space.sample(), {}

        def step(self, action):
            return self.observation_space.sample(), 0.0, False, False, {}


    class DictObservations(_Idle):
        observation_space = gym.spaces.Dict({"pos": gym.spaces.Box(-1, 1, (2,))})
        action_space = gym.spaces.Discrete(2)


    class MultiDiscreteActions(_Idle):
        observation_space = gym.spaces.Box(-1, 1, (3,))
        action_space = gym.spaces.MultiDiscrete([2, 3])


    gym.register("{name}/DictObs-v0", entry_point=DictObservations, max_episode_steps=10)
    gym.register("{name}/MultiDiscrete-v0", entry_point=MultiDiscreteActions, max_episode_steps=10)
    gym.register("{name}/ShortWalker-v0", entry_point="gymnasium.envs.box2d.bipedal_walker:BipedalWalker",
                 max_episode_steps=40)
''')


@pytest.fixture
def env_module(tmp_path, monkeypatch, request):
    """A module that registers two envs with gymnasium, importable here and in subprocesses."""
    name = f"user_envs_{request.node.name.split('[')[0][-20:]}_{os.getpid()}"
    (tmp_path / f"{name}.py").write_text(ENV_MODULE.replace("{name}", name))
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(tmp_path), str(ROOT), os.environ.get("PYTHONPATH", "")]))
    monkeypatch.setenv(ENV_MODULES_VAR, "")  # load_env_modules writes it; restored after the test
    return name


def test_env_module_makes_a_custom_env_work(env_module, capsys):
    env_id = f"{env_module}/MyCartPole-v0"
    code, _, err = run(capsys, "envs", env_id)
    one_line_error(code, err, "unknown environment id")  # not imported: xrl does not know it
    code, out, _ = run(capsys, "envs", env_id, "--env-module", env_module, "--json")
    (row,) = json.loads(out)
    assert code == 0 and row["derived"] and row["max_episode_steps"] == 100 and row["state_route"] == "classic_state"
    assert env_module in os.environ[ENV_MODULES_VAR].split(",")
    # Worker processes see the module through the environment and derive the same spec.
    script = f"from xrl_core.envs.spec import get_env_spec; print(get_env_spec({env_id!r}).state_route)"
    r = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120, check=False)
    assert r.returncode == 0 and r.stdout.strip() == "classic_state", r.stderr[-500:]
    code, _, err = run(capsys, "envs", env_id, "--env-module", "no_such_env_module_here")
    one_line_error(code, err, "no_such_env_module_here", "PYTHONPATH")


@pytest.mark.parametrize("which, space", [("DictObs-v0", "observes Dict("), ("MultiDiscrete-v0", "acts in MultiDiscrete(")])
def test_a_custom_env_of_unsupported_spaces_is_one_line(env_module, which, space, capsys):
    code, _, err = run(capsys, "envs", f"{env_module}/{which}", "--env-module", env_module)
    one_line_error(code, err, f"{env_module}/{which}", space, "flat Box observations", "Discrete or one-dimensional Box")


class StandStill:
    """A policy that never moves: enough to branch a custom env without training an agent."""

    def __init__(self, spec):
        self.spec = spec

    def act(self, obs, deterministic=True, rng=None, noise=None):
        return np.zeros((len(obs), self.spec.action_grid.shape[1]), np.float32)


def test_worker_processes_import_the_env_module(env_module):
    """The tree engine's walker is a separate process: it must import the user's module too."""
    from xrl_core.envs.spec import load_env_modules
    from xrl_core.engines.spec import BranchSpec
    from xrl_core.engines.jobs import choose_engine, run_branches

    load_env_modules([env_module])
    env_id = f"{env_module}/ShortWalker-v0"
    spec = get_env_spec(env_id)
    assert spec.state_route == "replay" and spec.max_episode_steps == 40
    traj = run_episodes(StandStill(spec), env_id, seeds=[3])[0]
    agent = StandStill(spec)
    specs = [BranchSpec(step=s, forced=((s, k),)) for s in (5, 20) for k in (0, 80)]
    assert choose_engine(agent, specs, "tree") == "tree"
    served = run_branches(agent, traj, specs, engine="tree")
    inline = run_branches(agent, traj, specs, engine="inline")
    for a, b in zip(served, inline):
        assert np.array_equal(a.observations, b.observations) and np.array_equal(a.rewards, b.rewards)
        assert a.truncated and len(a.rewards) == 40 - a.spec.step


def test_workers_started_from_a_thread_import_the_env_module(env_module):
    """From a thread (the dashboard) workers come from a forkserver, which does not share this process's
    imports: xrl_core.engines.executors passes the env modules down."""
    import threading
    from multiprocessing import forkserver

    from xrl_core.envs.spec import load_env_modules
    from xrl_core.engines.executors import process_context
    from xrl_core.engines.spec import BranchSpec
    from xrl_core.engines.jobs import run_branches

    process_context("forkserver")
    forkserver.ensure_running()  # started before the module is named: it does not have it in its environment
    load_env_modules([env_module])
    env_id = f"{env_module}/ShortWalker-v0"
    spec = get_env_spec(env_id)
    agent = StandStill(spec)
    traj = run_episodes(agent, env_id, seeds=[3])[0]
    specs = [BranchSpec(step=s, forced=((s, k),)) for s in (5, 10, 20, 30) for k in (0, 80)]
    inline = run_branches(agent, traj, specs, engine="inline", workers=1)
    got = {}
    t = threading.Thread(target=lambda: got.update(out=run_branches(agent, traj, specs, engine="inline", workers=2)))
    t.start()
    t.join(timeout=120)
    assert len(got["out"]) == len(inline)
    for a, b in zip(got["out"], inline):
        assert np.array_equal(a.observations, b.observations) and np.array_equal(a.rewards, b.rewards)


def test_a_plugin_that_registers_with_gymnasium_works_the_same(env_module):
    env = {**os.environ, "XRL_PLUGINS": env_module}
    r = subprocess.run([sys.executable, "-m", "xrl_core.cli.main", "envs", f"{env_module}/MyCartPole-v0", "--json"],
                       env=env, capture_output=True, text=True, timeout=120, cwd=ROOT, check=False)
    assert r.returncode == 0, r.stderr[-500:]
    row = json.loads(r.stdout)[0]
    assert row["derived"] and row["state_route"] == "classic_state" and row["max_episode_steps"] == 100


def test_a_nondeterministic_env_is_refused_by_name(env_module, tmp_path, capsys, monkeypatch):
    import importlib

    importlib.import_module(env_module)
    env_id = f"{env_module}/NoisyCartPole-v0"
    spec = get_env_spec(env_id)
    assert spec.derived and not spec.replay_exact and spec.to_dict()["replay_exact"] is False
    traj = run_episodes(RandomPolicy(env_id), env_id, seeds=[4])[0]
    for call in (lambda: verify_replay(traj, env_id), lambda: restore_state(traj, 3, env_id)):
        with pytest.raises(NondeterministicEnvError, match=f"{env_id} is not deterministic under seed"):
            call()
    # collect refuses before any work: before it even reads the agent.
    agent = tmp_path / "agent.zip"
    out = tmp_path / "noisy.parquet"
    code, _, err = run(capsys, "collect", "--env-module", env_module, "--env", env_id, "--agent", agent,
                       "--episodes", "1", "--out", out)
    one_line_error(code, err, env_id, "not deterministic under seed + action replay")
    assert not out.exists()
    # A spec that claims exact replay is still caught at the first restore, and told apart from a
    # dataset of another env version: two fresh replays disagree with each other.
    from dataclasses import replace

    from xrl_core.envs import spec as envs

    monkeypatch.setitem(envs._DERIVED, env_id, replace(spec, replay_exact=True))
    with pytest.raises(NondeterministicEnvError, match="two replays of episode 0 from seed 4 part at step"):
        restore_state(traj, traj.length, env_id, route="replay")


# -- end to end: small PPO agents trained here -----------------------------------------------------

# Extra options per env: BipedalWalker's 24 observations take at most 5 bins for the tabular
# Q-estimator, and its 81 grid points are branched on three of them.
E2E = {
    "CartPole-v1": ([], []),
    "MountainCar-v0": ([], []),
    "MountainCarContinuous-v0": ([], []),
    "BipedalWalker-v3": (["--q-param", "bins=5"], ["--actions", "0,40,80"]),
    "InvertedPendulum-v5": ([], []),
}


@pytest.mark.slow
@pytest.mark.parametrize("env_id", [pytest.param(i, marks=needs_mujoco) if i == "InvertedPendulum-v5" else i
                                    for i in E2E])
def test_collect_rank_inspect_explain_render(env_id, tiny_run, tmp_path, capsys):
    q_opts, action_opts = E2E[env_id]
    spec = get_env_spec(env_id)
    trained = tiny_run(env_id)
    agent = str(trained.agent_path)
    collected = tmp_path / "collected.parquet"
    code, _, err = run(capsys, "collect", "--env", env_id, "--agent", agent, "--episodes", "2", "--seed", "7",
                       "--out", collected, "--verify")
    assert code == 0, err
    assert len(load_dataset(collected, env_id=env_id)) == 2
    base = ["--env", env_id, "--agent", agent, "--dataset", str(trained.training_dataset)]

    code, out, err = run(capsys, "rank", *base, *q_opts, "--top", "3", "--json")
    assert code == 0, err
    ranking = json.loads(out)
    assert ranking["env_id"] == env_id and ranking["trajectories"]
    assert all(np.isfinite(t["importance"]) for t in ranking["trajectories"])
    shortest = min(ranking["trajectories"], key=lambda t: t["length"])
    episode, length = shortest["episode_id"], shortest["length"]

    code, out, err = run(capsys, "inspect", *base, *q_opts, "--trajectory", episode, "--json")
    assert code == 0, err
    steps = json.loads(out)["steps"]
    assert len(steps) == length and all(len(s["probs"]) == spec.n_actions for s in steps)

    step = max(0, length - 3)  # branches from late in the episode are short: they run to the env's limit
    code, out, err = run(capsys, "explain", *base, *q_opts, "--trajectory", episode, "--branch-steps", step,
                         *action_opts, "--json")
    assert code == 0, err
    explained = json.loads(out)
    assert explained["branch_steps"] == [step] and explained["branches"]
    # one comparison per alternative; with sampled continuations each alternative plays several branches
    alternatives = {(b["step"], b["action"] if not isinstance(b["action"], list) else tuple(b["action"]))
                    for b in explained["branches"]}
    assert explained["summary"]["total"] == len(alternatives)
    assert explained["summary"]["branches"] == len(explained["branches"])
    endings = {spec.outcome(False, True, 0.0), spec.outcome(True, False, 0.0), spec.outcome(True, False, -100.0)}
    assert {b["outcome"] for b in explained["branches"]} <= endings

    still = tmp_path / "frame.png"
    code, _, err = run(capsys, "render", *base, "--trajectory", episode, "--step", step, "--out", still)
    assert code == 0, err
    from PIL import Image

    frame = np.asarray(Image.open(still).convert("RGB"))
    assert frame.ndim == 3 and frame.std() > 1.0  # a drawn scene, not a blank image


@pytest.mark.slow
@needs_mujoco
def test_mujoco_video(tiny_run, tmp_path, capsys):
    trained = tiny_run("InvertedPendulum-v5")
    ds = load_dataset(trained.training_dataset, env_id="InvertedPendulum-v5")
    traj = min(ds.trajectories, key=lambda t: t.length)
    video = tmp_path / "branches.mp4"
    code, _, err = run(capsys, "render", "--env", "InvertedPendulum-v5", "--agent", trained.agent_path, "--dataset",
                       trained.training_dataset, "--trajectory", traj.episode_id, "--step", max(0, traj.length - 2),
                       "--out", video)
    assert code == 0, err
    assert video.stat().st_size > 1000
