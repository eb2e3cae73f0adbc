"""The tree engine: forked copies of a walker play their branches with the numpy policy.

Its branches must be the inline engine's bit for bit (actions, rewards, observations, end flags),
whoever plays them and however actions are forced; it refuses an episode that does not replay,
reports a failing env, leaves no process behind, and ``auto`` takes it only where it applies.
"""

from __future__ import annotations

import dataclasses
import os
import time

import numpy as np
import pytest

from _evil import nudged
from xrl_core.agents.agent import load_agent
from xrl_core.training.collect import run_episodes
from xrl_core.counterfactuals.records import alternative_indices
from xrl_core.engines.spec import BranchSpec
from xrl_core.engines.jobs import choose_engine, run_branches
from xrl_core.engines.tree import tree_groups, tree_replay_steps


@pytest.fixture(scope="module")
def lander(tiny_run):
    run = tiny_run("LunarLander-v3")
    agent = load_agent(run.agent_path, "LunarLander-v3")
    return agent, run_episodes(agent, "LunarLander-v3", seeds=[321])[0]


def _same(a, b) -> None:
    assert len(a) == len(b)
    for x, y in zip(a, b):
        assert x.spec == y.spec and (x.terminated, x.truncated) == (y.terminated, y.truncated)
        assert x.actions.dtype == y.actions.dtype and np.array_equal(x.actions, y.actions)
        assert np.array_equal(x.rewards, y.rewards) and x.rewards.dtype == y.rewards.dtype
        assert np.array_equal(x.observations, y.observations) and x.observations.shape == y.observations.shape


def _specs(agent, traj, every: int = 3, hold: int = 1):
    return [BranchSpec.hold(t, k, hold) for t in range(0, traj.length, every)
            for k in alternative_indices(agent.spec, traj.actions[t])]


@pytest.mark.parametrize("hold", [1, 3])
def test_the_tree_engine_plays_the_inline_engines_branches_bit_for_bit(lander, hold):
    agent, traj = lander
    specs = _specs(agent, traj, hold=hold)
    assert choose_engine(agent, specs, "tree") == "tree"
    _same(run_branches(agent, traj, specs, engine="inline", workers=1), run_branches(agent, traj, specs, engine="tree"))


def test_branches_cut_by_the_time_limit_end_as_the_inline_engines_do():
    """The copies play gymnasium's TimeLimit themselves (the env inside it, truncated at its step
    count): the bundled agent hovers for the rest of the 1000 steps in some of these branches."""
    from xrl_core.data.assets import bundled
    from xrl_core.data.dataset import load_dataset

    assets = bundled("LunarLander-v3")
    agent = load_agent(assets.agent, "LunarLander-v3")
    traj = load_dataset(assets.folder / "training.parquet", env_id="LunarLander-v3").by_id(1610)
    specs = [BranchSpec.hold(t, k, 1) for t in range(72, 100, 6) for k in alternative_indices(agent.spec, traj.actions[t])]
    tree = run_branches(agent, traj, specs, engine="tree")
    assert sum(b.truncated for b in tree) >= 2
    assert all(b.spec.step + b.length == 1000 for b in tree if b.truncated)
    _same(run_branches(agent, traj, specs, engine="inline", workers=1), tree)


def test_sampled_branches_draw_the_inline_engines_noise_on_the_tree_engine(lander, tmp_path):
    import stable_baselines3 as sb3

    agent, traj = lander
    specs = [BranchSpec.hold(t, k, 1, sample) for t in range(0, traj.length, 9) for k in (0, 2) for sample in range(3)]
    _same(run_branches(agent, traj, specs, stochastic=True, seed=7, engine="inline", workers=1),
          run_branches(agent, traj, specs, stochastic=True, seed=7, engine="tree"))
    sb3.DQN("MlpPolicy", "LunarLander-v3", device="cpu", learning_starts=0, buffer_size=100, seed=1,
            exploration_final_eps=0.25).save(tmp_path / "q.zip")
    q = load_agent(tmp_path / "q.zip", "LunarLander-v3")
    q_traj = run_episodes(q, "LunarLander-v3", seeds=[12])[0]
    q_specs = [BranchSpec.hold(t, 1, 1, sample) for t in range(0, q_traj.length, 7) for sample in range(2)]
    _same(run_branches(q, q_traj, q_specs, stochastic=True, seed=3, engine="inline", workers=1),
          run_branches(q, q_traj, q_specs, stochastic=True, seed=3, engine="tree"))


def test_forced_windows_and_scattered_steps_as_fidelity_forces_them(lander):
    agent, traj = lander
    t = traj.length // 3
    specs = [BranchSpec(t, ((t, 0), (t + 1, 3), (t + 2, 0))), BranchSpec(2, ((2, 1), (9, 2), (30, 1))),
             BranchSpec(t, ()), BranchSpec(traj.length - 1, ((traj.length - 1, 2),))]
    _same(run_branches(agent, traj, specs, engine="inline", workers=1), run_branches(agent, traj, specs, engine="tree"))


def test_rows_the_copy_is_unsure_of_are_answered_by_torch(lander, monkeypatch):
    """With an impossible margin every action comes from the parent's torch policy: still the same."""
    import xrl_core.engines.numpy_policy as gn

    agent, traj = lander
    real = gn.greedy_net
    monkeypatch.setattr(gn, "greedy_net", lambda a: dataclasses.replace(real(a), margin=1e9))
    specs = _specs(agent, traj, every=7)
    _same(run_branches(agent, traj, specs, engine="inline", workers=1), run_branches(agent, traj, specs, engine="tree"))
    _same(run_branches(agent, traj, specs, stochastic=True, seed=2, engine="inline", workers=1),
          run_branches(agent, traj, specs, stochastic=True, seed=2, engine="tree"))


def test_the_policy_that_acted_plays_its_branches_on_the_tree_engine_too():
    from xrl_core.data.assets import bundled
    from xrl_core.data.dataset import load_dataset
    from xrl_core.counterfactuals.policies import resolve_policy_source

    b = bundled("LunarLander-v3")
    agent = load_agent(b.agent, "LunarLander-v3")
    ds = load_dataset(b.dataset("training"), env_id="LunarLander-v3")
    traj = next(t for t in ds.trajectories if len(set(t.checkpoint_ids)) > 1 and t.length < 400)
    policies = resolve_policy_source(agent, ds, "episode").for_trajectory(traj)
    specs = _specs(agent, traj, every=max(1, traj.length // 12))
    assert len({id(policies.for_step(s.step)) for s in specs}) > 1  # more than one checkpoint acts
    _same(run_branches(agent, traj, specs, policies=policies, engine="inline", workers=1),
          run_branches(agent, traj, specs, policies=policies, engine="tree"))


def test_a_group_whose_rows_two_policies_play_asks_one_question_at_a_time(monkeypatch):
    """Rows of one group on both sides of a checkpoint switch, every row asking torch (an impossible
    margin): a tick asks for each policy's rows, the second question only once the first is answered."""
    import xrl_core.engines.numpy_policy as gn
    from xrl_core.data.assets import bundled
    from xrl_core.data.dataset import load_dataset
    from xrl_core.counterfactuals.policies import resolve_policy_source

    b = bundled("LunarLander-v3")
    agent = load_agent(b.agent, "LunarLander-v3")
    ds = load_dataset(b.dataset("training"), env_id="LunarLander-v3")
    traj = next(t for t in ds.trajectories if len(set(t.checkpoint_ids)) > 1 and t.length < 400)
    switch = int(traj.checkpoint_starts[1])
    policies = resolve_policy_source(agent, ds, "episode").for_trajectory(traj)
    specs = [BranchSpec.hold(t, k, 1) for t in range(max(0, switch - 2), min(traj.length, switch + 2))
             for k in alternative_indices(agent.spec, traj.actions[t])]
    assert len({id(policies.for_step(s.step)) for s in specs}) == 2 and len(tree_groups(list(enumerate(specs)))) == 1
    real = gn.greedy_net
    monkeypatch.setattr(gn, "greedy_net", lambda a: dataclasses.replace(real(a), margin=1e9))
    _same(run_branches(agent, traj, specs, policies=policies, engine="inline", workers=1),
          run_branches(agent, traj, specs, policies=policies, engine="tree"))

    # The copy's loop itself (lockstep with the copy-or-ask source), in this process.
    from xrl_core.engines.lockstep import BATCH, act_rows
    from xrl_core.engines.walker import ActionSet, play_group
    from xrl_core.engines.lean_env import make_branch_env

    acting = [policies.for_step(specs[0].step), policies.for_step(specs[-1].step)]
    group = [(i, sp, acting.index(policies.for_step(sp.step)), None) for i, sp in enumerate(specs)]
    envs = []
    for _, sp, *_ in group:  # env i at row i's step, where the walker takes it
        env = make_branch_env("LunarLander-v3")
        env.reset(seed=int(traj.seed))
        for a in traj.actions[:sp.step]:
            env.step(int(a))
        envs.append(env)
    asked = []

    def ask(net, obs, u):
        asked.append(net)
        return act_rows(acting[net], obs, None, BATCH, False)

    setup = {"observations": traj.observations, "nets": [gn.greedy_net(p) for p in acting], "stochastic": False,
             "actions": ActionSet(False, None, tuple(agent.spec.env_action(k) for k in range(agent.spec.n_actions)))}
    played = dict(play_group(envs, group, setup, ask))
    assert len(asked) > 100 and set(asked) == {0, 1}
    _same([played[i] for i in range(len(specs))], run_branches(agent, traj, specs, policies=policies, engine="inline",
                                                              workers=1))


def test_groups_that_would_take_an_env_back_are_refused(lander, monkeypatch):
    # tree_groups cuts consecutive runs by step; groups in another order would leave a walker's env past
    # its branch's step: the engine refuses them before it starts, and the walker itself would too,
    # instead of playing a branch from the wrong state.
    import xrl_core.engines.tree as tree
    from xrl_core.engines.walker import walk
    from xrl_core.engines.lean_env import make_branch_env

    agent, traj = lander
    real = tree.tree_groups
    monkeypatch.setattr(tree, "tree_groups", lambda items, *shape: real(items, *shape)[::-1])
    specs = [BranchSpec.hold(t, 0) for t in range(0, 60, 2)]  # five groups (within 12 steps each)
    with pytest.raises(RuntimeError, match="out of step order .*rerun with the inline engine"):
        run_branches(agent, traj, specs, engine="tree")
    # The walker's own check, in this process.
    groups = [[(i, sp, 0, None) for i, sp in g] for g in real(list(enumerate(specs)))[::-1]]
    setup = {"observations": traj.observations, "prefix": traj.actions.tolist(), "seed": traj.seed, "groups": groups}
    forked = []
    with pytest.raises(RuntimeError, match="past its next branch's step"):
        walk(setup, [make_branch_env("LunarLander-v3") for _ in range(len(groups[0]))], forked.append)
    assert len(forked) == 1
    # In step order it reaches every group's steps, and finds a replay that differs.
    groups.reverse()
    assert walk({**setup, "groups": groups}, [make_branch_env("LunarLander-v3") for _ in range(24)], forked.append) is None
    assert len(forked) == 1 + len(groups)
    bad = nudged(traj, 4, column=1)
    late = {**setup, "observations": bad.observations, "groups": [[(0, BranchSpec.hold(8, 0), 0, None)]]}
    assert walk(late, [make_branch_env("LunarLander-v3")], forked.append) == 4 and len(forked) == 1 + len(groups)



def test_the_tree_engine_refuses_an_episode_that_does_not_replay(lander):
    from xrl_core.foundations.errors import ReplayMismatchError

    agent, traj = lander
    bad = nudged(traj, 4, column=1)
    with pytest.raises(ReplayMismatchError, match="at step 4"):
        run_branches(agent, bad, [BranchSpec.hold(8, 0)], engine="tree")
    # A branch step inside a group, past the mismatch: found as the walker takes that branch's env on.
    with pytest.raises(ReplayMismatchError, match="at step 4"):
        run_branches(agent, bad, [BranchSpec.hold(2, 0), BranchSpec.hold(6, 0)], engine="tree")


def _walkers() -> list[int]:
    out = []
    for pid in os.listdir("/proc"):
        if pid.isdigit():
            try:
                with open(f"/proc/{pid}/cmdline", "rb") as f:
                    if b"-m\x00xrl_core.engines\x00" in f.read():
                        out.append(int(pid))
            except OSError:
                pass
    return out


def test_an_error_in_the_engine_leaves_no_process_behind(lander):
    agent, traj = lander

    def progress(done, total):
        raise KeyboardInterrupt  # the user stops the run at the first finished branch

    before = set(_walkers())
    with pytest.raises(KeyboardInterrupt):
        run_branches(agent, traj, _specs(agent, traj, every=2), engine="tree", progress=progress)
    deadline = time.time() + 10
    while set(_walkers()) - before and time.time() < deadline:
        time.sleep(0.1)
    assert not set(_walkers()) - before


def test_auto_takes_the_tree_engine_only_where_it_applies_and_pays(lander, tiny_run, monkeypatch):
    agent, traj = lander
    big = [BranchSpec.hold(t, k) for t in range(100, 400) for k in range(4)]  # a long episode's late steps
    assert sum(s.step for s in big) >= 6000
    assert choose_engine(agent, big) == "tree"
    assert choose_engine(agent, big, alone=False) == "tree"
    early = [BranchSpec.hold(t, k) for t in range(60) for k in range(4)] * 5
    assert sum(s.step for s in early) >= 6000
    assert choose_engine(agent, early) == "tree"  # alone: the numpy copy pays even where the replay is short
    assert choose_engine(agent, early, alone=False) == "inline"  # one of many jobs: little replay to save each
    small = [BranchSpec.hold(t, 1) for t in range(10, 30, 4)]
    assert sum(s.step for s in small) < 4000
    assert choose_engine(agent, small) == "inline"  # too little replay to pay for starting a walker
    assert choose_engine(agent, big[:4], alone=False) == "inline"
    assert choose_engine(agent, small, alone=False) == "inline"
    cont = load_agent(tiny_run("LunarLanderContinuous-v3").agent_path, "LunarLanderContinuous-v3")
    assert choose_engine(cont, big, "tree") == "tree"  # continuous actions: every action asked of torch
    # which pays where the replay is long, or, for a job alone, where the groups are wide: here a mean
    # step of 250 and 100 rows a group (25 steps x 4)
    assert choose_engine(cont, big) == "tree" and choose_engine(cont, big, alone=False) == "inline"
    sparse = [BranchSpec.hold(t, k) for t in range(100, 400, 16) for k in range(4)]  # 8 rows a group
    assert sum(s.step for s in sparse) >= 6000 and choose_engine(cont, sparse) == "inline"
    shallow = [BranchSpec.hold(t, k) for t in range(0, 180) for k in range(4)]  # mean step 89.5
    assert sum(s.step for s in shallow) >= 6000 and choose_engine(cont, shallow) == "inline"
    late = [BranchSpec.hold(t, k) for t in range(400, 900, 5) for k in range(2)]
    assert choose_engine(cont, late) == "tree"
    acro = load_agent(tiny_run("Acrobot-v1").agent_path, "Acrobot-v1")
    assert choose_engine(acro, big, "tree") == "inline"  # restored directly, nothing to save


def test_groups_cover_every_branch_once_in_step_order():
    items = list(enumerate([BranchSpec.hold(t, k) for t in (0, 0, 1, 5, 9, 30, 31) for k in range(3)]))
    groups = tree_groups(items, group=4, span=8)
    assert sorted(i for g in groups for i, _ in g) == list(range(len(items)))
    assert all(len(g) <= 4 and g[-1][1].step - g[0][1].step <= 8 for g in groups)
    assert [g[0][1].step for g in groups] == sorted(g[0][1].step for g in groups)
    # Consecutive runs by step, so the walker's env i only steps forward (row i of a group is never
    # before row i of the group before), whatever the steps and the shape.
    rng = np.random.default_rng(0)
    for _ in range(50):
        many = list(enumerate([BranchSpec.hold(int(t), 0) for t in rng.integers(0, 60, rng.integers(1, 80))]))
        cut = tree_groups(many, group=int(rng.integers(1, 30)), span=int(rng.integers(0, 20)))
        assert all(a[-1][1].step <= b[0][1].step for a, b in zip(cut, cut[1:]))
    assert tree_replay_steps([]) == 0
    # Known answer: groups of 2 are (2, 2), (3, 10), (11); the walker's env 0 goes to 2, 3 then 11, env 1
    # to 2 then 10: 21 steps in all.
    few = list(enumerate([BranchSpec.hold(t, 0) for t in (2, 2, 3, 10, 11)]))
    assert [[sp.step for _, sp in g] for g in tree_groups(few, group=2, span=100)] == [[2, 2], [3, 10], [11]]
    assert tree_replay_steps(few, (2, 100)) == 21


@pytest.mark.parametrize("engine", ["inline", "tree"])
def test_every_engine_refuses_a_step_outside_the_episode_before_any_work(lander, engine):
    from xrl_core.foundations.errors import StepOutOfRangeError

    agent, traj = lander
    for step in (-1, traj.length + 1):
        with pytest.raises(StepOutOfRangeError, match=f"step {step} is outside episode"):
            run_branches(agent, traj, [BranchSpec.hold(5, 0), BranchSpec(step, ())], engine=engine)


def test_a_q_network_with_relu_layers_plays_the_same_on_the_tree_engine(tmp_path):
    import stable_baselines3 as sb3

    sb3.DQN("MlpPolicy", "LunarLander-v3", device="cpu", learning_starts=0, buffer_size=100, seed=3).save(tmp_path / "q.zip")
    agent = load_agent(tmp_path / "q.zip", "LunarLander-v3")
    traj = run_episodes(agent, "LunarLander-v3", seeds=[11])[0]
    specs = _specs(agent, traj, every=max(1, traj.length // 10))
    assert choose_engine(agent, specs, "tree") == "tree"
    _same(run_branches(agent, traj, specs, engine="inline", workers=1), run_branches(agent, traj, specs, engine="tree"))


FAILING_ENV = '''
import gymnasium as gym
from gymnasium.envs.box2d.lunar_lander import LunarLander


class FailingLander(LunarLander):
    """Raises when its side engine (action 1) fires at step 12 after twelve steps of action 0: what
    the forced branch below does, and xrl's probe with random actions never does."""

    def reset(self, *, seed=None, options=None):
        self._taken = []
        out = super().reset(seed=seed, options=options)  # LunarLander's reset takes a step of its own
        self._taken = []
        return out

    def step(self, action):
        if int(action) == 1 and self._taken == [0] * 12:
            raise RuntimeError("the lander's side engine exploded")
        self._taken.append(int(action))
        return super().step(action)


gym.register("{name}/FailingLander-v0", entry_point=FailingLander, max_episode_steps=200)
'''


class _MainEngineOnly:
    def __init__(self, spec):
        self.spec = spec

    def act(self, obs, deterministic=True, rng=None, noise=None):
        return np.zeros(len(obs), np.int64)


def test_an_env_that_raises_in_a_forked_copy_is_reported(lander, tmp_path, monkeypatch):
    from xrl_core.envs.spec import ENV_MODULES_VAR, get_env_spec, load_env_modules

    name = f"failing_envs_{os.getpid()}"
    (tmp_path / f"{name}.py").write_text(FAILING_ENV.replace("{name}", name))
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(tmp_path), root, os.environ.get("PYTHONPATH", "")]))
    monkeypatch.setenv(ENV_MODULES_VAR, "")
    load_env_modules([name])
    env_id = f"{name}/FailingLander-v0"
    assert get_env_spec(env_id).state_route == "replay"
    traj = run_episodes(_MainEngineOnly(get_env_spec(env_id)), env_id, seeds=[4])[0]
    agent = load_agent(lander[0].path, env_id)
    specs = [BranchSpec.hold(12, 1), BranchSpec.hold(13, 2)]
    assert choose_engine(agent, specs, "tree") == "tree"
    with pytest.raises(RuntimeError, match="side engine exploded"):
        run_branches(agent, traj, specs, engine="tree")


@pytest.fixture(scope="module")
def cont_lander(tiny_run):
    run = tiny_run("LunarLanderContinuous-v3")
    agent = load_agent(run.agent_path, "LunarLanderContinuous-v3")
    return agent, run_episodes(agent, "LunarLanderContinuous-v3", seeds=[77])[0]


@pytest.mark.parametrize("stochastic", [False, True])
def test_continuous_branches_asked_of_torch_every_tick_are_the_inline_engines(cont_lander, stochastic):
    """No float action can be certified: the copies ask for every row's action, with the rows' own
    normals when sampled, and the branches are the inline engine's bit for bit (float32 actions too)."""
    agent, traj = cont_lander
    assert agent.spec.is_continuous
    specs = [BranchSpec.hold(t, k, hold) for t in range(0, traj.length, 4) for k in (0, 4, 8) for hold in (1, 3)
             if t + hold <= traj.length]
    specs.append(BranchSpec(2, ((2, 1), (4, 7), (5, 7))))  # a fidelity-style window with a gap
    assert choose_engine(agent, specs, "tree") == "tree"
    inline = run_branches(agent, traj, specs, stochastic=stochastic, seed=5, engine="inline", workers=1)
    tree = run_branches(agent, traj, specs, stochastic=stochastic, seed=5, engine="tree")
    assert inline[0].actions.dtype == np.float32
    _same(inline, tree)


@pytest.mark.parametrize("stochastic", [False, True])
def test_a_raw_continuous_action_is_forced_as_recorded_on_every_engine(cont_lander, stochastic):
    """A null branch holds the recorded float action (not its grid point): inline and tree play
    it bit for bit alike, and forcing a_t once is the recorded a_t followed by the branch from t + 1."""
    agent, traj = cont_lander
    specs = [BranchSpec.hold_raw(t, traj.actions[t], hold, s) for t in range(0, traj.length, 5) for hold in (1, 3)
             for s in range(1 + stochastic) if t + hold <= traj.length]
    specs.append(BranchSpec.hold(3, 4, 2))  # an index beside the raw rows of a group
    assert specs[0].first_forced == 2 ** 31 and specs[-1].first_forced == 4
    inline = run_branches(agent, traj, specs, stochastic=stochastic, seed=6, engine="inline", workers=1)
    assert choose_engine(agent, specs, "tree") == "tree"
    _same(inline, run_branches(agent, traj, specs, stochastic=stochastic, seed=6, engine="tree"))
    for b in inline[:-1]:
        hold = len(b.spec.forced)
        n = min(hold, b.length)
        assert np.array_equal(b.actions[:n], np.repeat(traj.actions[b.spec.step][None], n, axis=0))
        assert b.actions[0].tobytes() == np.asarray(traj.actions[b.spec.step], np.float32).tobytes()
    if not stochastic:  # the mode after the recorded a_t: the branch from t + 1 with nothing forced
        ones = [(b, sp) for b, sp in zip(inline, specs) if len(sp.forced) == 1 and sp.step + 1 < traj.length][:4]
        later = run_branches(agent, traj, [BranchSpec(sp.step + 1) for _, sp in ones], engine="inline", workers=1)
        for (b, sp), c in zip(ones, later):
            assert b.rewards[0] == traj.rewards[sp.step]
            assert np.array_equal(b.actions[1:], c.actions) and np.array_equal(b.rewards[1:], c.rewards)


def test_tree_jobs_in_worker_processes_leave_no_walker_behind(lander):
    """A worker leaves with os._exit: a walker it started must not outlive it (orphaned)."""
    from xrl_core.engines.jobs import BranchJob, run_branch_jobs

    agent, traj = lander
    specs = _specs(agent, traj, every=6)
    before = set(_walkers())
    jobs = [BranchJob(traj, specs, engine="tree"), BranchJob(traj, specs[::-1], engine="tree")]
    first, second = run_branch_jobs(agent, jobs, workers=2)
    assert not set(_walkers()) - before  # at once: nothing is still starting up either
    _same(first, run_branches(agent, traj, specs, engine="inline", workers=1))
    assert len(second) == len(specs)


def test_a_command_line_run_on_the_tree_engine_leaves_no_walker_behind(lander, monkeypatch, capsys):
    from xrl_core.cli.main import main

    monkeypatch.setenv("XRL_NO_CACHE", "1")
    before = set(_walkers())
    assert main(["explain", "--env", "LunarLander-v3", "--trajectory", "1610", "--branch-steps", ",".join(map(str, range(0, 131, 2))),
                 "--engine", "tree", "--no-branch-importance", "--json"]) == 0
    assert not set(_walkers()) - before and "RuntimeWarning" not in capsys.readouterr().err


@pytest.mark.parametrize("stochastic", [False, True])
def test_branches_with_a_stop_step_are_the_same_on_every_engine_and_a_prefix_of_the_full_branch(lander, stochastic,
                                                                                              monkeypatch):
    """A horizon (``BranchSpec.stop``, the rollout Q-estimator's) on the inline and tree engines:
    bit for bit the same, each branch the first ``stop - step`` steps of the one played to the end
    (same noise), ending neither terminated nor truncated unless the episode ended first."""
    agent, traj = lander
    full = [BranchSpec.hold(t, k, hold, s) for t in range(0, traj.length, 5) for k in (0, 2) for hold in (1, 2)
            for s in range(1 + stochastic) if t + hold <= traj.length]
    cut = [dataclasses.replace(sp, stop=sp.step + h) for sp, h in zip(full, [2, 7, 30, 400] * len(full))]
    inline = run_branches(agent, traj, cut, stochastic=stochastic, seed=4, engine="inline", workers=1)
    assert choose_engine(agent, cut, "tree") == "tree"
    _same(inline, run_branches(agent, traj, cut, stochastic=stochastic, seed=4, engine="tree"))
    whole = run_branches(agent, traj, full, stochastic=stochastic, seed=4, engine="inline", workers=1)
    assert any(b.stopped for b in inline) and any(not b.stopped for b in inline)
    for b, w in zip(inline, whole):
        n = b.length
        assert n == min(b.spec.stop - b.spec.step, w.length)
        assert b.stopped == (n < w.length) and (b.terminated, b.truncated) == ((w.terminated, w.truncated) if n == w.length else (False, False))
        assert np.array_equal(b.actions, w.actions[:n]) and np.array_equal(b.rewards, w.rewards[:n])
        assert np.array_equal(b.observations, w.observations[:n])


def test_a_stop_step_must_follow_the_branch_step_and_its_forced_steps():
    with pytest.raises(ValueError, match="stop"):
        BranchSpec.hold(5, 0, hold=3, stop=7)
    with pytest.raises(ValueError, match="stop"):
        BranchSpec(5, (), stop=5)
    assert BranchSpec.hold(5, 0, hold=3, stop=8).stop_at == 8 and BranchSpec(5).stop_at == float("inf")
