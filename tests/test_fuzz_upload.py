"""Hostile uploads on Bring your own (AppTest): refused with an error box, never a traceback, no code run.

Agents: zips whose pickles would write a marker file, broken zips, another env's agent. Datasets:
every broken or edited Parquet file of the CLI fuzz suite. Names: markdown and HTML injection, path
parts. Every error names the file as uploaded, never the server's temp path, and shows names escaped.
"""

from __future__ import annotations

import io
import re
import zipfile
from pathlib import Path

import pytest

pytest.importorskip("streamlit")
from _evil import bad_datasets, evil_weights_zip, evil_zip, rewrite_zip  # noqa: E402
from streamlit.testing.v1 import AppTest  # noqa: E402

from xrl_core.data.assets import bundled  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
APP = str(ROOT / "dashboard" / "app.py")
LL = "LunarLander-v3"


@pytest.fixture(scope="module")
def hostile(tmp_path_factory):
    root = tmp_path_factory.mktemp("uploads")
    marker = root / "pwned"
    agent = bundled(LL).agent
    zips = {
        "evil_observation_space": evil_zip(agent, root / "e1.zip", marker),
        "evil_policy_class": evil_zip(agent, root / "e2.zip", marker, "policy_class"),
        "evil_last_obs": evil_zip(agent, root / "e3.zip", marker, "_last_obs"),
        "evil_weights": evil_weights_zip(agent, root / "e4.zip", marker),
        "no_data": rewrite_zip(agent, root / "nodata.zip", lambda d: d.clear()),
    }
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        zf.writestr("data", "[1, 2, 3]")
    zips_bytes = {name: p.read_bytes() for name, p in zips.items()}
    zips_bytes.update({
        "data_is_a_list": buf.getvalue(), "garbage": b"PK\x03\x04" + b"\0" * 40, "text": b"not a zip",
        "empty": b"", "acrobot_agent": bundled("Acrobot-v1").agent.read_bytes(),
    })
    (root / "ds").mkdir()
    datasets = {name: p.read_bytes() for name, p in bad_datasets(bundled(LL).dataset("frozen"), root / "ds",
                                                                  continuous=False).items()}
    datasets["acrobot_dataset"] = bundled("Acrobot-v1").dataset("frozen").read_bytes()
    datasets["pickle_named_parquet"] = b"\x80\x04\x95pickle"
    return {"marker": marker, "zips": zips_bytes, "datasets": datasets}


def _byo() -> AppTest:
    at = AppTest.from_file(APP, default_timeout=120).run()
    at.switch_page("views/bring_your_own.py").run()
    assert not at.exception
    return at


def _shown(at: AppTest) -> str:
    """The markdown source of what the page shows; an escaped ``\\[`` or ``\\<`` renders as itself."""
    return "\n".join(e.value for e in (*at.error, *at.success, *at.markdown, *at.caption, *at.info))


def _check_refused(at: AppTest, marker: Path, name: str) -> None:
    assert not at.exception, [e.value for e in at.exception]
    assert at.error, "no error shown"
    assert not marker.exists(), "code from the uploaded file ran"
    shown = _shown(at)
    assert "xrl-dashboard-" not in shown, "an error shows the server's temp path"
    assert "Traceback" not in shown


AGENT_NAMES = ["agent.zip", "[click me](http://evil.example).zip", "<img src=x onerror=alert(1)>.zip",
               "../../../etc/agent.zip", "$x^2$.zip"]


@pytest.mark.parametrize("kind", ["evil_observation_space", "evil_policy_class", "evil_last_obs", "evil_weights",
                                  "no_data", "data_is_a_list", "garbage", "text", "empty", "acrobot_agent"])
def test_hostile_agent_uploads(hostile, kind):
    at = _byo()
    at.file_uploader(key="byo_agent").upload("agent.zip", hostile["zips"][kind], "application/zip")
    at.run()
    _check_refused(at, hostile["marker"], "agent.zip")
    if kind.startswith("evil") and kind != "evil_weights":
        assert any("I trust this file" in re.sub(r"\\(.)", r"\1", e.value) for e in at.error)


@pytest.mark.parametrize("name", AGENT_NAMES)
def test_agent_names_are_escaped_and_shown_instead_of_paths(hostile, name):
    at = _byo()
    at.file_uploader(key="byo_agent").upload(name, hostile["zips"]["evil_observation_space"], "application/zip")
    at.run()
    _check_refused(at, hostile["marker"], name)
    shown = _shown(at)
    assert not re.search(r"(?<!\\)\]\(http|(?<!\\)<img", shown) and "../" not in shown
    base = name.rsplit("/", 1)[-1]
    assert re.sub(r"\\(.)", r"\1", at.error[0].value).count(base) >= 1  # the uploaded name, readable


@pytest.mark.parametrize("kind", ["nan_observation", "inf_observation", "huge_observation", "nan_reward",
                                  "inf_reward", "no_rows", "negative_seed", "out_of_range_action", "metadata_list",
                                  "metadata_not_json", "metadata_future", "metadata_obs_dim_text", "garbage", "empty",
                                  "pickle", "acrobot_dataset", "pickle_named_parquet"])
def test_hostile_dataset_uploads(hostile, kind):
    at = _byo()
    at.file_uploader(key="byo_dataset").upload("data.parquet", hostile["datasets"][kind], "application/octet-stream")
    at.run()
    _check_refused(at, hostile["marker"], "data.parquet")
    assert any("data.parquet" in re.sub(r"\\(.)", r"\1", e.value) for e in at.error)


@pytest.mark.parametrize("name", ["[x](http://evil.example).parquet", "<b>bold</b>.parquet", "a/b/../c.parquet"])
def test_dataset_names_are_escaped(hostile, name):
    at = _byo()
    at.file_uploader(key="byo_dataset").upload(name, hostile["datasets"]["nan_observation"], "application/octet-stream")
    at.run()
    _check_refused(at, hostile["marker"], name)
    shown = _shown(at)
    assert not re.search(r"(?<!\\)\]\(http|(?<!\\)<b>", shown)


def test_trusting_a_file_runs_sb3s_loader(hostile, tmp_path):
    """The opt-in is real: ticked, the marker zip does run (so unticked, the tests above mean something)."""
    at = _byo()
    assert at.checkbox(key="byo_trust").value is False
    at.checkbox(key="byo_trust").check().run()
    at.file_uploader(key="byo_agent").upload("mine.zip", hostile["zips"]["evil_last_obs"], "application/zip")
    at.run()
    assert not at.exception
    assert hostile["marker"].exists()
    hostile["marker"].unlink()


def test_a_good_agent_loads_restricted(hostile):
    at = _byo()
    at.file_uploader(key="byo_agent").upload("[mine].zip", bundled(LL).agent.read_bytes(), "application/zip")
    at.run()
    assert not at.exception and not at.error
    assert any("PPO agent" in s.value and "\\[mine\\]" in s.value for s in at.success)


def test_an_agent_over_the_limit_is_refused_before_reading():
    from dashboard.session import AGENT_UPLOAD_LIMIT_MB

    at = _byo()
    at.file_uploader(key="byo_agent").upload("big.zip", b"\0" * (AGENT_UPLOAD_LIMIT_MB * 1024 * 1024 + 1),
                                             "application/zip")
    at.run()
    assert not at.exception and at.error and "limit" in at.error[0].value


def test_streamlit_enforces_the_upload_limit_itself():
    """server.maxUploadSize bounds every request body before the app reads it: it is the largest kind's limit."""
    import tomllib

    from dashboard.session import AGENT_UPLOAD_LIMIT_MB, DATASET_UPLOAD_LIMIT_MB

    config = tomllib.loads((ROOT / ".streamlit" / "config.toml").read_text())
    assert config["server"]["maxUploadSize"] == max(AGENT_UPLOAD_LIMIT_MB, DATASET_UPLOAD_LIMIT_MB)
