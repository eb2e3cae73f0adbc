"""The guided demo's bundles (xrl_core.explain.demo): keyed by every input, served only when verified, shipped current,
and `xrl warm` stores one a dashboard then serves."""

from __future__ import annotations

import json
import shutil

import pytest

from xrl_core.explain import demo
from xrl_core.data.assets import bundled
from xrl_core.cli.main import main
from xrl_core.data.dataset import read_episode_facts
from xrl_core.envs.spec import ENVS
from xrl_core.foundations.io import content_sha256
from xrl_core.explain.metric_choice import MetricChoice


def default_key(env_id: str, policy: str = "episode", top_k: int = 5, choice: MetricChoice | None = None) -> str:
    b = bundled(env_id)
    path = b.dataset("training")
    meta = read_episode_facts(path, env_id).metadata
    return demo.demo_key(content_sha256(b.agent), content_sha256(path), demo.checkpoints_sha256(path, meta),
                         (choice or MetricChoice.make()).to_dict(), policy, top_k)


@pytest.mark.parametrize("env_id", ENVS.names())
def test_every_bundled_dataset_ships_its_current_demo(env_id):
    """The dashboard's default selection finds a verified bundle: it was built from these very files (a
    rebuilt agent or dataset changes the key, and this fails until `python assets/build.py --demo`)."""
    found = demo.stored_demo(default_key(env_id))
    assert found is not None, f"no current demo bundle for {env_id}: run python assets/build.py --demo"
    payload, video = found
    assert payload["env_id"] == env_id and video.stat().st_size > 1000
    result = demo.result_of(payload)
    assert result.branch_steps == [payload["critical_step"]] and result.nulls  # compared with the null branch


def test_the_key_covers_every_input():
    base = dict(agent_sha256="a" * 64, dataset_sha256="d" * 64, checkpoints="c" * 64,
                choice=MetricChoice.make().to_dict(), policy="episode", top_k=5)
    key = demo.demo_key(**base)
    changes = {"agent_sha256": "b" * 64, "dataset_sha256": "e" * 64, "checkpoints": None,
               "choice": MetricChoice.make(metric="classic").to_dict(), "policy": "final", "top_k": 6}
    for field, value in changes.items():
        assert demo.demo_key(**{**base, field: value}) != key, field


@pytest.fixture
def stored(tmp_path, monkeypatch):
    """A copy of a shipped bundle in an empty cache, the shipped copies hidden (an empty assets/demo)."""
    cache = tmp_path / "cache"
    monkeypatch.setenv("XRL_CACHE_DIR", str(cache))
    key = default_key("Acrobot-v1")
    source = demo.shipped_dir() / f"{key}.json"
    folder = cache / demo.NAMESPACE
    folder.mkdir(parents=True)
    for suffix in (".json", ".mp4"):
        shutil.copy(source.with_suffix(suffix), folder / f"{key}{suffix}")
    monkeypatch.setattr(demo, "shipped_dir", lambda: tmp_path / "no-shipped")
    return key, folder / f"{key}.json"


def test_a_verified_bundle_is_served(stored):
    key, entry = stored
    payload, video = demo.stored_demo(key)
    assert video == entry.with_suffix(".mp4") and payload["critical_step"] >= 0


def _edit_payload(entry, change):
    head, _, body = entry.read_bytes().partition(b"\n")
    payload = json.loads(body)
    change(payload)
    entry.write_bytes(head + b"\n" + json.dumps(payload).encode())


@pytest.mark.parametrize("forgery", ["verdict", "branch return", "video byte", "video gone", "other key",
                                     "torn entry", "re-signed, other video"])
def test_a_forged_or_torn_bundle_is_never_served(stored, forgery):
    """Each way a stored bundle can be wrong: an edited sentence or branch, a changed or missing video, an
    entry written for another key, a torn file, or a header recomputed over a payload naming another video."""
    key, entry = stored
    video = entry.with_suffix(".mp4")
    if forgery == "verdict":
        _edit_payload(entry, lambda p: p["result"].update(verdict="forged"))
    elif forgery == "branch return":
        _edit_payload(entry, lambda p: p["result"]["branches"][0]["rewards"].__setitem__(0, 1e6))
    elif forgery == "video byte":
        data = bytearray(video.read_bytes())
        data[len(data) // 2] ^= 1
        video.write_bytes(bytes(data))
    elif forgery == "video gone":
        video.unlink()
    elif forgery == "other key":  # a valid bundle, copied under the key of another selection
        key = "0" * 32
        shutil.copy(entry, entry.with_name(f"{key}.json"))
        shutil.copy(video, video.with_name(f"{key}.mp4"))
    elif forgery == "torn entry":
        entry.write_bytes(entry.read_bytes()[: entry.stat().st_size // 2])
    elif forgery == "re-signed, other video":
        from xrl_core.foundations.cache import write_json_entry

        head, _, body = entry.read_bytes().partition(b"\n")
        payload = json.loads(body)
        payload["video_sha256"] = "0" * 64
        write_json_entry(entry, demo.NAMESPACE, key, payload)
    assert demo.stored_demo(key) is None


def test_a_shipped_bundle_that_fails_a_check_is_ignored_not_deleted(tmp_path, monkeypatch):
    monkeypatch.setenv("XRL_CACHE_DIR", str(tmp_path / "cache"))
    key = default_key("Acrobot-v1")
    shipped = tmp_path / "shipped"
    shipped.mkdir()
    source = demo.shipped_dir() / f"{key}.json"
    for suffix in (".json", ".mp4"):
        shutil.copy(source.with_suffix(suffix), shipped / f"{key}{suffix}")
    monkeypatch.setattr(demo, "shipped_dir", lambda: shipped)
    assert demo.stored_demo(key) is not None
    _edit_payload(shipped / f"{key}.json", lambda p: p.update(critical_step=0))
    assert demo.stored_demo(key) is None and (shipped / f"{key}.json").exists()


def test_warm_stores_a_bundle_the_dashboard_key_finds(tmp_path, monkeypatch, capsys):
    """`xrl warm` on the bundled Acrobot data: the bundle under the dashboard's key for the final agent."""
    monkeypatch.setenv("XRL_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.setattr(demo, "shipped_dir", lambda: tmp_path / "no-shipped")
    key = default_key("Acrobot-v1", policy="final", top_k=3)
    assert demo.stored_demo(key) is None
    assert main(["warm", "--env", "Acrobot-v1", "--policy", "final", "--top", "3"]) == 0
    assert "ranking and guided demo stored" in capsys.readouterr().err
    payload, _ = demo.stored_demo(key)
    assert payload["policy"] == "final" and payload["top_k"] == 3


def test_warm_without_a_cache_is_one_line(monkeypatch, capsys):
    monkeypatch.setenv("XRL_NO_CACHE", "1")
    assert main(["warm", "--env", "Acrobot-v1"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "XRL_NO_CACHE" in err and err.count("\n") == 1


@pytest.mark.parametrize("kind,rule", [("faithful", "metric"), ("partly", "metric"), ("no_power", "counterfactual"),
                                       ("unclear", "counterfactual"), ("unfaithful", "counterfactual"),
                                       (None, "counterfactual")])
def test_the_moment_is_the_metrics_only_where_it_passes_its_fidelity_test(monkeypatch, kind, rule):
    """The rule on known answers: a passing metric keeps its critical step (3); otherwise the step of the
    largest counterfactual ΔQ (7; the earlier of two equal ones), under the branches' own continuation."""
    import numpy as np

    from xrl_core.metrics import rollout_q

    seen = {}

    def fake(agent, dataset, trajs, params=None, policy=None, progress=None):
        seen.update(params)
        return {trajs[0].episode_id: np.array([0.0, 1.0, 2.0, 5.0, 1.0, 0.0, 2.0, 9.0, 9.0, 1.0])}

    monkeypatch.setattr(demo, "rollout_importance", fake)  # where choose_moment looks it up
    traj = type("T", (), {"episode_id": 4})()
    trust = None if kind is None else {"kind": kind}
    moment = demo.choose_moment(None, None, traj, 3, trust, None, samples=8)
    assert moment["rule"] == rule and moment["metric_step"] == 3
    assert moment["step"] == (3 if rule == "metric" else 7)
    if rule == "counterfactual":
        assert seen == {"horizon": 50, "samples": 8}
