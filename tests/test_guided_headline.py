"""The guided demo's headline on hand-made comparisons: it says only what the verdict rule says."""

from types import SimpleNamespace

import pytest

from xrl_core.explain import sentences
from xrl_core.envs.spec import get_env_spec

SPEC = get_env_spec("LunarLander-v3")


def comparison(name, diff, compared, rule="interval", low=None, high=None, samples=8):
    return {"step": 7, "action_name": name, "return_change": diff, "compared": compared, "rule": rule,
            "low": low, "high": high, "samples": samples, "null_return": 200.0}


def result(*comparisons):
    return SimpleNamespace(original={"outcome": "landed", "return": 231.4, "length": 300},
                           comparisons_at=lambda step: [c for c in comparisons if c["step"] == step])


def test_sampled_names_the_clearest_alternative_with_its_interval_and_counts():
    r = result(comparison("fire main engine", -40.0, "worse", low=-55.0, high=-25.0),
               comparison("fire left engine", -3.0, "equal", low=-9.0, high=3.0),
               comparison("do nothing", 12.0, "better", low=2.0, high=22.0))
    line = sentences.decisive_headline(r, SPEC, 7)
    assert line.startswith("The agent **landed** (a score of 231 in 300 steps).")
    assert ("forcing **fire main engine** instead ended 40 points lower than its own choice, on average over 8"
            " continuations (95% 25 to 55)") in line
    assert "of the 3 other choices, 1 clearly lower, 1 clearly higher, 1 no clear difference." in line


def test_a_higher_alternative_keeps_its_interval_the_right_way_round():
    line = sentences.decisive_headline(result(comparison("do nothing", 12.0, "better", low=2.0, high=22.0)), SPEC, 7)
    assert "ended 12 points higher than its own choice, on average over 8 continuations (95% 2 to 22)." in line


def test_no_clear_difference_is_said_so_never_worse():
    r = result(comparison("fire main engine", -30.0, "equal", low=-70.0, high=10.0),
               comparison("do nothing", -2.0, "equal", low=-5.0, high=1.0))
    line = sentences.decisive_headline(r, SPEC, 7)
    assert "none of the 2 other choices made a clear difference" in line
    assert "lower" not in line and "worse" not in line


@pytest.mark.parametrize("compared,word", [("worse", "lower"), ("better", "higher")])
def test_one_rollout_says_so(compared, word):
    diff = -5.0 if compared == "worse" else 5.0
    r = result(comparison("fire main engine", diff, compared, rule="near-tie", samples=1),
               comparison("do nothing", 0.0, "equal", rule="near-tie", samples=1))
    line = sentences.decisive_headline(r, SPEC, 7)
    assert f"instead ended 5 points {word} than its own choice (one rollout each)" in line
    assert f"1 {word}, 1 about the same" in line and "clearly" not in line


def test_a_single_alternative_is_not_counted_as_of_one():
    line = sentences.decisive_headline(result(comparison("push right", -9.0, "worse", low=-12.0, high=-6.0)), SPEC, 7)
    assert "of the 1" not in line and "forcing **push right**" in line


def test_a_plugin_metric_gets_its_plain_words_from_its_declaration():
    """A radical term added by a plugin crashed the guided demo ('Registry' object has no attribute 'get')."""
    import numpy as np

    from xrl_core.metrics.radical import RADICALS, RadicalTerm, register_radical

    name = "test_plugin_surprise"
    register_radical(RadicalTerm(name, lambda q_t: np.ones(len(q_t)), ("q_t",), title="Surprise",
                                 formula="1 + surprise"))
    try:
        line = sentences.radical_story(name, "**surprise**")
        assert "R(s,a) = 1 + surprise" in line and "**surprise**" in line
        assert RADICALS.get("no such term") is None
    finally:  # other tests enumerate the registry's built-in terms
        RADICALS._entries.pop(name, None)
