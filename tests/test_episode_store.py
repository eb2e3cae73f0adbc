"""Stored episode inputs (xrl_core.explain.episode_store): the figures drawn from them are the Scorer's bit for bit,
a torn, edited, foreign or ill-formed file is refused, the shipped ones are current, and One trajectory draws the
paper's pick from them without the agent (issue 26: fast from cold)."""

from __future__ import annotations

import base64
import json
from pathlib import Path

import numpy as np
import pytest

from xrl_core.agents.agent import load_agent
from xrl_core.data.dataset import load_dataset
from xrl_core.data.shipped import entry_text, take_problems
from xrl_core.explain import episode_store
from xrl_core.explain.metric_choice import MetricChoice, make_scorer, score_choice
from xrl_core.explain.ranking_store import bundled_ranking
from xrl_core.metrics import report_metrics

ROOT = Path(__file__).resolve().parent.parent
APP = str(ROOT / "dashboard" / "app.py")
ENV = "LunarLander-v3"


def same_score(a, b) -> None:
    """Two TrajectoryScores with the same figures, bit for bit."""
    for name in ("q_t", "a_t", "r_t", "v_t", "probs_t"):
        assert np.array_equal(getattr(a.inputs, name), getattr(b.inputs, name)), name
    assert (a.inputs.gamma, a.inputs.v_range, a.inputs.v_final_success_median) == \
        (b.inputs.gamma, b.inputs.v_range, b.inputs.v_final_success_median)
    for name in ("delta_q", "radical", "importance"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    assert a.trajectory_importance == b.trajectory_importance
    assert (a.episode_id, a.length, a.success, a.episode_return) == (b.episode_id, b.length, b.success, b.episode_return)


@pytest.fixture
def lander(tiny_assets):
    root = tiny_assets(ENV)
    agent = load_agent(root / ENV / "agent.zip", ENV)
    dataset = load_dataset(root / ENV / "training.parquet", env_id=ENV)
    return root, agent, dataset


def shipped_file(root: Path, agent, dataset, choice=None) -> tuple[str, dict, Path]:
    """The episode inputs of the tiny dataset's top 5, written where the shipped ones live under ``root``."""
    choice = choice or MetricChoice.make()
    _key, ranking = bundled_ranking(agent, dataset, choice)
    key, payload = episode_store.bundled_episode_inputs(make_scorer(agent, dataset, choice), ranking["rows"],
                                                        agent.sha256, choice)
    folder = root / episode_store.NAMESPACE
    folder.mkdir(exist_ok=True)
    path = folder / f"{key}.json"
    path.write_text(entry_text(episode_store.NAMESPACE, key, json.dumps(payload).encode()))
    return key, payload, path


@pytest.mark.parametrize("choice", [MetricChoice.make(), MetricChoice.make(q_estimator="tabular", q_params={"bins": 6})],
                         ids=["default", "bins6"])
def test_every_metric_from_stored_inputs_is_the_scorers_bit_for_bit(lander, choice):
    _root, agent, dataset = lander
    scorer = make_scorer(agent, dataset, choice)
    ids = [t.episode_id for t in dataset.trajectories[:4]]
    # Through JSON, as a shipped file is read.
    payload = json.loads(json.dumps(episode_store.episode_inputs_payload(scorer, ids)))
    assert episode_store.valid_episode_inputs(payload)
    for ep in ids:
        traj = dataset.by_id(ep)
        inputs = episode_store.stored_step_inputs(payload, scorer.spec, traj)
        for metric in report_metrics():
            c = MetricChoice.make(metric=metric.name, metric_params=metric.param_dict, q_estimator=choice.q_estimator,
                                  q_params=choice.q_params_dict)
            same_score(episode_store.score_step_inputs(inputs, c, traj, scorer.spec),
                       scorer.score_trajectory(traj, c.metric, aggregate=c.aggregate))
    other = next(t for t in dataset.trajectories if t.episode_id not in ids)
    assert episode_store.stored_step_inputs(payload, scorer.spec, other) is None  # not stored: the Scorer's path


def test_a_shipped_file_is_found_by_its_key_and_refused_when_corrupt_or_foreign(lander, monkeypatch):
    root, agent, dataset = lander
    monkeypatch.setenv("XRL_ASSETS", str(root))
    key, payload, path = shipped_file(root, agent, dataset)
    assert episode_store.stored_episode_inputs(key) == json.loads(json.dumps(payload))
    good = path.read_bytes()
    take_problems()

    def refused(blob: bytes, why: str) -> None:
        path.write_bytes(blob)
        assert episode_store.stored_episode_inputs(key) is None
        problems = take_problems()
        assert problems and why in problems[0], problems
        assert path.exists()  # a shipped file is ignored, never removed

    head, _, body = good.partition(b"\n")
    i = body.index(b'"f8": "') + 20
    flipped = body[:i] + (b"A" if body[i:i + 1] != b"A" else b"B") + body[i + 1:]
    refused(head + b"\n" + flipped, "edited or torn")  # one byte of an array changed
    refused(good[:-100], "edited or torn")  # torn
    other = episode_store.episode_inputs_key(agent.sha256, dataset.content_key(), "tabular", {"bins": 3})
    refused(entry_text(episode_store.NAMESPACE, other, body).encode(), "key")  # another selection's file
    refused(entry_text("rankings", key, body).encode(), "namespace")
    # A well-formed entry whose arrays are not inputs: pi that is not a distribution, V one row short.
    bad = json.loads(body)
    ep = next(iter(bad["episodes"]))
    probs = episode_store._decode(bad["episodes"][ep]["probs_t"]) * 2
    bad["episodes"][ep]["probs_t"] = episode_store._encode(probs)
    refused(entry_text(episode_store.NAMESPACE, key, json.dumps(bad).encode()).encode(), "schema")
    bad = json.loads(body)
    bad["episodes"][ep]["v_t"] = episode_store._encode(episode_store._decode(bad["episodes"][ep]["v_t"])[:-1])
    refused(entry_text(episode_store.NAMESPACE, key, json.dumps(bad).encode()).encode(), "schema")
    bad = json.loads(body)
    bad["episodes"][ep]["q_t"]["f8"] = base64.b64encode(b"\x00" * 7).decode()
    refused(entry_text(episode_store.NAMESPACE, key, json.dumps(bad).encode()).encode(), "schema")
    path.write_bytes(good)
    assert episode_store.stored_episode_inputs(key) is not None


def test_stored_inputs_that_do_not_fit_the_episode_are_not_used(lander):
    _root, agent, dataset = lander
    scorer = make_scorer(agent, dataset, MetricChoice.make())
    traj = dataset.trajectories[0]
    payload = json.loads(json.dumps(episode_store.episode_inputs_payload(scorer, [traj.episode_id])))
    arrays = payload["episodes"][str(traj.episode_id)]
    for name in ("q_t", "probs_t"):
        arrays[name] = episode_store._encode(episode_store._decode(arrays[name])[:-1])
    arrays["v_t"] = episode_store._encode(episode_store._decode(arrays["v_t"])[:-1])
    assert episode_store.valid_episode_inputs(payload)  # well formed, but one step shorter than the episode
    assert episode_store.stored_step_inputs(payload, scorer.spec, traj) is None


# -- the shipped files of the bundled datasets --------------------------------------------------------------
def bundled_or_skip(env_id: str):
    from xrl_core.data.assets import bundled

    if not (ROOT / "assets" / env_id / "training.parquet").exists():
        pytest.skip(f"the bundled {env_id} assets are not in this checkout")
    return bundled(env_id)


@pytest.mark.parametrize("env_id", ["Acrobot-v1", "LunarLander-v3", "LunarLanderContinuous-v3"])
@pytest.mark.parametrize("kind", ["training", "frozen"])
def test_each_bundled_dataset_ships_the_inputs_of_its_paper_pick(env_id, kind, monkeypatch):
    """Found by the dashboard's key (agent file, dataset content, default Q-estimator, xrl version), holding the
    default ranking's top 5; a stale file (after a change of agent, data or version) fails here: rebuild it with
    ``python assets/build.py --rankings``."""
    from xrl_core.explain import ranking_store, ui_records
    from xrl_core.foundations.io import content_sha256

    monkeypatch.delenv("XRL_ASSETS", raising=False)
    b = bundled_or_skip(env_id)
    choice = MetricChoice.make()
    path = b.dataset(kind)
    dataset = load_dataset(path, env_id=env_id)
    agent_sha = content_sha256(str(b.agent))
    content = dataset.content_key()
    ranking = ranking_store.stored_ranking(ranking_store.ranking_cache_key(agent_sha, content, choice))
    stored = episode_store.stored_episode_inputs(
        episode_store.episode_inputs_key(agent_sha, content, choice.q_estimator, choice.q_params_dict))
    assert ranking is not None and stored is not None
    top = [r["episode_id"] for r in sorted(ranking["rows"], key=lambda r: r["rank"])[:5]]
    assert sorted(int(e) for e in stored["episodes"]) == sorted(top)
    assert ui_records.pick_record(ranking["rows"], 5)["episode_id"] in top


def test_the_shipped_inputs_are_the_scorers_on_the_bundled_acrobot(monkeypatch):
    """The shipped file holds what the Scorer computes here, bit for bit (the smallest bundled dataset)."""
    from xrl_core.explain import ranking_store

    monkeypatch.delenv("XRL_ASSETS", raising=False)
    env_id = "Acrobot-v1"
    b = bundled_or_skip(env_id)
    agent = load_agent(b.agent, env_id)
    dataset = load_dataset(b.dataset("training"), env_id=env_id)
    choice = MetricChoice.make()
    scorer = make_scorer(agent, dataset, choice)
    stored = episode_store.stored_episode_inputs(
        episode_store.episode_inputs_key(agent.sha256, dataset.content_key(), choice.q_estimator, choice.q_params_dict))
    scores = score_choice(scorer, choice)
    ranking = ranking_store.stored_ranking(ranking_store.ranking_cache_key(agent.sha256, dataset.content_key(), choice))
    for ep in stored["episodes"]:
        traj = dataset.by_id(int(ep))
        from_store = episode_store.score_step_inputs(episode_store.stored_step_inputs(stored, scorer.spec, traj),
                                                     choice, traj, scorer.spec)
        same_score(from_store, scores.by_id(int(ep)))
        row = next(r for r in ranking["rows"] if r["episode_id"] == int(ep))
        assert row["importance"] == from_store.trajectory_importance


# -- One trajectory, cold ------------------------------------------------------------------------------------
def test_one_trajectory_draws_the_paper_pick_without_the_agent_then_any_episode(lander, monkeypatch, tmp_path):
    """A fresh cache: the page draws the pick from the shipped inputs (the full context is never loaded for it),
    with the same figures as the full context; choosing an unstored episode loads the full context."""
    pytest.importorskip("streamlit")
    import streamlit as st
    from streamlit.testing.v1 import AppTest

    import dashboard.context as context
    from xrl_core.explain import ui_records

    root, agent, dataset = lander
    monkeypatch.setenv("XRL_ASSETS", str(root))
    monkeypatch.setenv("XRL_CACHE_DIR", str(tmp_path / "cache"))
    choice = MetricChoice.make()
    key, ranking = bundled_ranking(agent, dataset, choice)
    (root / "rankings").mkdir(exist_ok=True)
    (root / "rankings" / f"{key}.json").write_text(entry_text("rankings", key, json.dumps(ranking).encode()))
    _ikey, _payload, inputs_path = shipped_file(root, agent, dataset, choice)
    scores = score_choice(make_scorer(agent, dataset, choice), choice)
    full_loads = []
    real = context.load_context
    monkeypatch.setattr(context, "load_context", lambda: full_loads.append(1) or real())
    monkeypatch.setattr(context, "warm_up", lambda sel: None)  # no thread racing the test's own loads
    st.cache_data.clear()
    st.cache_resource.clear()
    try:
        at = AppTest.from_file(APP, default_timeout=120).run()
        at.switch_page("views/trajectory.py").run()
        assert not at.exception and not at.error, [e.value for e in [*at.exception, *at.error]]
        assert full_loads == []
        episode = int(at.selectbox(key="traj_episode").value)
        pick = ui_records.pick_record(ranking["rows"], 5)["episode_id"]
        assert episode == pick
        expected = scores.by_id(episode)
        every_step = at.dataframe[-1].value
        assert np.array_equal(every_step["importance"].to_numpy(), expected.importance)
        assert np.array_equal(every_step["value"].to_numpy(), expected.inputs.v_t[:-1])
        shown = next(m.value for m in at.metric if m.label == "I_tau")
        assert shown == ui_records.fmt_score(next(r["importance"] for r in ranking["rows"] if r["episode_id"] == episode))
        stored = {int(e) for e in _payload["episodes"]}
        other = next(r["episode_id"] for r in ranking["rows"] if r["episode_id"] not in stored)
        at.selectbox(key="traj_episode").set_value(other).run()
        assert not at.exception and not at.error, [e.value for e in [*at.exception, *at.error]]
        assert full_loads  # an unstored episode: the full context
        assert np.array_equal(at.dataframe[-1].value["importance"].to_numpy(), scores.by_id(other).importance)
    finally:
        (root / "rankings" / f"{key}.json").unlink()
        inputs_path.unlink()
        st.cache_data.clear()
        st.cache_resource.clear()


def test_counterfactuals_draw_the_paper_pick_without_the_agent_and_branch_with_it(lander, monkeypatch, tmp_path):
    """A fresh cache: the page lists the pick's critical states from the shipped inputs (no full context), the
    checkpoints to compare with without the agent; Generate loads the agent and plays the branches."""
    pytest.importorskip("streamlit")
    import streamlit as st
    from streamlit.testing.v1 import AppTest

    import dashboard.context as context
    from xrl_core.explain import ui_records

    root, agent, dataset = lander
    monkeypatch.setenv("XRL_ASSETS", str(root))
    monkeypatch.setenv("XRL_CACHE_DIR", str(tmp_path / "cache"))
    choice = MetricChoice.make()
    key, ranking = bundled_ranking(agent, dataset, choice)
    (root / "rankings").mkdir(exist_ok=True)
    (root / "rankings" / f"{key}.json").write_text(entry_text("rankings", key, json.dumps(ranking).encode()))
    _ikey, _payload, inputs_path = shipped_file(root, agent, dataset, choice)
    scores = score_choice(make_scorer(agent, dataset, choice), choice)
    full_loads = []
    real = context.load_context
    monkeypatch.setattr(context, "load_context", lambda: full_loads.append(1) or real())
    monkeypatch.setattr(context, "warm_up", lambda sel: None)
    st.cache_data.clear()
    st.cache_resource.clear()
    try:
        at = AppTest.from_file(APP, default_timeout=180).run()
        at.switch_page("views/counterfactuals.py").run()
        assert not at.exception and not at.error, [e.value for e in [*at.exception, *at.error]]
        assert full_loads == []
        episode = int(at.selectbox(key="cf_episode").value)
        expected = scores.by_id(episode)
        assert [o.split(" · the agent")[0] for o in at.selectbox(key="cf_critical").options] == [
            f"#{i + 1} · step {t} · I = {ui_records.fmt_score(expected.importance[t])}"
            for i, t in enumerate(expected.critical_steps(min(10, expected.length)))]
        assert at.selectbox(key="cf_other_checkpoint").options  # the run's checkpoints, listed without the agent
        at.button(key="cf_generate").click().run()
        assert not at.exception and not at.error, [e.value for e in [*at.exception, *at.error]]
        assert full_loads and len(at.get("video")) == 1
    finally:
        (root / "rankings" / f"{key}.json").unlink()
        inputs_path.unlink()
        st.cache_data.clear()
        st.cache_resource.clear()
