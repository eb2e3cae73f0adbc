"""The fidelity test has power: on an env where one step decides the outcome, the faithful reference
(counterfactual ΔQ) passes and a random importance does not (issue 25, METHOD.md "A fidelity test with power").

The env: 30 steps; at each step t acting 1 earns a small reward w_t (drawn per episode, shown in the
observation), except at one decisive step d, also drawn per episode and flagged, where acting 1
earns +10 and anything else -10. Nothing an action does changes later observations, so a step's
counterfactual ΔQ is exactly its stake: w_t, or 20 at d. The critical window is one step (frac = 1/30).
A real PPO (trained for a few thousand steps) plays; what it learned does not matter to the test.
"""

from __future__ import annotations

import os
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

from xrl_core.explain import fidelity as fid

from _one_decision_env import ENV_ID, LENGTH


@pytest.fixture(scope="module")
def one_decision(tmp_path_factory):
    from stable_baselines3 import PPO

    from xrl_core.envs.spec import ENV_MODULES_VAR

    # The processes xrl starts import the env's module by name (as --env-module has them do).
    saved = {k: os.environ.get(k) for k in (ENV_MODULES_VAR, "PYTHONPATH")}
    os.environ[ENV_MODULES_VAR] = "_one_decision_env"
    os.environ["PYTHONPATH"] = os.pathsep.join(filter(None, [str(Path(__file__).parent), saved["PYTHONPATH"]]))

    from xrl_core.agents.agent import load_agent
    from xrl_core.training.collect import collect

    path = tmp_path_factory.mktemp("one_decision") / "agent.zip"
    model = PPO("MlpPolicy", gym.make(ENV_ID), n_steps=256, batch_size=64, n_epochs=2, seed=0, verbose=0)
    model.learn(1024)
    model.save(path)
    agent = load_agent(path, ENV_ID)
    yield agent, collect(agent, episodes=40, seed=100)
    for k, v in saved.items():
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v


def test_the_counterfactual_q_of_the_hand_made_env_is_each_steps_stake(one_decision):
    from xrl_core.metrics.rollout_q import RolloutQ

    agent, ds = one_decision
    traj = ds.trajectories[0]
    q = RolloutQ({"horizon": 0}).fit(agent, ds).q_trajectory(traj, np.zeros(traj.length + 1))
    dq = q.max(axis=1) - q.min(axis=1)
    w, d = traj.observations[:-1, 1].astype(np.float64), int(np.flatnonzero(traj.observations[:-1, 2])[0])
    stake = w.copy()
    stake[d] = 20.0
    assert dq == pytest.approx(stake, abs=1e-5)


def test_the_reference_passes_and_random_does_not(one_decision):
    agent, ds = one_decision
    config = fid.FidelityConfig(frac=1 / LENGTH, episodes=None, seed=0, tests=("window",), n_boot=1000,
                                reference_horizon=0, reference_episodes=None)
    result = fid.run_fidelity(agent, ds, "classic", config, workers=1)
    cal = result.calibration
    ref = cal["reference"]["window"]["vs_random"]["share"]
    rnd = cal["random"]["window"]["vs_random"]["share"]
    # The reference's one-step window is the decisive step: it beats nearly every random window.
    assert ref["low"] > 0.9, ref
    assert rnd["low"] <= 0.5 <= rnd["high"], rnd
    assert cal["power"] is True and cal["line"].startswith("The test has the power to tell on this data")
    # The reference's windows flip the decisive action: each changes the return by 20.
    crit = [r for r in result.records if r["metric"] == fid.REFERENCE_LABEL and r["condition"] == "metric"]
    assert len(crit) == 40 and all(abs(r["perturbed_return"] - r["original_return"]) == pytest.approx(20.0)
                                   for r in crit)
    # and the verdict on the metric itself rests on a run with power
    assert fid.verdict_kind(result.metrics["classic"], cal) != "no_power"


def test_a_run_too_small_to_tell_says_so_instead_of_a_verdict(one_decision):
    agent, ds = one_decision
    config = fid.FidelityConfig(frac=1 / LENGTH, episodes=2, seed=0, tests=("window",), n_boot=200,
                                controls=1, reference_horizon=0)
    result = fid.run_fidelity(agent, ds, "classic", config, workers=1)
    # Two episodes, one control each: the reference's interval cannot clear 0.5.
    assert result.calibration["power"] is False
    assert fid.verdict_kind(result.metrics["classic"], result.calibration) == "no_power"
    assert "no verdict on classic" in result.metrics["classic"]["verdict"]


def test_a_rollout_based_metric_is_tested_on_the_tested_episodes_only(one_decision):
    """A branching estimator scores only the tested episodes when no test needs the whole ranking; ``classic``
    on the counterfactual Q is the reference itself, so it passes here as the reference does."""
    agent, ds = one_decision
    config = fid.FidelityConfig(frac=1 / LENGTH, episodes=20, seed=0, tests=("window",), n_boot=500,
                                reference_episodes=20, reference_horizon=0)
    result = fid.run_fidelity(agent, ds, "classic", config, workers=1, q_estimator="rollout",
                              q_params={"horizon": 0})
    m = result.metrics["classic"]
    assert m["ranking"] is None and m["window"]["vs_random"]["share"]["n"] == 20
    assert m["window"]["vs_random"]["share"] == result.calibration["reference"]["window"]["vs_random"]["share"]
    assert fid.verdict_kind(m, result.calibration) in ("faithful", "partly")
