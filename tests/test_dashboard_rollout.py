"""The dashboard offers the rollout Q-estimator with its cost shown first (dashboard/rollout_gate.py).

Above a few seconds nothing is played until the user starts it; above the limit it is refused with a
hint; once started it plays with a progress bar and the pages rank with it. On tiny real assets
(conftest.tiny_run), as the other dashboard tests.
"""

from __future__ import annotations

from pathlib import Path

import pytest

pytest.importorskip("streamlit")
from streamlit.testing.v1 import AppTest  # noqa: E402

APP = str(Path(__file__).resolve().parent.parent / "dashboard" / "app.py")


@pytest.fixture
def lander_assets(tiny_assets, monkeypatch, tmp_path):
    monkeypatch.setenv("XRL_ASSETS", str(tiny_assets("LunarLander-v3")))
    monkeypatch.setenv("XRL_CACHE_DIR", str(tmp_path / "cache"))  # no rollout Q cached by another test


def _rollout(horizon: int | None = None) -> AppTest:
    at = AppTest.from_file(APP, default_timeout=180).run()
    assert "rollout" in at.selectbox(key="q_estimator").options
    at.selectbox(key="q_estimator").set_value("rollout").run()
    if horizon is not None:
        at.number_input(key="q.rollout.horizon").set_value(horizon).run()
    assert not at.exception, [e.value for e in at.exception]
    return at


def _ranked(at: AppTest) -> bool:
    return any(m.value.startswith("| rank | episode | I_tau |") for m in at.markdown)


def test_the_estimate_is_shown_and_nothing_plays_until_the_user_starts_it(lander_assets, monkeypatch):
    import dashboard.rollout_gate as gate
    from xrl_core.metrics.rollout_q import RolloutQ

    monkeypatch.setattr(gate, "CONFIRM_S", 0.0)  # any cost asks first
    played = []
    real = RolloutQ.q_trajectories
    monkeypatch.setattr(RolloutQ, "q_trajectories", lambda self, trajs, progress=None: played.append(len(trajs))
                        or real(self, trajs, progress))
    at = _rollout(horizon=1)
    info = " ".join(i.value for i in at.info)
    assert "rollout Q-estimator plays" in info and "env steps" in info and "about" in info
    assert at.button(key="rollout_start").label.startswith("Compute the rollout Q (about")
    assert not played and not _ranked(at)
    at.button(key="rollout_start").click().run()
    assert not at.exception, [e.value for e in at.exception]
    assert not at.error, [e.value for e in at.error]
    assert played and _ranked(at)
    assert any("Rollout Q computed" in s.label for s in at.status)
    at.number_input(key="top_k").set_value(3).run()  # a rerun: read from disk, not asked again
    assert not at.exception and _ranked(at) and not [b for b in at.button if b.key == "rollout_start"]


def test_a_cost_above_the_limit_is_refused_with_a_hint(lander_assets, monkeypatch):
    import dashboard.rollout_gate as gate

    monkeypatch.setattr(gate, "LIMIT_S", 1e-6)
    at = _rollout()
    assert any("too long to run here" in e.value for e in at.error)
    assert any("Lower its horizon" in c.value for c in at.caption)
    assert not _ranked(at)
