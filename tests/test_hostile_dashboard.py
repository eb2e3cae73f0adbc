"""Issue 30: hostile URL query parameters on every page of the dashboard.

A generator: value classes (wrong types, huge ints, NaN, unicode, 10,000 characters, nested brackets,
metric and Q parameters spelled into the metric) x every URL parameter the app reads (and some it does
not), on every page of dashboard/pages.py. No exception box, and every error box is one short line.
The fast part opens each page once with every parameter hostile at once, and each value class on the
pages that read episode and step; every (parameter, value) pair on a page in turn is @slow (the full
product with XRL_HOSTILE_FULL=1).
"""

from __future__ import annotations

import re

import pytest

pytest.importorskip("streamlit")
from streamlit.testing.v1 import AppTest  # noqa: E402

from dashboard.pages import PAGES  # noqa: E402
from tests.test_dashboard import APP, TIMEOUT  # noqa: E402

VALUES = {
    "wrong_type": "[1, 2]",
    "float": "2.5",
    "negative": "-1",
    "huge_int": str(2 ** 200),
    "int64_edge": str(2 ** 63),
    "nan": "nan",
    "inf": "-inf",
    "unicode": "é☃\u202e\u0000𝔁",
    "long": "x" * 10_000,
    "brackets": "[" * 5000 + "]" * 5000,
    "json": '{"a": {"b": [1, {"c": null}]}}',
    "metric_params": "v_norm:v_min=5,v_max=1",
    "metric_params_nan": "v_goal:eps=nan",
    "q_params": "v_goal@rollout:horizon=1e309",
    "empty": "",
}
PARAMS = ("env", "dataset", "metric", "episode", "step", "q_estimator", "q", "v_min", "page")
MAX_ERROR = 400


@pytest.fixture
def lander_assets(tiny_assets, monkeypatch, tmp_path):
    root = tiny_assets("LunarLander-v3")
    monkeypatch.setenv("XRL_ASSETS", str(root))
    monkeypatch.setenv("XRL_CACHE_DIR", str(tmp_path / "cache"))
    return root / "LunarLander-v3"


def _check(at: AppTest, what: str) -> None:
    assert not at.exception, (what, [e.value[:300] for e in at.exception])
    for e in at.error:
        message = re.sub(r"\\(.)", r"\1", e.value)
        assert "\n" not in message.strip() and len(message) <= MAX_ERROR, (what, message[:500])
        assert "Traceback" not in message, (what, message[:300])


def _open(page: str, params: dict[str, str]) -> AppTest:
    at = AppTest.from_file(APP, default_timeout=TIMEOUT)
    at.query_params.update(params)
    at.run()
    _check(at, f"first run {params.keys()}")
    if page != "overview":
        at.switch_page(PAGES[page]).run()
    return at


@pytest.mark.parametrize("page", list(PAGES))
def test_every_page_with_every_parameter_hostile(lander_assets, page):
    params = {p: VALUES[k] for p, k in zip(PARAMS, ("unicode", "long", "metric_params", "huge_int", "nan", "json",
                                                      "brackets", "inf", "wrong_type"))}
    _check(_open(page, params), page)


@pytest.mark.parametrize("value", list(VALUES))
def test_each_value_class_as_episode_and_step(lander_assets, value):
    at = _open("trajectory", {"episode": VALUES[value], "step": VALUES[value]})
    _check(at, value)


@pytest.mark.parametrize("value", ["long", "brackets", "metric_params", "q_params", "unicode"])
@pytest.mark.parametrize("param", ["env", "dataset", "metric"])
def test_each_value_class_as_a_choice(lander_assets, param, value):
    _check(_open("overview", {param: VALUES[value]}), f"{param}={value}")


def _covering() -> list[tuple[str, str, str]]:
    """Every (parameter, value class) pair once, on pages taken in turn (so every page meets every
    parameter), in 135 runs instead of the whole 1,350 (about 30 minutes; XRL_HOSTILE_FULL=1 runs those)."""
    import os

    pages = list(PAGES)
    pairs = [(param, value) for param in PARAMS for value in VALUES]
    if os.environ.get("XRL_HOSTILE_FULL") == "1":
        return [(page, param, value) for page in pages for param, value in pairs]
    return [(pages[i % len(pages)], param, value) for i, (param, value) in enumerate(pairs)]


@pytest.mark.slow
@pytest.mark.parametrize("page,param,value", _covering())
def test_the_whole_product(lander_assets, page, param, value):
    _check(_open(page, {param: VALUES[value]}), f"{page} {param}={value}")
