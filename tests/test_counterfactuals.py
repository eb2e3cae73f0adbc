"""The counterfactual engine: exactness, determinism, time limits, alternatives, summaries."""

import numpy as np
import pytest

from xrl_core.agents.agent import load_agent
from xrl_core.training.collect import run_episodes
from xrl_core.counterfactuals.records import (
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
from xrl_core.envs.spec import get_env_spec
from xrl_core.foundations.errors import InvalidParameterError, StepOutOfRangeError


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


def _branch(step, k, ret, length, sample=0, name=None, outcome="goal reached", same=False):
    rewards = np.full(length, ret / length)
    return Branch(step=step, action_index=k, action_name=name or f"a{k}", action=k, sample=sample,
                  actions=np.zeros(length, int), rewards=rewards, terminated=True, truncated=False, outcome=outcome,
                  success=True, same_as_taken=same)


def _judged(env_id, original, branches, nulls, steps, **config):
    """A hand-built result, judged by this version's rules (comparisons, summary, verdict)."""
    from xrl_core.counterfactuals.records import CounterfactualResult, judge

    cfg = {**CounterfactualConfig().to_dict(), **config}
    result = CounterfactualResult(env_id, 0, 0, original, branches, {}, "", cfg, steps, nulls=nulls)
    return judge(result, get_env_spec(env_id))


def test_summary_counts_on_a_hand_built_case():
    """One rollout each: every alternative against the null branch (here -80 in 81 steps), not the record
    (-70 in 71 steps, against which the counts would be 4 worse, 0 equal, 1 better), near-ties within 1 %."""
    original = {"return": -70.0, "length": 71}
    rets = [(-100, 101), (-80, 81), (-60, 61), (-120, 121), (-80.0000001, 81)]
    branches = [_branch(0, k, r, n) for k, (r, n) in enumerate(rets)]
    result = _judged("Acrobot-v1", original, branches, [_branch(0, 9, -80.0, 81)], [0])
    s = result.summary
    assert (s["worse"], s["equal"], s["better"], s["total"]) == (2, 2, 1, 5)
    assert s["rule"] == "near-tie" and s["against"] == "null" and s["samples"] == 1
    assert s["by_length"] == {"worse": 2, "equal": 2, "better": 1}
    text = result.verdict
    assert "Of 5 alternative actions" in text and "2 (40%) ended worse than the agent's own action" in text
    assert "one rollout each, so each verdict rests on one rollout" in text
    assert "scored -80.0" in text and "the recorded episode scored -70.0" in text
    # The best gain, with its own numbers: -60 against -80.
    assert "forcing 'a2' at step 0 instead, ended 20.0 points higher (-60.0 against -80.0)" in text
    # 2 of 5 worse, 1 better: not "better than most alternatives" (only 40% ended worse).
    assert "better than most" not in text and "not clearly better here" in text
    mostly_worse = [_branch(0, k, r, n) for k, (r, n) in enumerate([(-100, 101), (-120, 121), (-60, 61), (-90, 91), (-95, 96)])]
    assert "better than most alternatives" in _judged("Acrobot-v1", original, mostly_worse, [_branch(0, 9, -80.0, 81)], [0]).verdict
    all_worse = _judged("Acrobot-v1", original, [branches[0], branches[3]], [_branch(0, 9, -80.0, 81)], [0]).verdict
    # Only what was tried: "the best available" would claim more than the tests showed; the largest loss named.
    assert "held up against every alternative tested" in all_worse and "best available" not in all_worse
    assert "the largest loss: forcing 'a3' at step 0 instead ended 40.0 points lower (-120.0 against -80.0)" in all_worse
    # Every alternative tied: no claim that the agent chose well.
    ties = _judged("Acrobot-v1", original, [branches[1], branches[4]], [_branch(0, 9, -80.0, 81)], [0]).verdict
    assert "held up" not in ties and "every alternative ended about the same as the agent's own action" in ties
    assert "played by" not in text  # nobody named: nothing said
    named = _judged("Acrobot-v1", original, branches, [_branch(0, 9, -80.0, 81)], [0])
    named.played_by = {"description": "Branches are played by X."}
    from xrl_core.counterfactuals.records import verdict

    assert verdict(named, get_env_spec("Acrobot-v1")).endswith(" Branches are played by X.")


def test_the_interval_rule_on_known_answers():
    """Welch's 95 % interval of the mean difference (scipy's, for two independent samples): worse or better
    only where it excludes 0, else no clear difference; one rollout each falls back to the near-tie rule."""
    from scipy import stats

    from xrl_core.counterfactuals.records import judge_difference, mean_interval, welch_interval

    rng = np.random.default_rng(0)
    null = 200 + rng.normal(0, 10, 8)
    clear_worse, clear_better, overlap = null - 40 + rng.normal(0, 10, 8), null + 30 + rng.normal(0, 5, 8), \
        200 + rng.normal(0, 10, 8)
    for alt in (clear_worse, clear_better, overlap, null[:5]):
        d, lo, hi = welch_interval(alt, null)
        ci = stats.ttest_ind(alt, null, equal_var=False).confidence_interval(0.95)
        assert d == pytest.approx(alt.mean() - null.mean()) and (lo, hi) == (pytest.approx(ci.low), pytest.approx(ci.high))
    assert judge_difference(clear_worse, null, 2.0)["compared"] == "worse"
    assert judge_difference(clear_better, null, 2.0)["compared"] == "better"
    j = judge_difference(overlap, null, 2.0)
    assert j["compared"] == "equal" and j["rule"] == "interval" and j["low"] < 0 < j["high"]
    # Hand-made: 1,2,3 against 11,12,13 is clearly worse; 1,5,9 against 2,6,10 overlaps.
    assert judge_difference([1, 2, 3], [11, 12, 13], 0.0)["compared"] == "worse"
    assert judge_difference([1, 5, 9], [2, 6, 10], 0.0)["compared"] == "equal"
    # Shorter is better (lengths): fewer steps than the null's is better.
    assert judge_difference([60, 61, 62], [80, 81, 82], 0.5, higher_is_better=False)["compared"] == "better"
    # No spread on either side: the difference itself, clear beyond the floor only.
    assert judge_difference([5.0, 5.0], [5.0, 5.0], 0.0, floor=1e-6)["compared"] == "equal"
    assert judge_difference([6.0, 6.0], [5.0, 5.0], 0.0, floor=1e-6)["compared"] == "better"
    # One rollout each: the near-tie rule, no interval.
    one = judge_difference([296.0], [295.0], 2.95)
    assert (one["compared"], one["rule"], one["low"]) == ("equal", "near-tie", None)
    assert judge_difference([280.0], [295.0], 2.95)["compared"] == "worse"
    m, lo, hi = mean_interval([1.0, 2.0, 3.0])
    assert m == 2.0 and (lo, hi) == (pytest.approx(2 - stats.t.ppf(0.975, 2) / 3 ** 0.5), pytest.approx(2 + stats.t.ppf(0.975, 2) / 3 ** 0.5))
    assert mean_interval([4.0])[1:] == (None, None)


def test_a_sampled_verdict_agrees_with_its_own_numbers():
    """8 continuations each: counts by the interval rule, and every number the sentence states is one of
    its comparisons' (the gain's and the loss's mean difference and interval, the null's mean and interval)."""
    from xrl_core.explain.sentences import headline_counts, what_if_sentences

    rng = np.random.default_rng(1)
    null_r = 250 + rng.normal(0, 8, 8)
    alts = {0: null_r - 40 + rng.normal(0, 8, 8), 1: 250 + rng.normal(0, 8, 8), 2: null_r + 25 + rng.normal(0, 4, 8)}
    branches = [_branch(4, k, r, 300, sample=i, outcome="landed") for k, rs in alts.items() for i, r in enumerate(rs)]
    nulls = [_branch(4, 3, r, 300, sample=i, outcome="landed") for i, r in enumerate(null_r)]
    result = _judged("LunarLander-v3", {"return": 280.0, "length": 300}, branches, nulls, [4], stochastic=True, samples=8)
    s, by = result.summary, {c["action_index"]: c for c in result.comparisons}
    assert (s["worse"], s["equal"], s["better"], s["total"], s["branches"]) == (1, 1, 1, 3, 24)
    assert s["rule"] == "interval" and [by[k]["compared"] for k in (0, 1, 2)] == ["worse", "equal", "better"]
    text = result.verdict
    assert "1 (33%) ended worse than the agent's own action played on the same way" in text
    assert "1 better and 1 showed no clear difference" in text
    gain, loss = by[2], by[0]
    assert (f"forcing 'a2' at step 4 instead, ended {gain['return_change']:.1f} points higher on average over 8"
            f" continuations (95% interval {gain['low']:.1f} to {gain['high']:.1f} higher)") in text
    assert loss["return_change"] < 0 and gain["low"] > 0 and loss["high"] < 0
    m, lo, hi = float(np.mean(null_r)), None, None
    from xrl_core.counterfactuals.records import mean_interval

    m, lo, hi = mean_interval(null_r)
    assert f"scored {m:.1f} on average over 8 continuations (95% interval {lo:.1f} to {hi:.1f})" in text
    assert "the recorded episode scored 280.0" in text
    assert headline_counts(s) == ("1 of 3 other choices would have ended worse than its own choice played on, 1 better"
                                  " and 1 showed no clear difference (8 continuations each)")
    words = what_if_sentences(result, get_env_spec("LunarLander-v3"), 4)
    assert words[0].startswith("Its own choice, **a3**, played on 8 times") and f"**{m:.0f}** on average" in words[0]
    assert f"{-loss['return_change']:.0f} points fewer on average" in words[1]
    assert f"{-loss['high']:.0f} to {-loss['low']:.0f} fewer" in words[1]
    assert "no clear difference from its own choice played on" in words[2]
    assert "landed in 8 of 8" in words[3]


def test_policy_record_warns_when_the_loaded_agent_branches_a_training_episode(lander):
    import dataclasses

    from xrl_core.counterfactuals.records import policy_record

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
    import xrl_core.counterfactuals.records as cf

    real = cf.generate_counterfactuals
    monkeypatch.setattr(cf, "generate_counterfactuals", lambda *x, **k: calls.append(1) or real(*x, **k))
    b = cached_counterfactuals(agent, traj, cfg, workers=1)
    assert not calls and [x.episode_return for x in a.branches] == [x.episode_return for x in b.branches]
    assert np.array_equal(a.branches[0].actions, b.branches[0].actions)
    cached_counterfactuals(agent, traj, CounterfactualConfig(branch_steps=(2,)), workers=1)
    assert calls == [1]


@pytest.mark.parametrize("env_id", ["LunarLander-v3", "LunarLanderContinuous-v3"])
@pytest.mark.parametrize("stochastic", [False, True])
def test_the_tree_engine_gives_the_inline_engines_branches_bit_for_bit(tiny_run, env_id, stochastic):
    from xrl_core.engines.spec import BranchSpec
    from xrl_core.engines.jobs import run_branches

    agent = load_agent(tiny_run(env_id).agent_path, env_id)
    traj = run_episodes(agent, env_id, seeds=[77])[0]
    steps = sorted({0, 1, traj.length // 2, traj.length - 1})
    specs = [BranchSpec.hold(t, k, 2) for t in steps for k in alternative_indices(agent.spec, traj.actions[t])[:3]]
    inline = run_branches(agent, traj, specs, stochastic=stochastic, seed=5, engine="inline", workers=1)
    served = run_branches(agent, traj, specs, stochastic=stochastic, seed=5, engine="tree")
    for a, b in zip(inline, served):
        assert a.spec == b.spec and a.terminated == b.terminated and a.truncated == b.truncated
        assert np.array_equal(a.actions, b.actions) and np.array_equal(a.rewards, b.rewards)
        assert np.array_equal(a.observations, b.observations)


def test_the_tree_engine_refuses_an_episode_that_does_not_replay(lander):
    from _evil import nudged
    from xrl_core.foundations.errors import ReplayMismatchError
    from xrl_core.engines.spec import BranchSpec
    from xrl_core.engines.jobs import run_branches

    agent, traj = lander
    bad = nudged(traj, 3)
    with pytest.raises(ReplayMismatchError, match="step 3"):
        run_branches(agent, bad, [BranchSpec.hold(5, 0)], engine="tree")


def test_near_ties_are_ties_by_a_relative_tolerance():
    from xrl_core.counterfactuals.records import CounterfactualConfig, equal_tolerance

    cfg = CounterfactualConfig().to_dict()
    assert equal_tolerance(cfg, 295.0) == pytest.approx(2.95)
    assert equal_tolerance(cfg, 0.0) == 1e-6  # the absolute floor
    assert equal_tolerance({**cfg, "equal_rtol": 0.0}, 295.0) == 1e-6
    # Relative to the null branch's return (295), not the record's (400).
    branches = [_branch(0, k, r, 2, outcome="landed") for k, r in enumerate([296.0, 280.0, 310.0])]
    nulls = [_branch(0, 3, 295.0, 2, outcome="landed")]
    near = _judged("LunarLander-v3", {"return": 400.0, "length": 2}, branches, nulls, [0]).summary
    assert (near["worse"], near["equal"], near["better"]) == (1, 1, 1)
    exact = _judged("LunarLander-v3", {"return": 400.0, "length": 2}, branches, nulls, [0], equal_rtol=0.0).summary
    assert (exact["worse"], exact["equal"], exact["better"]) == (1, 0, 2)
    with pytest.raises(InvalidParameterError):
        CounterfactualConfig(equal_rtol=1.0).validate()


def test_grid_points_that_fire_the_same_engines_are_flagged():
    """On the continuous lander a main throttle of -1 or 0 both leave the engine off: such alternatives
    are named as acting alike, and one that does what the agent did is said to."""
    from xrl_core.counterfactuals.records import CounterfactualResult
    from xrl_core.explain.sentences import what_if_sentences
    from xrl_core.explain.ui_records import branch_notes

    spec = get_env_spec("LunarLanderContinuous-v3")
    assert spec.same_effect([-1.0, -1.0], [0.0, -1.0]) and spec.same_effect([-0.3, 0.2], [0.0, 0.0])
    assert not spec.same_effect([1.0, -1.0], [0.0, -1.0]) and not spec.same_effect([0.0, -1.0], [0.0, -0.7])
    assert not get_env_spec("LunarLander-v3").same_effect(1, 2)

    def branch(k, same=False):
        return Branch(step=3, action_index=k, action_name=spec.action_names[k], action=spec.env_action(k).tolist(),
                      sample=0, actions=np.zeros((4, 2)), rewards=np.zeros(4), terminated=True, truncated=False,
                      outcome="landed", success=False, same_as_taken=same)

    left_off, left_zero, main_left = (spec.grid_index(a) for a in ([-1, -1], [0, -1], [1, -1]))
    result = _judged("LunarLanderContinuous-v3", {"return": 0.0, "length": 4}, [
        branch(left_off, same=True), branch(left_zero), branch(main_left)], [branch(left_off, same=True)], [3])
    assert isinstance(result, CounterfactualResult)
    notes = branch_notes(result)
    b0, b1, b2 = result.branches
    assert notes[id(b0)].startswith("does what the agent's own action did; acts like")
    assert spec.action_names[left_off] in notes[id(b1)] and id(b2) not in notes
    assert "fires the same engines as its own choice" in what_if_sentences(result, spec, 3)[1]


def test_step_statistics_by_hand():
    """Per branch step: the null branch's return, worse/equal/better against it (near-tie tolerance of the
    result's config, relative to the null), the spread, and regret = the null's return minus the alternatives' mean."""
    branches = [_branch(2, 0, 150.0, 4, outcome="landed"), _branch(2, 1, 201.0, 4, outcome="landed"),
                _branch(2, 2, 250.0, 4, outcome="landed"), _branch(5, 0, 100.0, 4, outcome="landed")]
    nulls = [_branch(2, 3, 200.0, 4, outcome="landed"), _branch(5, 3, 180.0, 4, outcome="landed"),
             _branch(7, 3, 90.0, 4, outcome="landed")]
    from xrl_core.counterfactuals.records import step_statistics

    rows = step_statistics(_judged("LunarLander-v3", {"return": 120.0, "length": 4}, branches, nulls, [2, 5, 7]))
    assert [r["step"] for r in rows] == [2, 5]  # step 7 has no alternative
    # tolerance max(1e-6, 1% of 200) = 2: 201 is equal
    assert {k: rows[0][k] for k in ("worse", "equal", "better")} == {"worse": 1, "equal": 1, "better": 1}
    assert (rows[0]["null_return"], rows[0]["null_low"]) == (200.0, None)
    assert (rows[0]["min_return"], rows[0]["max_return"]) == (150.0, 250.0)
    assert rows[0]["mean_return"] == pytest.approx(601 / 3) and rows[0]["regret"] == pytest.approx(200 - 601 / 3)
    assert (rows[1]["worse"], rows[1]["regret"]) == (1, 80.0)


def test_a_cached_result_speaks_with_this_versions_words(lander, monkeypatch):
    """The cache vouches for the branches; the verdict is made again from them, so a sentence stored
    by an earlier wording (here a doctored one) is not served."""
    import xrl_core.counterfactuals.records as cf
    from xrl_core.foundations import cache

    agent, traj = lander
    cfg = CounterfactualConfig(branch_steps=(1,))
    fresh = cached_counterfactuals(agent, traj, cfg, workers=1)
    real = cache.cached_json

    served = []

    def doctored(*args, **kwargs):
        served.append(1)
        d = real(*args, **kwargs)
        return {**d, "verdict": "the agent's path was the best available here.", "summary": {"total": 0}}

    monkeypatch.setattr(cf, "cached_json", doctored)  # where cached_counterfactuals looks it up
    again = cf.cached_counterfactuals(agent, traj, cfg, workers=1)
    assert served and again.verdict == fresh.verdict and again.summary == fresh.summary


@pytest.fixture(scope="module")
def sampled_lander(tiny_run):
    """An episode played with sampled actions, as the training rollouts are."""
    run = tiny_run("LunarLander-v3")
    agent = load_agent(run.agent_path, "LunarLander-v3")
    traj = run_episodes(agent, "LunarLander-v3", seeds=[11], deterministic=False, rng_seed=3)[0]
    assert traj.policy == "stochastic"
    return agent, traj


def test_every_branch_point_plays_its_null_branch_and_the_counts_use_it(sampled_lander):
    """The null branch: the recorded prefix and a_t, then the same (here deterministic) policy; at the last
    step it is the recorded ending itself. The worse/equal/better counts are against it, not the record."""
    from xrl_core.counterfactuals.records import equal_tolerance

    agent, traj = sampled_lander
    steps = (0, traj.length // 2, traj.length - 1)
    res = generate_counterfactuals(agent, traj, CounterfactualConfig(branch_steps=steps, stochastic=False), workers=1)
    assert res.config["stochastic"] is False and res.config["samples"] == 1
    assert [n.step for n in res.nulls] == list(steps) and all(n.same_as_taken for n in res.nulls)
    for n in res.nulls:
        assert np.array_equal(n.actions[: n.step + 1], traj.actions[: n.step + 1])
        assert np.array_equal(n.rewards[: n.step + 1], traj.rewards[: n.step + 1])
    last = res.nulls_at(traj.length - 1)[0]
    assert np.array_equal(last.rewards, traj.rewards) and (last.terminated, last.truncated) == (traj.terminated, traj.truncated)
    # A sampled episode played on by the mode differs from its record somewhere.
    assert any(n.episode_return != traj.episode_return for n in res.nulls)
    verdicts = []
    for b in res.branches:
        null = res.nulls_at(b.step)[0].episode_return
        d = b.episode_return - null
        verdicts.append("equal" if abs(d) <= equal_tolerance(res.config, null) else "better" if d > 0 else "worse")
    s = res.summary
    assert [verdicts.count(k) for k in ("worse", "equal", "better")] == [s["worse"], s["equal"], s["better"]]
    assert s["total"] == len(res.branches) == 3 * len(steps)
    lo, hi = min(n.episode_return for n in res.nulls), max(n.episode_return for n in res.nulls)
    assert f"scored {lo:.1f} to {hi:.1f} at the 3 decision points" in res.verdict
    assert "one rollout" in res.verdict and f"the recorded episode scored {traj.episode_return:.1f}" in res.verdict


def test_a_sampled_episode_gets_sampled_continuations_by_default(sampled_lander):
    """stochastic None: as the episode was played (sampled here), 8 continuations per alternative and
    per null branch, compared by the interval rule; --deterministic keeps one each."""
    from xrl_core.counterfactuals.records import DEFAULT_SAMPLES

    agent, traj = sampled_lander
    assert CounterfactualConfig().resolved(traj).stochastic is True
    assert CounterfactualConfig().resolved(traj).samples == DEFAULT_SAMPLES == 8
    import dataclasses

    frozen = dataclasses.replace(traj, policy="deterministic")
    assert CounterfactualConfig().resolved(frozen).samples == 1
    res = generate_counterfactuals(agent, traj, CounterfactualConfig(branch_steps=(2,)), workers=1)
    assert res.config["stochastic"] is True and res.config["samples"] == 8
    assert len(res.nulls) == 8 and len(res.branches) == 3 * 8
    assert sorted(n.sample for n in res.nulls) == list(range(8))
    assert res.summary["rule"] == "interval" and res.summary["total"] == 3
    assert all(c["low"] is not None for c in res.comparisons)
    assert "played on 8 times by the sampled policy" in res.verdict


def test_a_held_null_branch_holds_the_recorded_action(tiny_run, acrobot):
    """hold > 1: the null holds a_t as the alternatives hold theirs: its index for discrete actions, the
    recorded float action (never its grid point) for continuous ones."""
    agent, traj = acrobot
    res = generate_counterfactuals(agent, traj, CounterfactualConfig(branch_steps=(3,), hold=4), workers=1)
    (n,) = res.nulls
    assert np.all(n.actions[3:7] == traj.actions[3]) and np.array_equal(n.actions[:3], traj.actions[:3])
    env_id = "LunarLanderContinuous-v3"
    agent = load_agent(tiny_run(env_id).agent_path, env_id)
    traj = run_episodes(agent, env_id, seeds=[8], deterministic=False)[0]
    res = generate_counterfactuals(agent, traj, CounterfactualConfig(branch_steps=(5,), hold=3, stochastic=False),
                                   workers=1)
    (n,) = res.nulls
    assert n.actions.dtype == np.float32
    assert np.array_equal(n.actions[5:8], np.repeat(traj.actions[5][None], 3, axis=0))
    grid = agent.spec.env_action(agent.spec.grid_index(traj.actions[5]))
    assert not np.array_equal(n.actions[6], grid)  # a sampled action is not a grid point
    assert n.action == [float(x) for x in traj.actions[5]]
