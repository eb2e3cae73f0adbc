"""The "Across training" page (AppTest): the returns over training, one moment replayed by checkpoints."""

from __future__ import annotations

import pytest

pytest.importorskip("streamlit")

from tests.test_dashboard import app, goto, lander_assets, ok, text  # noqa: E402,F401  (fixtures)


def test_the_page_replays_a_moment_with_the_chosen_checkpoints(lander_assets):
    at = ok(goto(ok(app().run()), "training"))
    assert at.title[0].value == "Across training"
    assert len(at.get("arrow_vega_lite_chart")) >= 1 or at.get("vega_lite_chart")  # the returns over training
    picker = at.multiselect(key="training_checkpoints")
    assert picker.value, "a default strip of checkpoints"
    first = picker.options[0]
    picker.set_value([first]).run()
    at.button(key="training_run").click().run()
    ok(at)
    words = text(at)
    assert "over training" in words  # the sentence: changed or not
    assert len(at.get("video")) == 1
    table = at.dataframe[0].value
    assert list(table["policy"])[-1] == "final agent" and len(table) == 2
    assert any(c.startswith("Q ") for c in table.columns)


def test_data_without_checkpoints_says_why_there_is_nothing_to_show(lander_assets):
    at = ok(app().run())
    at.radio(key="dataset_source").set_value("frozen").run()
    at = ok(goto(at, "training"))
    assert any("names no training checkpoints" in i.value for i in at.info)
