"""The counterfactual engine: exactness, determinism, time limits, alternatives, summaries."""

import numpy as np
import pytest

from xrl_core.agents import load_agent
from xrl_core.collect import run_episodes
from xrl_core.counterfactuals import (
    Branch,
    CounterfactualConfig,
    alternative_indices,
    cached_counterfactuals,
    contrastive_summary,
    generate_counterfactuals,
    parse_branch_steps,
    resolve_branch_steps,
    verdict,
)
from xrl_core.envs import get_env_spec
from xrl_core.errors import InvalidParameterError, StepOutOfRangeError


@pytest.fixture(scope="module")
def lander(tiny_run):
    run = tiny_run("LunarLander-v3")
    agent = load_agent(run.agent_path, "LunarLander-v3")
    traj = run_episodes(agent, "LunarLander-v3", seeds=[123])[0]
    return agent, traj


@pytest.fixture(scope="module")
def acrobot(tiny_run):
    run = tiny_run("Acrobot-v1")
    agent = load_agent(run.agent_path, "Acrobot-v1")
    traj = run_episodes(agent, "Acrobot-v1", seeds=[5])[0]
    return agent, traj


def test_forcing_the_action_taken_reproduces_the_original(lander):
    agent, traj = lander
    t = traj.length // 3
    res = generate_counterfactuals(agent, traj, CounterfactualConfig(branch_steps=(t,), alternatives=(int(traj.actions[t]),)), workers=1)
    (b,) = res.branches
    assert np.array_equal(b.actions, traj.actions)
    assert np.array_equal(b.rewards, traj.rewards)
    assert (b.terminated, b.truncated) == (traj.terminated, traj.truncated)
    assert res.summary["equal"] == 1


def test_branches_are_deterministic_and_independent_of_workers(lander):
    agent, traj = lander
    cfg = CounterfactualConfig(branch_steps=tuple(range(0, traj.length, max(1, traj.length // 6))))
    one = generate_counterfactuals(agent, traj, cfg, workers=1)
    two = generate_counterfactuals(agent, traj, cfg, workers=2)
    again = generate_counterfactuals(agent, traj, cfg, workers=2)
    for a, b, c in zip(one.branches, two.branches, again.branches):
        assert np.array_equal(a.actions, b.actions) and np.array_equal(b.actions, c.actions)
        assert a.episode_return == b.episode_return == c.episode_return
    assert len(one.branches) == 3 * len(one.branch_steps)


def test_stochastic_branches_repeat_with_their_seed(lander):
    agent, traj = lander
    cfg = CounterfactualConfig(branch_steps=(1, 2), stochastic=True, samples=2, seed=4)
    a = generate_counterfactuals(agent, traj, cfg, workers=1)
    b = generate_counterfactuals(agent, traj, cfg, workers=2)
    assert len(a.branches) == 2 * 3 * 2
    assert [x.episode_return for x in a.branches] == [x.episode_return for x in b.branches]


def test_branch_starts_from_the_exact_state_and_respects_the_time_limit(acrobot):
    agent, traj = acrobot
    res = generate_counterfactuals(agent, traj, CounterfactualConfig(branch_steps=(0, traj.length - 1)), workers=1)
    spec = get_env_spec("Acrobot-v1")
    for b in res.branches:
        assert np.array_equal(b.actions[: b.step], traj.actions[: b.step])
        assert b.actions[b.step] == b.action_index != traj.actions[b.step]
        # The whole episode, prefix included, never exceeds the env's own limit.
        assert b.length <= spec.max_episode_steps
        assert b.truncated == (b.length == spec.max_episode_steps and not b.terminated)
        assert b.episode_return == pytest.approx(float(np.sum(b.rewards)))


def test_hold_repeats_the_forced_action(acrobot):
    agent, traj = acrobot
    res = generate_counterfactuals(agent, traj, CounterfactualConfig(branch_steps=(2,), hold=5), workers=1)
    for b in res.branches:
        n = min(5, b.length - 2)
        assert np.all(b.actions[2 : 2 + n] == b.action_index)


def test_continuous_grid_excludes_the_nearest_cell():
    spec = get_env_spec("LunarLanderContinuous-v3")
    alts = alternative_indices(spec, np.array([0.8, -0.9], np.float32))
    nearest = spec.grid_index(np.array([1.0, -1.0]))
    assert len(alts) == 8 and nearest not in alts
    assert alternative_indices(get_env_spec("LunarLander-v3"), 2) == [0, 1, 3]


def test_summary_counts_on_a_hand_built_case():
    spec = get_env_spec("Acrobot-v1")

    def branch(ret, length):
        rewards = np.full(length, ret / length)
        return Branch(step=0, action_index=0, action_name="x", action=0, sample=0, actions=np.zeros(length, int),
                      rewards=rewards, terminated=True, truncated=False, outcome="goal reached", success=True)

    original = {"return": -80.0, "length": 81}
    branches = [branch(-100, 101), branch(-80, 81), branch(-60, 61), branch(-120, 121), branch(-80.0000001, 81)]
    s = contrastive_summary(original, branches, spec)
    assert (s["worse"], s["equal"], s["better"], s["total"]) == (2, 2, 1, 5)
    assert s["by_length"] == {"worse": 2, "equal": 2, "better": 1}
    text = verdict(original, branches, s, spec)
    assert "Of 5 alternative paths" in text and "2 (40%) ended worse" in text
    # 2 of 5 worse, 1 better: not "better than most alternatives" (only 40% ended worse).
    assert "better than most" not in text and "not clearly better here" in text
    mostly_worse = [branches[0], branches[3], branches[2], branches[0], branches[3]]  # 4 worse, 1 better
    text = verdict(original, mostly_worse, contrastive_summary(original, mostly_worse, spec), spec)
    assert "better than most alternatives" in text
    all_worse = contrastive_summary(original, branches[:1] + branches[3:4], spec)
    text_worse = verdict(original, branches[:1], all_worse, spec)
    # Only what was tried: "the best available" claimed more than the tests showed.
    assert "held up against every alternative tested" in text_worse and "best available" not in text_worse
    # Every alternative tied (MountainCar's time limit from every branch): no claim that the agent chose well.
    ties = [branches[1], branches[4]]
    text_ties = verdict(original, ties, contrastive_summary(original, ties, spec), spec)
    assert "held up" not in text_ties and "every deviation we tried ended about the same" in text_ties
    assert "played by" not in verdict(original, branches, s, spec)  # nobody named: nothing said
    assert verdict(original, branches, s, spec, "Branches are played by X.").endswith(" Branches are played by X.")


def test_policy_record_warns_when_the_loaded_agent_branches_a_training_episode(lander):
    import dataclasses

    from xrl_core.counterfactuals import policy_record

    _, traj = lander
    assert "improved since" not in policy_record(None, traj, [0])["description"]
    during_training = dataclasses.replace(traj, collected_at_timestep=5000)
    record = policy_record(None, during_training, [0])
    assert record["kind"] == "agent" and "training step 5,000" in record["description"]


def test_branch_step_parsing_and_bad_input(lander):
    agent, traj = lander
    assert parse_branch_steps("all") == "all"
    assert parse_branch_steps("top:3") == "top:3"
    assert parse_branch_steps("1,5,2") == (1, 5, 2)
    with pytest.raises(InvalidParameterError):
        parse_branch_steps("top:x")
    imp = np.zeros(traj.length)
    imp[[4, 9, 2]] = [3, 2, 1]
    assert resolve_branch_steps(traj, "top:2", imp) == [4, 9]
    with pytest.raises(StepOutOfRangeError, match="outside episode"):
        generate_counterfactuals(agent, traj, CounterfactualConfig(branch_steps=(traj.length,)))
    with pytest.raises(InvalidParameterError, match="not in LunarLander-v3's action set"):
        generate_counterfactuals(agent, traj, CounterfactualConfig(branch_steps=(0,), alternatives=(7,)))
    with pytest.raises(InvalidParameterError, match="stochastic"):
        generate_counterfactuals(agent, traj, CounterfactualConfig(samples=3))


def test_importance_of_each_branch_is_scored(lander):
    agent, traj = lander
    res = generate_counterfactuals(agent, traj, CounterfactualConfig(branch_steps=(3,)), workers=1,
                                   importance_fn=lambda t: float(t.length))
    assert res.original["importance"] == traj.length
    assert [b.importance for b in res.branches] == [float(b.length) for b in res.branches]


def test_cache_serves_identical_results_and_changes_with_input(lander, monkeypatch):
    agent, traj = lander
    cfg = CounterfactualConfig(branch_steps=(1,))
    a = cached_counterfactuals(agent, traj, cfg, workers=1)
    calls = []
    import xrl_core.counterfactuals as cf

    real = cf.generate_counterfactuals
    monkeypatch.setattr(cf, "generate_counterfactuals", lambda *x, **k: calls.append(1) or real(*x, **k))
    b = cached_counterfactuals(agent, traj, cfg, workers=1)
    assert not calls and [x.episode_return for x in a.branches] == [x.episode_return for x in b.branches]
    assert np.array_equal(a.branches[0].actions, b.branches[0].actions)
    cached_counterfactuals(agent, traj, CounterfactualConfig(branch_steps=(2,)), workers=1)
    assert calls == [1]


@pytest.mark.parametrize("env_id", ["LunarLander-v3", "LunarLanderContinuous-v3"])
@pytest.mark.parametrize("stochastic", [False, True])
def test_the_fork_server_engine_gives_the_inline_engines_branches_bit_for_bit(tiny_run, env_id, stochastic):
    from xrl_core.rollouts import BranchSpec, run_branches

    agent = load_agent(tiny_run(env_id).agent_path, env_id)
    traj = run_episodes(agent, env_id, seeds=[77])[0]
    steps = sorted({0, 1, traj.length // 2, traj.length - 1})
    specs = [BranchSpec.hold(t, k, 2) for t in steps for k in alternative_indices(agent.spec, traj.actions[t])[:3]]
    inline = run_branches(agent, traj, specs, stochastic=stochastic, seed=5, engine="inline", workers=1)
    served = run_branches(agent, traj, specs, stochastic=stochastic, seed=5, engine="server")
    for a, b in zip(inline, served):
        assert a.spec == b.spec and a.terminated == b.terminated and a.truncated == b.truncated
        assert np.array_equal(a.actions, b.actions) and np.array_equal(a.rewards, b.rewards)
        assert np.array_equal(a.observations, b.observations)


def test_the_fork_server_refuses_an_episode_that_does_not_replay(lander):
    from _evil import nudged
    from xrl_core.errors import ReplayMismatchError
    from xrl_core.rollouts import BranchSpec, run_branches

    agent, traj = lander
    bad = nudged(traj, 3)
    with pytest.raises(ReplayMismatchError, match="step 3"):
        run_branches(agent, bad, [BranchSpec.hold(5, 0)], engine="server")


def test_near_ties_are_ties_by_a_relative_tolerance():
    from xrl_core.counterfactuals import CounterfactualConfig, equal_tolerance

    spec = get_env_spec("LunarLander-v3")
    cfg = CounterfactualConfig().to_dict()
    assert equal_tolerance(cfg, 295.0) == pytest.approx(2.95)
    assert equal_tolerance(cfg, 0.0) == 1e-6  # the absolute floor
    assert equal_tolerance({**cfg, "equal_rtol": 0.0}, 295.0) == 1e-6

    def branch(ret):
        return Branch(step=0, action_index=0, action_name="x", action=0, sample=0, actions=np.zeros(2, int),
                      rewards=np.array([ret, 0.0]), terminated=True, truncated=False, outcome="landed", success=True)

    original = {"return": 295.0, "length": 2}
    branches = [branch(296.0), branch(280.0), branch(310.0)]
    near = contrastive_summary(original, branches, spec, equal_tolerance(cfg, 295.0))
    assert (near["worse"], near["equal"], near["better"]) == (1, 1, 1)
    exact = contrastive_summary(original, branches, spec, equal_tolerance({**cfg, "equal_rtol": 0.0}, 295.0))
    assert (exact["worse"], exact["equal"], exact["better"]) == (1, 0, 2)
    with pytest.raises(InvalidParameterError):
        CounterfactualConfig(equal_rtol=1.0).validate()


def test_grid_points_that_fire_the_same_engines_are_flagged():
    """On the continuous lander a main throttle of -1 or 0 both leave the engine off: such alternatives
    are named as acting alike, and one that does what the agent did is said to."""
    from xrl_core.counterfactuals import CounterfactualResult
    from xrl_core.sentences import what_if_sentences
    from xrl_core.ui_records import branch_notes

    spec = get_env_spec("LunarLanderContinuous-v3")
    assert spec.same_effect([-1.0, -1.0], [0.0, -1.0]) and spec.same_effect([-0.3, 0.2], [0.0, 0.0])
    assert not spec.same_effect([1.0, -1.0], [0.0, -1.0]) and not spec.same_effect([0.0, -1.0], [0.0, -0.7])
    assert not get_env_spec("LunarLander-v3").same_effect(1, 2)

    def branch(k, same=False):
        return Branch(step=3, action_index=k, action_name=spec.action_names[k], action=spec.env_action(k).tolist(),
                      sample=0, actions=np.zeros((4, 2)), rewards=np.zeros(4), terminated=True, truncated=False,
                      outcome="landed", success=False, same_as_taken=same)

    left_off, left_zero, main_left = (spec.grid_index(a) for a in ([-1, -1], [0, -1], [1, -1]))
    result = CounterfactualResult("LunarLanderContinuous-v3", 0, 0, {"return": 0.0, "length": 4}, [
        branch(left_off, same=True), branch(left_zero), branch(main_left)], {}, "", {}, [3])
    notes = branch_notes(result)
    b0, b1, b2 = result.branches
    assert notes[id(b0)].startswith("does what the agent's own action did; acts like")
    assert spec.action_names[left_off] in notes[id(b1)] and id(b2) not in notes
    assert "fires the same engines as its own choice" in what_if_sentences(result, spec, 3)[0]


def test_step_statistics_by_hand():
    """Per branch step: worse/equal/better by return (with the near-tie tolerance of the result's config),
    the spread, and regret = the original's return minus the alternatives' mean."""
    from xrl_core.counterfactuals import CounterfactualResult, step_statistics

    def branch(step, ret):
        return Branch(step=step, action_index=1, action_name="x", action=1, sample=0, actions=np.zeros(4, int),
                      rewards=np.array([ret, 0.0, 0.0, 0.0]), terminated=True, truncated=False, outcome="landed",
                      success=ret >= 200)

    branches = [branch(2, 150.0), branch(2, 201.0), branch(2, 250.0), branch(5, 100.0)]
    result = CounterfactualResult(env_id="LunarLander-v3", episode_id=0, seed=0, original={"return": 200.0},
                                  branches=branches, summary={}, verdict="", config=CounterfactualConfig().to_dict(),
                                  branch_steps=[2, 5, 7])
    rows = step_statistics(result)
    assert [r["step"] for r in rows] == [2, 5]  # step 7 has no branch
    # tolerance max(1e-6, 1% of 200) = 2: 201 is equal
    assert {k: rows[0][k] for k in ("worse", "equal", "better")} == {"worse": 1, "equal": 1, "better": 1}
    assert (rows[0]["min_return"], rows[0]["max_return"]) == (150.0, 250.0)
    assert rows[0]["mean_return"] == pytest.approx(601 / 3) and rows[0]["regret"] == pytest.approx(200 - 601 / 3)
    assert (rows[1]["worse"], rows[1]["regret"]) == (1, 100.0)


def test_a_cached_result_speaks_with_this_versions_words(lander, monkeypatch):
    """The cache vouches for the branches; the verdict is made again from them, so a sentence stored
    by an earlier wording (here a doctored one) is not served."""
    import xrl_core.counterfactuals as cf
    from xrl_core import cache

    agent, traj = lander
    cfg = CounterfactualConfig(branch_steps=(1,))
    fresh = cached_counterfactuals(agent, traj, cfg, workers=1)
    real = cache.cached_json

    served = []

    def doctored(*args, **kwargs):
        served.append(1)
        d = real(*args, **kwargs)
        return {**d, "verdict": "the agent's path was the best available here.", "summary": {"total": 0}}

    monkeypatch.setattr(cache, "cached_json", doctored)
    again = cf.cached_counterfactuals(agent, traj, cfg, workers=1)
    assert served and again.verdict == fresh.verdict and again.summary == fresh.summary
