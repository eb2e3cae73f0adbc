"""The "Can I trust this metric?" page through Streamlit's AppTest, on tiny real assets."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

pytest.importorskip("streamlit")
from streamlit.testing.v1 import AppTest  # noqa: E402

from xrl_core.explain import fidelity  # noqa: E402
from xrl_core.metrics import report_metrics  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
APP = str(ROOT / "dashboard" / "app.py")


@pytest.fixture
def assets(tiny_run, tmp_path, monkeypatch):
    run = tiny_run("LunarLander-v3")
    folder = tmp_path / "assets" / "LunarLander-v3"
    folder.mkdir(parents=True)
    for name in ("agent.zip", "training.parquet", "frozen.parquet", "manifest.json", "checkpoints.npz"):
        if (run.out_dir / name).exists():
            shutil.copy(run.out_dir / name, folder / name)
    monkeypatch.setenv("XRL_ASSETS", str(tmp_path / "assets"))
    monkeypatch.setenv("XRL_CACHE_DIR", str(tmp_path / "cache"))
    return folder


def _page() -> AppTest:
    at = AppTest.from_file(APP, default_timeout=120).run()
    return at.switch_page("views/fidelity.py").run()


def _ok(at: AppTest) -> AppTest:
    assert not at.exception, [e.value for e in at.exception]
    assert not at.error, [e.value for e in at.error]
    return at


def _text(at: AppTest) -> str:
    parts = [m.value for m in at.markdown] + [c.value for c in at.caption] + [t.value for t in at.title]
    for box in (at.success, at.info, at.warning, at.error):
        parts += [b.value for b in box]
    return "\n".join(parts)


def test_computes_on_demand_with_progress_then_serves_the_cache(assets):
    at = _ok(_page())
    assert at.title[0].value == "Can I trust this metric?"
    assert "Not computed yet" in _text(at) and at.button(key="fid_run")
    at.number_input(key="fid_episodes").set_value(2).run()
    at.multiselect(key="fid_metrics").set_value(["v_goal", "classic"]).run()
    import re

    # The figure before the run is a bound the run keeps (shared perturbations are played once), not an
    # "about" the progress bar's total then contradicts.
    planned = re.search(r"at most ([\d,]+) perturbed rollouts", _text(at))
    assert planned, _text(at)
    at.button(key="fid_run").click().run()
    _ok(at)
    words = _text(at)
    assert "On this data, its critical window changes the return more" in words and "computed just now" in words
    # the calibration's line is on the page, above the verdict, whatever it concludes on two episodes
    assert "power" in words
    played = re.search(r"([\d,]+) perturbed rollouts", words.split("computed just now")[0].split("episodes")[-1])
    assert played and int(played.group(1).replace(",", "")) <= int(planned.group(1).replace(",", "")), words
    table = at.dataframe[0].value
    # the sidebar's metric first, the calibration's two importances last
    assert list(table["metric"]) == ["v_goal", "classic", fidelity.REFERENCE_LABEL, fidelity.RANDOM_LABEL]
    assert {"beats random windows", "beats least-important", "StateMask score (median)", "windows that changed nothing",
            "deletion area vs position-matched", "deletion area vs random", "top-k successes", "chance",
            "oracle"} <= set(table.columns)
    assert len(at.get("vega_lite_chart")) == 2  # deletion curves and worse-rate bars
    at.run()  # a rerun finds the stored result: no button, no rollouts
    assert "computed before (cached)" in _text(_ok(at)) and not [b for b in at.button if b.key == "fid_run"]


def test_shipped_results_for_the_bundled_data_load_without_computing(assets):
    from xrl_core.agents.agent import load_agent
    from xrl_core.data.dataset import load_dataset

    agent = load_agent(assets / "agent.zip", "LunarLander-v3")
    ds = load_dataset(assets / "training.parquet", env_id="LunarLander-v3")
    small = fidelity.FidelityConfig(episodes=2, top_k=2, top_m=1, n_boot=50, tests=("window",), reference="none")
    result = fidelity.run_fidelity(agent, ds, "v_goal", small, workers=1)
    # Stored under the key of the page's default settings, as the docs generator stores them.
    key = fidelity.result_key(agent.sha256, ds.content_key(), [m.label for m in report_metrics()],
                              fidelity.FidelityConfig(), fidelity.default_policy_choice(ds))
    fidelity.store_result(result, key, assets.parent / "fidelity")
    at = _ok(_page())
    assert "shipped with the bundled data" in _text(at) and "On this data, its critical window" in _text(at)
    assert "power was not measured" in _text(at)  # a result without a reference says so
    assert not [b for b in at.button if b.key == "fid_run"]
