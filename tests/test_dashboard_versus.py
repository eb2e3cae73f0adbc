"""Two agents on the same state, on the Counterfactuals page (AppTest) and in the core: the kept
continuations re-simulate from the episode's seed and actions to the returns the verdict compares."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

pytest.importorskip("streamlit")

from tests.test_dashboard import app, goto, lander_assets, ok, text  # noqa: E402,F401  (fixtures)


def test_a_training_checkpoint_beside_the_agent_from_the_chosen_state(lander_assets):
    at = ok(goto(ok(app().run()), "counterfactuals"))
    assert at.selectbox(key="cf_other").value == "a training checkpoint of this run"
    checkpoint = at.selectbox(key="cf_other_checkpoint").options[0]
    assert not at.get("video")
    at.button(key="cf_versus_run").click().run()
    ok(at)
    words = text(at)
    assert f"checkpoint {checkpoint.split()[1]}" in words
    sentence = next(m.value for m in (*at.success, *at.info) if m.value.startswith("At step "))
    # Training episodes were sampled: 8 continuations each and the interval rule.
    assert "on average over 8 continuations (95%" in sentence
    assert len(at.get("video")) == 1
    table = at.dataframe[0].value
    assert list(table["agent"]) == ["this agent", f"checkpoint {checkpoint.split()[1]}"]
    assert list(table["continuations"]) == [8, 8]
    at.run()  # kept across a rerun that does not press the button
    assert len(at.get("video")) == 1


def test_data_without_checkpoints_and_no_own_agent_says_what_to_do(lander_assets):
    at = ok(app().run())
    at.radio(key="dataset_source").set_value("frozen").run()
    at = ok(goto(at, "counterfactuals"))
    assert "No other agent to set beside this one" in text(at)
    assert not [b for b in at.button if b.key == "cf_versus_run"]


def test_kept_continuations_resimulate_to_the_compared_returns(tiny_run):
    """One rollout each (mode): each agent's kept continuation, replayed from the seed with the recorded
    prefix, gives exactly the return the verdict compares; the video's paths are those continuations."""
    from xrl_core.agents.agent import load_agent
    from xrl_core.data.dataset import load_dataset
    from xrl_core.explain.drift import compare_agents, comparison_paths
    from xrl_core.counterfactuals.policies import checkpoint_agent, resolve_policy_source

    run = tiny_run("LunarLander-v3")
    agent = load_agent(run.out_dir / "agent.zip", "LunarLander-v3")
    ds = load_dataset(run.out_dir / "training.parquet", env_id="LunarLander-v3")
    traj = max(ds.trajectories, key=lambda t: t.length)
    store = resolve_policy_source(agent, ds, "episode").store
    other = checkpoint_agent(agent, store, store.ids[0])
    step = traj.length // 2
    row = compare_agents(agent, other, traj, [step], names=("a", "b"), keep_rollouts=True)[0]
    paths = comparison_paths(row, traj, ("a", "b"))
    assert [p.label.split(":")[0] for p in paths[1:]] == ["a", "b"] and paths[0].branch_step is None
    for name, path in zip(("a", "b"), paths[1:]):
        env = gym.make("LunarLander-v3")
        env.reset(seed=int(traj.seed))
        total = 0.0
        for a in path.actions:
            total += float(env.step(int(a))[1])
        assert total == pytest.approx(row[name]["return"], abs=1e-9)
        assert np.array_equal(path.actions[:step], np.asarray(traj.actions[:step], np.int64))
        assert path.branch_step == step
