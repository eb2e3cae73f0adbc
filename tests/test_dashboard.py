"""The dashboard, headless: every page through Streamlit's AppTest, including the error paths.

Most tests run on tiny real assets (a PPO trained for 2048 steps per env, see conftest.tiny_run) put
where the bundled ones would be (``XRL_ASSETS``), so they are fast and do not depend on the bundled
files; one test opens the real bundled LunarLander-v3 assets. Widgets are set by key.
"""

from __future__ import annotations

import io
import json
import zipfile
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("streamlit")
from streamlit.testing.v1 import AppTest  # noqa: E402

from xrl_core.explain import exports, metric_choice, ui_records, uploads  # noqa: E402
from xrl_core.foundations import io as xrl_io  # noqa: E402
from xrl_core.metrics import RADICALS, report_metrics  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
APP = str(ROOT / "dashboard" / "app.py")
TIMEOUT = 120


@pytest.fixture
def lander_assets(tiny_assets, monkeypatch):
    root = tiny_assets("LunarLander-v3")
    monkeypatch.setenv("XRL_ASSETS", str(root))
    return root / "LunarLander-v3"


def app() -> AppTest:
    return AppTest.from_file(APP, default_timeout=TIMEOUT)


def ok(at: AppTest) -> AppTest:
    """No traceback and no error box."""
    assert not at.exception, [e.value for e in at.exception]
    assert not at.error, [e.value for e in at.error]
    return at


def errors(at: AppTest) -> list[str]:
    """The error boxes' text as the user reads it (the markdown escapes removed)."""
    import re

    assert not at.exception, [e.value for e in at.exception]
    return [re.sub(r"\\(.)", r"\1", e.value) for e in at.error]


def text(at: AppTest) -> str:
    parts = [m.value for m in at.markdown] + [c.value for c in at.caption] + [t.value for t in at.title]
    parts += [s.value for s in at.subheader] + [s.value for s in at.success] + [w.value for w in at.warning]
    parts += [i.value for i in at.info]
    return "\n".join(parts)


def goto(at: AppTest, page: str) -> AppTest:
    return at.switch_page(f"views/{page}.py").run()


# -- the default page ------------------------------------------------------------------------------
def test_default_page_opens_on_lunarlander_training_data_with_v_goal(lander_assets):
    at = ok(app().run())
    assert at.selectbox(key="env").value == "LunarLander-v3"
    assert at.radio(key="dataset_source").value == "training"
    assert at.selectbox(key="metric").value == "v_goal"
    assert at.selectbox(key="q_estimator").value == "tabular"
    assert at.number_input(key="top_k").value == 5
    assert "The paper's pick" in text(at)
    assert at.button(key="start_guided").label == "Start the guided demo"
    assert any(m.value.startswith("| rank | episode | I_tau |") for m in at.markdown)  # the top-k table


def test_default_page_on_the_real_bundled_assets(monkeypatch):
    if not (ROOT / "assets" / "LunarLander-v3" / "training.parquet").exists():
        pytest.skip("the bundled LunarLander-v3 assets are not in this checkout yet")
    monkeypatch.delenv("XRL_ASSETS", raising=False)
    at = ok(app().run())
    assert "LunarLander-v3" in text(at) and "v_goal" in text(at)
    # Scores for people: I_tau 39180 (float64 analysis; 39170 in float32) reads "39,180", not "3.918e+04"; whole
    # success counts for the top k and the oracle.
    top = next(m.value for m in at.markdown if m.value.startswith("| rank | episode | I_tau |"))
    assert "e+0" not in top and "39,180" in top, top
    figures = next(m.value for m in at.markdown if m.value.startswith("| figure |"))
    successes = next(line for line in figures.splitlines() if line.startswith("| successes |"))
    # columns: the top k, chance, its band, P(random k do as well), the oracle
    assert successes.split("|")[2].strip() == "0" and successes.split("|")[6].strip() == "5", successes


def test_missing_bundled_assets_are_an_error_with_a_hint(tmp_path, monkeypatch):
    monkeypatch.setenv("XRL_ASSETS", str(tmp_path))
    found = errors(app().run())
    assert found and "missing" in found[0] and "build" in found[0]


# -- the sidebar -----------------------------------------------------------------------------------
def test_every_metric_draws_its_parameter_widgets_from_its_declaration(lander_assets):
    at = ok(app().run())
    for name, term in RADICALS.items():
        at.selectbox(key="metric").set_value(name).run()
        ok(at)
        for p in term.params:
            key = f"metric.{name}.{p.name}"
            widgets = [w for w in (*at.number_input, *at.selectbox, *at.text_input) if w.key == key]
            assert len(widgets) == 1, f"no widget for {key}"
        assert f"Metric {name}" in text(at).replace("**", "")


def test_a_choice_parameter_changes_the_metric(lander_assets):
    at = ok(app().run())
    at.selectbox(key="metric").set_value("kl").run()
    at.selectbox(key="metric.kl.reference").set_value("gaussian").run()
    assert "kl:gaussian" in text(ok(at))


def test_a_bad_parameter_value_is_an_error_not_a_traceback(lander_assets):
    at = ok(app().run())
    at.selectbox(key="metric").set_value("v_norm").run()
    at.text_input(key="metric.v_norm.v_min").input("not a number").run()
    found = errors(at)
    assert found and "v_min" in found[0]
    assert any("Hint" in c.value for c in at.caption)


def test_only_q_estimators_that_can_run_are_offered(lander_assets, monkeypatch):
    at = ok(app().run())
    offered = at.selectbox(key="q_estimator").options
    assert "native" not in offered  # a PPO agent has no Q-network
    assert "tabular" in offered and "lookahead" in offered  # the tiny dataset is small enough
    assert "native needs a DQN" in at.selectbox(key="q_estimator").help
    monkeypatch.setattr(metric_choice, "LOOKAHEAD_STEP_LIMIT", 10)
    at = ok(app().run())
    assert at.selectbox(key="q_estimator").options == ["tabular", "rollout"]  # rollout shows its cost first


def test_runnable_q_estimators_say_why_the_others_cannot_run():
    assert metric_choice.runnable_q_estimators("DQN", 100) == {"tabular": None, "lookahead": None, "native": None,
                                                                "rollout": None}
    unreplayable = metric_choice.runnable_q_estimators("PPO", 100, unreplayable=3)
    assert "no seed" in unreplayable["lookahead"] and "no seed" in unreplayable["rollout"]
    why = metric_choice.runnable_q_estimators("PPO", metric_choice.LOOKAHEAD_STEP_LIMIT + 1)
    assert why["tabular"] is None and "DQN" in why["native"] and "limit" in why["lookahead"]


def test_core_messages_name_no_command_line_flags_in_the_app():
    from dashboard.messages import ui_message

    for message in (
        "the 'native' Q-estimator reads a DQN's Q-network, but this agent is PPO; use --q-estimator tabular or lookahead",
        "cannot tell the algorithm of this agent; pass it explicitly (--algo PPO|A2C|DQN)",
        "x.parquet holds episodes of Acrobot-v1, not LunarLander-v3; pass a dataset for LunarLander-v3 or use --env Acrobot-v1",
        "if you trust this file (you made it, or got it from someone you trust), pass --trust-agent",
        "the training run's checkpoints.npz is missing; copy it from the training run, pass --checkpoints FILE, or"
        " branch with --policy final",
        "--draws must be between 1 and 500; got 0",
    ):
        shown = ui_message(message)
        assert "--" not in shown, shown
    assert "choose Acrobot-v1 in the sidebar" in ui_message("or use --env Acrobot-v1")


def test_q_estimator_parameters_are_widgets(lander_assets):
    at = ok(app().run())
    at.number_input(key="q.tabular.bins").set_value(4).run()
    ok(at)
    at.number_input(key="top_k").set_value(3).run()
    assert "Top 3 by importance" in text(ok(at))


def test_own_dataset_without_one_says_where_to_get_it(lander_assets):
    at = app().run()
    at.radio(key="dataset_source").set_value("own").run()
    found = errors(at)
    assert found and "no dataset of your own" in found[0]
    assert any("Bring your own" in c.value for c in at.caption)


@pytest.mark.slow
@pytest.mark.parametrize("env_id", ["Acrobot-v1", "LunarLanderContinuous-v3"])
def test_other_envs_open(env_id, tiny_assets, monkeypatch):
    monkeypatch.setenv("XRL_ASSETS", str(tiny_assets(env_id)))
    at = app().run()
    at.selectbox(key="env").set_value(env_id).run()
    ok(at)
    assert env_id in text(at)
    goto(at, "counterfactuals")
    at.button(key="cf_generate").click().run()
    ok(at)
    assert len(at.get("video")) == 1


# -- analysis pages --------------------------------------------------------------------------------
def test_metric_comparison_has_a_row_per_metric_and_both_charts(lander_assets):
    at = ok(goto(app().run(), "compare"))
    table = at.dataframe[0].value
    assert list(table["metric"]) == ["chance (random k)", "oracle (best k by return)"] + [m.label for m in report_metrics()]
    for column in ("top_k_mean_return", "top_k_mean_length", "top_k_success_rate", "top_k_success_count",
                   "spearman_importance_return", "spearman_inverse_v_final", "top_k_in_lowest_v_final"):
        assert column in table.columns
    assert len(at.get("vega_lite_chart")) == 2
    assert "Is V a goal proximity here?" in text(at)


def test_metric_comparison_chance_and_oracle_and_intervals(lander_assets):
    from xrl_core.data.dataset import load_dataset

    ds = load_dataset(lander_assets / "training.parquet")
    at = ok(goto(app().run(), "compare"))
    table = at.dataframe[0].value
    chance, oracle = table.iloc[0], table.iloc[1]
    k = min(5, len(ds))
    rate = np.mean([t.episode_return >= 200 for t in ds.trajectories])
    assert chance["top_k_success_count"] == pytest.approx(k * rate)
    assert chance["top_k_mean_return"] == pytest.approx(ds.returns().mean())
    assert oracle["top_k_mean_return"] == pytest.approx(np.sort(ds.returns())[::-1][:k].mean())
    assert "return_range" not in table.columns
    metrics = table.iloc[2:]  # P(k random episodes do at least as well), Holm-adjusted over the metrics
    assert metrics["p_successes"].str.match(r"^(<0\.1|>99\.9|\d+(\.\d)?)%").all()
    assert metrics["p_return"].str.match(r"^(<0\.1|>99\.9|\d+(\.\d)?)%").all()
    assert any("random episodes have" in c.value and "chance band" in c.value for c in at.caption)
    at.number_input(key="compare_draws").set_value(3).run()
    at.button(key="compare_intervals").click().run()
    table = ok(at).dataframe[0].value
    assert {"return_range", "length_range", "success_range"} <= set(table.columns)
    assert table["return_range"].notna().all()
    assert any("Computed: 3 draws" in c.value for c in at.caption)
    for _, row in table.iterrows():  # each interval (chance: its band) holds the figure beside it
        lo, hi = (float(x) for x in row["return_range"].rstrip("*").split(" – "))
        assert lo - 0.051 <= row["top_k_mean_return"] <= hi + 0.051


def _markdown_table(at, first_header: str) -> list[dict]:
    """The rows of the Markdown table whose first column is ``first_header``."""
    table = next(m.value for m in at.markdown if m.value.startswith(f"| {first_header} |"))
    header, _, *rows = table.splitlines()
    names = [c.strip() for c in header.strip("|").split(" | ")]
    return [dict(zip(names, (c.strip() for c in row.strip("|").split(" | ")))) for row in rows]


def test_overview_shows_chance_oracle_and_intervals_on_request(lander_assets):
    at = ok(app().run())
    figures = _markdown_table(at, "figure")
    assert [r["figure"] for r in figures] == ["successes", "mean return", "mean length"]
    assert {"top 5 by importance", "chance", "oracle"} <= set(figures[0]) and "top 5, bootstrap 5-95%" not in figures[0]
    assert isinstance(float(figures[1]["chance"]), float) and isinstance(float(figures[1]["oracle"]), float)
    p_column = "P(5 random do at least as well)"
    assert figures[0][p_column].endswith("%") and figures[1][p_column].endswith("%") and figures[2][p_column] == "—"
    assert figures[0]["chance band, 5-95%"] not in ("", "n/a")
    at.number_input(key="overview_draws").set_value(2).run()
    at.button(key="overview_intervals").click().run()
    figures = _markdown_table(ok(at), "figure")
    assert all(r["top 5, bootstrap 5-95%"] not in ("", "—") and r["oracle, bootstrap 5-95%"] not in ("", "—")
               for r in figures)
    for r in figures:  # each bootstrap interval holds the figure beside it
        lo, hi = (float(x) for x in r["top 5, bootstrap 5-95%"].rstrip("*").split(" – "))
        assert lo - 0.051 <= float(r["top 5 by importance"]) <= hi + 0.051
    assert "Spearman(I_tau, 1/|V(s_final)|)" in text(at)


def test_v_final_warning_is_shown_on_both_pages(lander_assets, monkeypatch):
    """The tiny run's top k need not sit in its lowest 5% of |V(s_final)|; a threshold of 100% puts
    every episode there, so the warning must show (caches cleared: they hold results made at 5%)."""
    import streamlit as st

    from xrl_core.metrics import baselines

    monkeypatch.setattr(baselines, "LOW_V_FINAL_PERCENT", 100.0)
    st.cache_data.clear()
    try:
        at = ok(app().run())
        assert any("lowest 100%" in w.value for w in at.warning)
        at = ok(goto(at, "compare"))
        assert any("lowest 100%" in w.value and "v_goal" in w.value for w in at.warning)
    finally:
        st.cache_data.clear()  # later tests must not see the 100% results


def test_ranked_trajectories_table_is_sorted_and_filters_to_top_k(lander_assets):
    at = ok(goto(app().run(), "ranking"))
    table = at.dataframe[0].value
    assert {"rank", "episode_id", "importance", "return", "length", "success", "training timestep"} <= set(table.columns)
    assert list(table["importance"]) == sorted(table["importance"], reverse=True)
    at.toggle(key="ranking_top_only").set_value(True).run()
    assert len(ok(at).dataframe[0].value) == 5


def test_ranked_trajectories_say_which_episode_was_chosen_elsewhere(lander_assets):
    """The grid cannot tick a row chosen on another page; its caption names the episode the pages show."""
    at = ok(goto(app().run(), "trajectory"))
    picker = at.selectbox(key="traj_episode")
    other = next(o for o in picker.options if "paper's pick" not in o)
    picker.select(other).run()
    chosen = int(ok(at).selectbox(key="traj_episode").value)
    goto(at, "ranking")
    assert any(f"The other pages show episode {chosen} " in c.value for c in ok(at).caption), \
        [c.value for c in at.caption]


def test_one_trajectory_timeline_frame_and_step_slider(lander_assets):
    at = ok(goto(app().run(), "trajectory"))
    assert len(at.get("vega_lite_chart")) == 1
    assert len(at.get("image")) >= 1
    episodes = at.selectbox(key="traj_episode").options
    at.selectbox(key="traj_episode").set_value(at.selectbox(key="traj_episode").value).run()
    at.slider(key="traj_step").set_value(0).run()
    assert "**Step 0" in text(ok(at))
    at.slider(key="traj_critical_m").set_value(2).run()
    assert len(ok(at).dataframe[1].value) == 2
    assert episodes


def test_one_trajectory_gives_the_outcome_room_to_be_read(lander_assets):
    """Six equal columns cut Acrobot's "goal reached" to "goal re…": the outcome's column is wider."""
    at = ok(goto(app().run(), "trajectory"))
    cols = at.columns[:6]  # the first row: rank, I_tau, return, length, outcome, recorded
    labels = [c.metric[0].label for c in cols]
    weights = [c.weight for c in cols]
    assert labels[4] == "Outcome" and weights[4] == max(weights) > min(weights), (labels, weights)


def test_overview_and_one_trajectory_show_one_i_tau_for_an_episode(lander_assets, tmp_path, monkeypatch):
    """A shipped ranking (made on another machine) is what the Overview shows; One trajectory shows the
    same I_tau for the episode, not one computed here. The planted ranking's I_tau are 1.5 times the
    fresh ones, so a page that computed its own would differ."""
    import streamlit as st

    from xrl_core.agents.agent import load_agent
    from xrl_core.data.dataset import load_dataset
    from xrl_core.explain.ranking_store import bundled_ranking

    monkeypatch.setenv("XRL_CACHE_DIR", str(tmp_path / "cache"))  # no ranking cached by earlier tests
    env_id = "LunarLander-v3"
    key, payload = bundled_ranking(load_agent(lander_assets / "agent.zip", env_id),
                                   load_dataset(lander_assets / "training.parquet", env_id=env_id))
    for r in payload["rows"]:
        r["importance"] *= 1.5
    (lander_assets.parent / "rankings").mkdir(exist_ok=True)
    from xrl_core.data.shipped import entry_text

    (lander_assets.parent / "rankings" / f"{key}.json").write_text(entry_text("rankings", key, json.dumps(payload).encode()))
    st.cache_data.clear()
    try:
        at = ok(app().run())
        overview = {r["episode"]: r["I_tau"] for r in _markdown_table(at, "rank")}
        ok(goto(at, "trajectory"))
        episode = at.selectbox(key="traj_episode").value
        shown = next(m.value for m in at.metric if m.label == "I_tau")
        planted = next(r["importance"] for r in payload["rows"] if r["episode_id"] == int(episode))
        assert overview[str(episode)] == shown == ui_records.fmt_score(planted)
    finally:
        (lander_assets.parent / "rankings" / f"{key}.json").unlink()
        st.cache_data.clear()


def test_one_trajectory_unknown_episode_is_an_error(lander_assets):
    at = app()
    at.query_params["episode"] = "987654"
    at.run()
    goto(at, "trajectory")
    found = errors(at)
    assert found and "987654" in found[0] and "not in this dataset" in found[0]
    assert at.selectbox(key="traj_episode").value is not None  # falls back to the paper's pick


def test_one_trajectory_episode_that_is_not_a_number_is_an_error(lander_assets):
    at = app()
    at.query_params["episode"] = "abc"
    at.run()
    found = errors(goto(at, "ranking"))
    assert not found  # only pages with a trajectory picker read it
    found = errors(goto(at, "trajectory"))
    assert found and "not a number" in found[0]


# -- counterfactuals -------------------------------------------------------------------------------
def test_counterfactuals_at_a_critical_state(lander_assets):
    at = ok(goto(app().run(), "counterfactuals"))
    assert at.button(key="cf_generate").label == "Generate counterfactuals"
    assert not at.get("video")
    at.button(key="cf_generate").click().run()
    ok(at)
    assert len(at.get("video")) == 1
    branches = at.dataframe[0].value
    # Every other LunarLander action, 8 sampled continuations each: the training episodes were sampled.
    assert len(branches) == 3 * 8
    assert {"return", "null_return", "return_change", "length", "outcome", "compared", "interval"} <= set(branches.columns)
    assert set(branches["compared"]) <= {"worse", "no clear difference", "better"}
    assert len(at.get("vega_lite_chart")) == 3  # the clickable timeline; returns and lengths, original marked
    verdict = next(m.value for m in (*at.success, *at.warning) if "alternative action" in m.value)
    assert "played on 8 times by the sampled policy" in verdict and "the recorded episode scored" in verdict
    assert "Own action, played on" in [m.label for m in at.metric]
    assert "The agent's own action, played on (the null branch)" in text(at) and "95% interval of the mean" in text(at)
    # It stays after a rerun that does not press the button.
    at.run()
    assert len(ok(at).get("video")) == 1


def test_counterfactuals_say_which_policy_plays_and_the_toggle_switches_it(lander_assets):
    at = ok(goto(app().run(), "counterfactuals"))
    assert at.radio(key="branch_policy").value == "episode"  # the training data has checkpoints
    at.button(key="cf_generate").click().run()
    verdict = next(m.value for m in (*ok(at).success, *at.warning) if "alternative action" in m.value)
    assert "the policy that played this episode: its training checkpoint" in verdict
    assert "Branches played by checkpoint" in text(at)  # beside the video
    at.radio(key="branch_policy").set_value("final").run()
    at.button(key="cf_generate").click().run()
    verdict = next(m.value for m in (*ok(at).success, *at.warning) if "alternative action" in m.value)
    assert "played by the final agent" in verdict and "improved since" in verdict
    assert "Branches played by the final agent" in text(at)


def test_counterfactuals_offer_an_offline_report_of_what_they_show(lander_assets):
    at = ok(goto(app().run(), "counterfactuals"))
    at.button(key="cf_generate").click().run()
    buttons = [b for b in ok(at).get("download_button") if b.proto.label.startswith("Download an offline report")]
    assert len(buttons) == 1  # its HTML is made on click by xrl_core.explain.report_html, as `xrl report` makes it


def test_counterfactuals_on_data_without_checkpoints_name_the_loaded_agent(lander_assets):
    at = app().run()
    at.radio(key="dataset_source").set_value("frozen").run()
    at = ok(goto(at, "counterfactuals"))
    assert not at.get("radio") or all(r.key != "branch_policy" for r in at.radio)
    assert "names no training checkpoints" in text(at)


def test_counterfactuals_at_any_step(lander_assets):
    at = ok(goto(app().run(), "counterfactuals"))
    at.radio(key="cf_mode").set_value("any step").run()
    at.slider(key="cf_step").set_value(1).run()
    at.button(key="cf_generate").click().run()
    branches = ok(at).dataframe[0].value
    assert set(branches["step"]) == {1}


def test_counterfactuals_equal_tolerance_counts_near_ties_as_equal(lander_assets):
    at = ok(goto(app().run(), "counterfactuals"))
    assert at.number_input(key="cf_equal_tol").proto.disabled  # sampled: the interval rule, not near-ties
    at.radio(key="cf_continuation").set_value("mode").run()  # one rollout each: the near-tie rule
    at.number_input(key="cf_equal_tol").set_value(1e9).run()
    at.button(key="cf_generate").click().run()
    branches = ok(at).dataframe[0].value
    assert set(branches["compared"]) == {"equal"} and len(branches) == 3
    verdict = next(m.value for m in (*at.success, *at.warning) if "alternative action" in m.value)
    assert "one rollout each" in verdict


@pytest.mark.slow
def test_counterfactuals_at_the_top_m_critical_steps(lander_assets):
    at = ok(goto(app().run(), "counterfactuals"))
    at.radio(key="cf_scope").set_value("top-M critical steps").run()
    # 3 steps x (3 alternatives + the null branch) x 8 samples: enough for the engine to fork its workers.
    at.number_input(key="cf_top_m").set_value(3).run()
    at.button(key="cf_generate").click().run()
    ok(at)
    branches = at.dataframe[0].value
    assert len(set(branches["step"])) == 3 and len(branches) == 9 * 8
    assert at.selectbox(key="cf_video_step").options  # one video per branch step
    assert len(at.dataframe) == 2  # branches, then per-step statistics


def test_counterfactuals_with_a_stochastic_policy_and_samples(lander_assets):
    at = ok(goto(app().run(), "counterfactuals"))
    at.radio(key="cf_continuation").set_value("sampled").run()
    at.number_input(key="cf_samples").set_value(2).run()
    # 3 alternatives and the null branch, 2 continuations each
    assert [m.value for m in ok(at).metric if m.label == "Branches to play"] == ["8"]
    at.button(key="cf_generate").click().run()
    assert len(ok(at).dataframe[0].value) == 6


# -- one selection across pages, in the URL ----------------------------------------------------------
def click_chart(at: AppTest, key_prefix: str, step: int) -> AppTest:
    """What a click on the timeline sends: the chart's selection state ``step_pick`` with that step."""
    from streamlit.proto.WidgetStates_pb2 import WidgetStates

    chart = next(c for c in at.get("vega_lite_chart") if (c.key or "").startswith(key_prefix))
    states = WidgetStates()
    states.CopyFrom(at._tree.get_widget_states())
    state = states.widgets.add()
    state.id = chart.proto.id
    state.string_value = json.dumps({"selection": {"step_pick": [{"step": step}]}})
    return at._run(states)


def cf_step(at: AppTest) -> int:
    """The step the Counterfactuals page would branch from."""
    if at.radio(key="cf_mode").value == "a critical state":
        return at.selectbox(key="cf_critical").value
    return at.slider(key="cf_step").value


def test_a_deep_link_opens_its_selection_and_the_url_follows_the_widgets(lander_assets):
    names = list(RADICALS.names())
    other_metric = next(n for n in names if n != "v_goal")
    first = ok(app().run())
    at = app()
    at.query_params.update({"dataset": "frozen", "metric": other_metric})
    at.run()
    import re

    labels = ok(goto(at, "counterfactuals")).selectbox(key="cf_episode").options
    episode = int(re.search(r"episode (\d+)", labels[-1]).group(1))
    assert first  # a plain first run works too

    at = app()
    at.query_params.update({"env": "LunarLander-v3", "dataset": "frozen", "metric": other_metric,
                            "episode": str(episode), "step": "2"})
    at.switch_page("views/counterfactuals.py").run()
    ok(at)
    assert at.radio(key="dataset_source").value == "frozen"
    assert at.selectbox(key="metric").value == other_metric
    assert at.selectbox(key="cf_episode").value == episode
    assert cf_step(at) == 2
    assert at.query_params["step"] == "2" and at.query_params["episode"] == str(episode)
    # Change a widget: the URL follows.
    at.selectbox(key="metric").set_value("v_goal").run()
    assert ok(at).query_params["metric"] == "v_goal"
    at.radio(key="cf_mode").set_value("any step").run()
    at.slider(key="cf_step").set_value(1).run()
    assert ok(at).query_params["step"] == "1"
    # The same selection on another page.
    goto(at, "trajectory")
    assert ok(at).selectbox(key="traj_episode").value == episode and at.slider(key="traj_step").value == 1
    assert at.query_params["dataset"] == "frozen" and at.query_params["episode"] == str(episode)


def test_a_link_to_a_name_the_app_does_not_know_is_a_warning_not_a_traceback(lander_assets):
    at = app()
    at.query_params.update({"metric": "no_such_metric", "step": "x"})
    at.run()
    assert not at.exception and at.selectbox(key="metric").value == "v_goal"
    assert any("no_such_metric" in w.value for w in at.sidebar.warning)


def test_the_overview_links_open_the_paper_s_pick_and_another_dataset_forgets_the_episode(lander_assets):
    at = ok(goto(app().run(), "trajectory"))
    pick = at.selectbox(key="traj_episode").value
    import re

    ids = [int(re.search(r"episode (\d+)", o).group(1)) for o in at.selectbox(key="traj_episode").options]
    other = next(i for i in ids if i != pick)
    at.selectbox(key="traj_episode").set_value(other).run()
    assert ok(at).query_params["episode"] == str(other)
    goto(at, "overview")
    link = next(p for p in ok(at).get("page_link") if p.proto.label == "See its importance timeline")
    assert f"episode={pick}" in link.proto.query_string
    at.radio(key="dataset_source").set_value("frozen").run()
    assert "episode" not in ok(at).query_params and "step" not in at.query_params


def test_branch_from_here_carries_the_chosen_step(lander_assets):
    at = ok(goto(app().run(), "trajectory"))
    episode = at.selectbox(key="traj_episode").value
    at.slider(key="traj_step").set_value(3).run()
    link = next(p for p in ok(at).get("page_link") if "Branch from step 3" in p.proto.label)
    assert "step=3" in link.proto.query_string and f"episode={episode}" in link.proto.query_string
    goto(at, "counterfactuals")
    assert ok(at).selectbox(key="cf_episode").value == episode
    assert cf_step(at) == 3
    at.button(key="cf_generate").click().run()
    assert set(ok(at).dataframe[0].value["step"]) == {3}


def test_a_click_on_the_timeline_selects_the_step_on_one_trajectory(lander_assets):
    at = ok(goto(app().run(), "trajectory"))
    assert "Click the chart" in text(at)
    click_chart(at, "traj_chart_", 4)
    assert ok(at).slider(key="traj_step").value == 4
    assert at.query_params["step"] == "4"


def test_a_click_on_the_timeline_selects_the_step_on_counterfactuals(lander_assets):
    at = ok(goto(app().run(), "counterfactuals"))
    assert "Click the chart" in text(at)
    import re

    critical = {int(re.search(r"step (\d+)", o).group(1)) for o in at.selectbox(key="cf_critical").options}
    plain = next(t for t in range(50) if t not in critical)
    click_chart(at, "cf_chart_", plain)
    assert ok(at).radio(key="cf_mode").value == "any step" and at.slider(key="cf_step").value == plain
    at.button(key="cf_generate").click().run()
    assert set(ok(at).dataframe[0].value["step"]) == {plain}


def test_critical_state_labels_never_overlap():
    from xrl_core.explain import charts

    critical = [252, 253, 255, 125, 10, 254, 11, 300]
    rows = charts.critical_label_rows(critical, 320)
    gap = charts.LABEL_PX * 320 / charts.TIMELINE_WIDTH
    assert rows[252] == 0 and rows[253] == 1 and rows[255] == 2  # the three closest stack
    assert 254 not in rows  # no room left: its rule keeps a tooltip
    for a, ra in rows.items():
        for b, rb in rows.items():
            assert a == b or ra != rb or abs(a - b) >= gap


def test_no_raw_json_and_no_constant_sample_column(lander_assets):
    at = ok(app().run())
    assert not at.get("json")
    goto(at, "counterfactuals")
    at.radio(key="cf_continuation").set_value("mode").run()  # one rollout each: the sample is constant
    at.button(key="cf_generate").click().run()
    assert "sample" not in list(ok(at).dataframe[0].proto.column_order)
    assert "interval" not in list(at.dataframe[0].proto.column_order)
    # No branch of a discrete env acts like another: no "note" column of empty ("None") cells.
    assert "note" not in list(at.dataframe[0].proto.column_order)
    assert not any(v is None for v in at.dataframe[0].value.get("note", []))
    at.radio(key="dataset_source").set_value("frozen").run()
    goto(at, "ranking")
    assert "training timestep" not in list(ok(at).dataframe[0].proto.column_order)  # all "final agent"


# -- the guided demo ---------------------------------------------------------------------------------
def test_guided_demo_is_one_click_from_the_default_page(lander_assets):
    at = ok(app().run())
    at.button(key="start_guided").click().run()
    ok(at)
    assert at.title[0].value == "Why this path and not another?"
    assert len(at.get("video")) == 1
    words = text(at)
    assert "The episode we look at" in words and "the paper's rule picks" in words
    # Nothing measured passes its fidelity test here, so the moment is the counterfactual Q's, and the page says so.
    assert "most decisive moment" in words and 'No measure of "decisive" passed its fidelity test' in words
    # The headline first: how the episode ended, then the other choices against its own choice played on.
    headline = at.info[0].value
    assert headline.startswith("The agent **") and "At its most decisive moment, step" in headline, headline
    assert "over 8 continuations" in headline or "no clear difference" in headline, headline
    # Who plays the branches, in one line beside the video; the details and the metric's fidelity in expanders.
    assert "plays on by itself, 8 times per choice" in words
    labels = [e.label for e in at.expander]
    assert "Who plays the alternatives" in labels and any(lb.startswith("How far can") for lb in labels), labels
    assert "Had it chosen" in words and "Its own choice" in words and "played on 8 times" in words
    assert any("alternative action" in m.value for m in (*at.success, *at.warning))
    assert "how close the agent felt to its final outcome (the **v_goal** metric)" in words


def test_guided_demo_explains_the_chosen_metric_not_always_v_goal(lander_assets):
    """"How we measure critical" described v_goal's weighting for every metric; classic weighs nothing (R = 1)."""
    from xrl_core.explain import sentences

    assert set(RADICALS) <= set(sentences.RADICAL_STORIES)  # every built-in term has its plain words
    at = ok(app().run())
    at.selectbox(key="metric").set_value("classic").run()
    words = text(ok(goto(at, "guided")))
    assert "How we measure" in words and "how close the agent felt" not in words
    assert "no other weighting (the **classic** metric)" in words


# -- bring your own ----------------------------------------------------------------------------------
def test_bring_your_own_warns_that_an_agent_zip_runs_code(lander_assets):
    at = ok(goto(app().run(), "bring_your_own"))
    assert "run any code" in at.warning[0].value and "I trust this file" in at.warning[0].value
    assert at.checkbox(key="byo_trust").value is False
    assert at.file_uploader(key="byo_agent").allowed_type == [".zip"]
    assert at.file_uploader(key="byo_dataset").allowed_type == [".parquet", ".zip"]


def test_upload_an_agent_and_collect_a_dataset(lander_assets):
    at = ok(goto(app().run(), "bring_your_own"))
    at.file_uploader(key="byo_agent").upload("mine.zip", (lander_assets / "agent.zip").read_bytes(), "application/zip")
    at.run()
    assert any("PPO agent" in s.value for s in ok(at).success)
    at.number_input(key="byo_episodes").set_value(2).run()
    at.button(key="byo_collect").click().run()
    ok(at)
    assert at.radio(key="dataset_source").value == "own"
    assert any("Collected 2 episodes" in s.value for s in at.success)
    at = ok(goto(at, "overview"))
    assert "your own" in text(at) and "Episodes" in [m.label for m in at.metric]
    assert [m.value for m in at.metric if m.label == "Episodes"] == ["2"]


def test_upload_a_zip_that_is_not_an_agent(lander_assets):
    at = ok(goto(app().run(), "bring_your_own"))
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        zf.writestr("hello.txt", "not an agent")
    at.file_uploader(key="byo_agent").upload("fake.zip", buf.getvalue(), "application/zip")
    found = errors(at.run())
    assert found and "not a stable-baselines3 agent" in found[0]


def test_upload_an_agent_for_another_env(lander_assets, tiny_assets):
    acrobot = tiny_assets("Acrobot-v1") / "Acrobot-v1" / "agent.zip"
    at = ok(goto(app().run(), "bring_your_own"))
    at.file_uploader(key="byo_agent").upload("acrobot.zip", acrobot.read_bytes(), "application/zip")
    found = errors(at.run())
    assert found and "another env" in found[0]
    assert any("Hint" in c.value for c in at.caption)
    # The app's words: no command-line "pass ..."; the env is chosen on this page, not in the sidebar.
    assert "pass " not in found[0] and "choose the env it was trained on" in found[0]
    hint = next(c.value for c in at.caption if c.value.startswith("Hint"))
    assert "Environment of your agent and data" in hint and "sidebar" not in hint


def test_upload_a_dataset(lander_assets):
    at = ok(goto(app().run(), "bring_your_own"))
    data = (lander_assets / "frozen.parquet").read_bytes()
    at.file_uploader(key="byo_dataset").upload("frozen.parquet", data, "application/octet-stream")
    at.run()
    at.button(key="byo_use_dataset").click().run()
    ok(at)
    assert at.radio(key="dataset_source").value == "own"
    at = ok(goto(at, "ranking"))
    assert len(at.dataframe[0].value) == 4  # tiny_run's frozen episodes


@pytest.mark.parametrize("name, content, message", [
    ("data.parquet", b"\x80\x04\x95pickle bytes, never loaded", "does not look like a Parquet"),
    ("data.parquet", b"PAR1 truncated", "does not look like a Parquet"),
])
def test_upload_a_bad_dataset(lander_assets, name, content, message):
    at = ok(goto(app().run(), "bring_your_own"))
    at.file_uploader(key="byo_dataset").upload(name, content, "application/octet-stream")
    found = errors(at.run())
    assert found and message in found[0]


def test_upload_a_corrupt_parquet_dataset(lander_assets):
    data = (lander_assets / "frozen.parquet").read_bytes()
    corrupt = data[:4] + b"\0" * 64 + data[68:]
    at = ok(goto(app().run(), "bring_your_own"))
    at.file_uploader(key="byo_dataset").upload("corrupt.parquet", corrupt, "application/octet-stream")
    found = errors(at.run())
    assert found


def test_upload_a_dataset_of_another_env(lander_assets, tiny_assets):
    acrobot = tiny_assets("Acrobot-v1") / "Acrobot-v1" / "frozen.parquet"
    at = ok(goto(app().run(), "bring_your_own"))
    at.file_uploader(key="byo_dataset").upload("acrobot.parquet", acrobot.read_bytes(), "application/octet-stream")
    found = errors(at.run())
    assert found and "Acrobot-v1" in found[0] and "choose Acrobot-v1" in found[0]


# -- downloads ---------------------------------------------------------------------------------------
def test_downloads_before_and_after_counterfactuals(lander_assets):
    at = ok(goto(app().run(), "downloads"))
    labels = [b.label for b in at.get("download_button")]
    assert labels == ["Rankings (CSV)", "Rankings (JSON)"]
    goto(at, "counterfactuals")
    at.button(key="cf_generate").click().run()
    at = ok(goto(ok(at), "downloads"))
    labels = [b.label for b in at.get("download_button")]
    assert labels == ["Rankings (CSV)", "Rankings (JSON)", "Counterfactual results (CSV)",
                      "Counterfactual results (JSON)", "Video (MP4)"]


# -- the exports behind the downloads ------------------------------------------------------------------
def test_exports_are_csv_and_json_a_script_can_read(lander_assets):
    import pandas as pd

    from xrl_core.agents.agent import load_agent
    from xrl_core.counterfactuals.records import CounterfactualConfig, generate_counterfactuals
    from xrl_core.data.dataset import load_dataset

    agent = load_agent(lander_assets / "agent.zip", "LunarLander-v3")
    dataset = load_dataset(lander_assets / "training.parquet", "LunarLander-v3")
    choice = metric_choice.MetricChoice.make()
    scores = metric_choice.score_choice(metric_choice.make_scorer(agent, dataset, choice), choice)
    rows = ui_records.ranking_records(dataset, scores)
    table = pd.read_csv(io.BytesIO(exports.records_csv(rows, ui_records.RANKING_COLUMNS)))
    assert list(table.columns) == list(ui_records.RANKING_COLUMNS) and len(table) == len(dataset)
    exported = json.loads(xrl_io.to_json_bytes(exports.ranking_export(metric_choice.make_scorer(agent, dataset, choice),
                                                                       scores, 5)))
    assert exported["trajectories"][0]["rank"] == 1 and exported["metric"]["name"] == "v_goal"
    traj = dataset.by_id(rows[0]["episode_id"])
    result = generate_counterfactuals(agent, traj, CounterfactualConfig(branch_steps=(0,)))
    branch_table = pd.read_csv(io.BytesIO(exports.records_csv(ui_records.branch_records(result), ui_records.BRANCH_COLUMNS)))
    assert list(branch_table.columns) == list(ui_records.BRANCH_COLUMNS)
    # A training episode (sampled): 3 alternatives x 8 continuations, each compared by the interval rule.
    assert len(branch_table) == 3 * 8 and set(branch_table["compared"]) <= {"worse", "no clear difference", "better"}


def test_upload_checks():
    from xrl_core.foundations.errors import DatasetError, InvalidParameterError

    uploads.check_parquet_bytes("a.parquet", b"PAR1" + b"x" * 16 + b"PAR1")
    with pytest.raises(DatasetError, match="Parquet only"):
        uploads.check_parquet_bytes("a.pkl", b"PAR1" + b"x" * 16 + b"PAR1")
    with pytest.raises(InvalidParameterError, match="limit"):
        uploads.check_upload_size("big.zip", 3 * 1024 * 1024, 2)


def test_lookahead_on_a_dataset_too_large_to_rank_interactively(lander_assets, monkeypatch):
    """Not offered; a session that had chosen it falls back to tabular."""
    monkeypatch.setattr(metric_choice, "LOOKAHEAD_STEP_LIMIT", 10)
    at = app()
    at.session_state["q_estimator"] = "lookahead"
    ok(at.run())
    assert at.selectbox(key="q_estimator").value == "tabular"


@pytest.fixture(autouse=True)
def _restore_main_module():
    """AppTest installs the app as ``__main__``; put the real one back so later tests' spawned
    processes do not re-import the app."""
    import sys

    main = sys.modules.get("__main__")
    yield
    sys.modules["__main__"] = main


def test_spawned_workers_importing_the_app_do_not_build_it():
    import runpy

    namespace = runpy.run_path(APP, run_name="__mp_main__")
    assert callable(namespace["main"])  # defined, not run: no Streamlit calls outside a session


@pytest.mark.slow
def test_counterfactual_video_with_spawned_render_workers(lander_assets, monkeypatch):
    """Bigger machines render panels in spawned processes, which re-import the app as __mp_main__."""
    from xrl_core.render import panels

    monkeypatch.setattr(panels, "default_workers", lambda plan: 2)
    monkeypatch.setenv("XRL_NO_CACHE", "1")
    at = ok(goto(app().run(), "counterfactuals"))
    at.radio(key="cf_mode").set_value("any step").run()
    at.slider(key="cf_step").set_value(2).run()
    at.button(key="cf_generate").click().run()
    assert len(ok(at).get("video")) == 1


# -- continuous actions ------------------------------------------------------------------------------
@pytest.mark.slow
def test_a_continuous_action_is_named_as_taken_not_as_its_grid_point(tiny_assets, monkeypatch):
    """A recorded main throttle of 0.3 fires the lander's engine at 65%, though its nearest grid point
    [+0,+0] ("main engine off") does not: the pages name what the agent did."""
    from xrl_core.data.dataset import load_dataset
    from xrl_core.envs.spec import get_env_spec

    env_id = "LunarLanderContinuous-v3"
    root = tiny_assets(env_id)
    monkeypatch.setenv("XRL_ASSETS", str(root))
    spec = get_env_spec(env_id)
    at = app().run()
    at.selectbox(key="env").set_value(env_id).run()
    ok(goto(at, "trajectory"))
    traj = load_dataset(root / env_id / "training.parquet").by_id(int(at.selectbox(key="traj_episode").value))
    unlike = [t for t in range(traj.length)
              if not spec.same_effect(traj.actions[t], spec.env_action(spec.grid_index(traj.actions[t])))]
    assert unlike, "a sampling policy's actions should not all act like their grid points"
    t = unlike[0]
    at.slider(key="traj_step").set_value(t).run()
    shown = [m.value for m in ok(at).markdown if "The agent chose" in m.value]
    grid_name = spec.action_names[spec.grid_index(traj.actions[t])]
    assert shown and f"**{grid_name}**" not in shown[0], shown
    assert f"**{spec.taken_action_name(traj.actions[t])}**" in shown[0]
    assert "[" + ",".join(f"{v:+.2f}" for v in traj.actions[t]) + "]" in shown[0]  # the values it took


# -- widgets keep their values across pages ------------------------------------------------------------
def test_page_widgets_keep_their_values_after_a_visit_to_another_page(lander_assets):
    """Streamlit forgets a widget a run does not draw; the user's settings must survive visiting the Overview."""
    at = ok(goto(app().run(), "trajectory"))
    at.slider(key="traj_critical_m").set_value(8).run()
    goto(at, "ranking").toggle(key="ranking_top_only").set_value(True).run()
    goto(at, "counterfactuals")
    at.radio(key="cf_scope").set_value("top-M critical steps").run()
    at.number_input(key="cf_top_m").set_value(4).run()
    at.number_input(key="cf_hold").set_value(3).run()
    at.radio(key="cf_continuation").set_value("sampled").run()
    at.radio(key="branch_policy").set_value("final").run()
    goto(at, "fidelity").number_input(key="fid_episodes").set_value(30).run()
    ok(goto(at, "overview"))
    assert ok(goto(at, "trajectory")).slider(key="traj_critical_m").value == 8
    assert ok(goto(at, "ranking")).toggle(key="ranking_top_only").value is True
    ok(goto(at, "counterfactuals"))
    assert at.radio(key="cf_scope").value == "top-M critical steps"
    assert at.number_input(key="cf_top_m").value == 4
    assert at.number_input(key="cf_hold").value == 3 and at.radio(key="cf_continuation").value == "sampled"
    assert at.radio(key="branch_policy").value == "final"
    assert ok(goto(at, "fidelity")).number_input(key="fid_episodes").value == 30


def test_overview_warns_when_dq_is_zero_at_most_steps(monkeypatch):
    """The bundled frozen Acrobot data under tabular Q: dQ = 0 at 88% of the steps; the Overview says
    so, as `xrl rank` and the offline report do (read from the stored ranking, no agent loaded)."""
    monkeypatch.delenv("XRL_ASSETS", raising=False)
    at = app()
    at.query_params.update({"env": "Acrobot-v1", "dataset": "frozen"})
    warnings = [w.value for w in ok(at.run()).warning]
    assert any("dQ is 0 at 88% of the 7,833 steps" in w for w in warnings), warnings
    at = app()
    at.query_params.update({"env": "Acrobot-v1", "dataset": "training"})  # 30%: no warning
    assert not any("dQ is 0" in w.value for w in ok(at.run()).warning)


def test_every_outcome_word_reads_as_what_the_episode_did():
    """'it crashed', 'it would have fallen': every outcome an env of xrl can report (the bundled envs'
    and every OUTCOMES declaration's, both end flags) has its phrase, none falls back to quoting."""
    from xrl_core.explain import sentences
    from xrl_core.envs.spec import ENVS, OUTCOMES, _DeclaredOutcome

    words = set()
    outcome_fns = [ENVS[name].outcome for name in ENVS.names()] + [_DeclaredOutcome(d) for d in OUTCOMES.values()]
    for fn in outcome_fns:
        for terminated, truncated in ((True, False), (False, True), (False, False)):
            for last_reward in (-100.0, 0.0, 100.0):
                words.add(fn(terminated, truncated, last_reward))
    assert {"crashed", "landed", "goal reached", "fell", "time limit", "running"} <= words
    for word in words:
        assert "outcome '" not in sentences.ended(word) and "outcome '" not in sentences.ended(word, would=True), word
    assert sentences.ended("fell", would=True) == "fallen" and sentences.ended("crashed") == "crashed"
