"""The "Across training" page's agreement figures (AppTest): on demand behind a button, for a metric that reads
the policy; a metric that reads only the critic is told why there is nothing to compare."""

from __future__ import annotations

import pytest

pytest.importorskip("streamlit")

from tests.test_dashboard import app, goto, lander_assets, ok, text  # noqa: E402,F401  (fixtures)


def test_the_agreement_of_the_chosen_checkpoints_with_the_final_agent(lander_assets):
    at = ok(app().run())
    at.selectbox(key="metric").set_value("entropy").run()
    at = ok(goto(ok(at), "training"))
    assert "Does the explanation hold across training?" in text(at)
    picker = at.multiselect(key="training_checkpoints")
    chosen = sorted(picker.value)[:2]  # ids (the options are their labels)
    picker.set_value(chosen).run()
    assert not at.get("dataframe"), "nothing is computed before the button"
    at.button(key="training_agreement_run").click().run()
    ok(at)
    assert any(s.value.startswith("Against the final agent, checkpoint") for s in at.success)
    vs_final = at.dataframe[0].value  # against the final agent (then the consecutive ones)
    assert len(vs_final) == 2 and list(vs_final["checkpoint"]) == [f"checkpoint {c}" for c in chosen]
    for _, row in vs_final.iterrows():
        assert -1 <= row["Spearman 95% low"] <= row["Spearman"] <= row["Spearman 95% high"] <= 1
        assert 0 <= row["critical 95% low"] <= row["critical steps agree"] <= row["critical 95% high"] <= 1
    assert "Chance:" in text(at)
    # kept for the session: a rerun shows the figures without pressing again
    at.run()
    assert ok(at).dataframe[0].value.equals(vs_final)


def test_a_metric_that_reads_only_the_critic_says_why_there_is_nothing_to_compare(lander_assets):
    at = ok(goto(ok(app().run()), "training"))  # the default metric, v_goal with the tabular Q
    assert any("reads only the critic" in i.value for i in at.info)
    assert not [b for b in at.button if b.key == "training_agreement_run"]
