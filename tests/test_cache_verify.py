"""Every cache verifies its entries: a corrupted one is recomputed, never served and never fatal.

Covers the generic JSON and file entries, then each real cache: counterfactual results, rankings,
rendered PNG / GIF / MP4, the agent's V and pi per dataset; the keys (every column that changes a
result); orphan temp files of killed writers; the dashboard's upload folders.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from xrl_core.foundations import cache
from xrl_core.foundations.cache import cached_file, cached_json, content_key

# -- corruptions ------------------------------------------------------------------------------------------


def _truncate(p: Path) -> None:
    p.write_bytes(p.read_bytes()[: max(1, p.stat().st_size // 2)])


def _flip(p: Path) -> None:
    b = bytearray(p.read_bytes())
    b[len(b) * 2 // 3] ^= 0x55
    p.write_bytes(bytes(b))


def _replace(text: bytes):
    return lambda p: p.write_bytes(text)


def _envelope_of(payload: bytes):
    """A well-formed header with the right checksum over a payload of the wrong shape."""

    def corrupt(p: Path) -> None:
        head = json.loads(p.read_bytes().partition(b"\n")[0])
        import hashlib

        head.update(sha256=hashlib.sha256(payload).hexdigest(), size=len(payload))
        p.write_bytes(json.dumps(head).encode() + b"\n" + payload)

    return corrupt


JSON_CORRUPTIONS = {
    "truncated": _truncate, "flipped_byte": _flip, "empty_object": _replace(b"{}"), "list": _replace(b"[1,2]"),
    "empty_file": _replace(b""), "garbage": _replace(b"\x00\xff garbage"), "null": _replace(b"null"),
    "old_format_raw_json": _replace(b'{"rows": []}'), "checksummed_empty_object": _envelope_of(b"{}"),
    "checksummed_list": _envelope_of(b"[1, 2]"),
}


@pytest.fixture
def isolated_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("XRL_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.delenv("XRL_NO_CACHE", raising=False)
    return tmp_path / "cache"


@pytest.mark.parametrize("corrupt", JSON_CORRUPTIONS.values(), ids=JSON_CORRUPTIONS.keys())
def test_a_corrupted_json_entry_is_recomputed(isolated_cache, corrupt):
    calls = []

    def compute():
        calls.append(1)
        return {"answer": 42, "rows": [1, 2, 3]}

    def valid(v):
        return isinstance(v, dict) and "answer" in v

    key = content_key("test")
    assert cached_json("ns", key, compute, validate=valid)["answer"] == 42
    assert cached_json("ns", key, compute, validate=valid)["answer"] == 42 and len(calls) == 1
    corrupt(isolated_cache / "ns" / f"{key}.json")
    assert cached_json("ns", key, compute, validate=valid) == {"answer": 42, "rows": [1, 2, 3]}
    assert len(calls) == 2
    assert cached_json("ns", key, compute, validate=valid)["answer"] == 42 and len(calls) == 2  # healed


def test_an_entry_under_another_key_is_not_served(isolated_cache):
    a, b = content_key("a"), content_key("b")
    cached_json("ns", a, lambda: {"v": "a"})
    (isolated_cache / "ns" / f"{a}.json").replace(isolated_cache / "ns" / f"{b}.json")
    assert cached_json("ns", b, lambda: {"v": "b"}) == {"v": "b"}


FILE_CORRUPTIONS = {
    "truncated": _truncate, "flipped_byte": _flip, "empty": _replace(b""),
    "no_sidecar": lambda p: Path(str(p) + ".meta.json").unlink(),
    "garbage_sidecar": lambda p: Path(str(p) + ".meta.json").write_text("[1,2]"),
    "sidecar_of_other_content": lambda p: p.write_bytes(b"\x89PNG\r\n\x1a\n" + b"x" * 10 + b"IEND\xaeB`\x82"),
}


@pytest.mark.parametrize("corrupt", FILE_CORRUPTIONS.values(), ids=FILE_CORRUPTIONS.keys())
def test_a_corrupted_file_entry_is_recomputed(isolated_cache, corrupt):
    from PIL import Image

    calls = []

    def produce(tmp: Path) -> None:
        calls.append(1)
        Image.fromarray(np.full((8, 8, 3), 200, np.uint8)).save(tmp, format="PNG")

    key = content_key("img")
    good = cached_file("ns", key, ".png", produce).read_bytes()
    cached_file("ns", key, ".png", produce)
    assert len(calls) == 1
    corrupt(isolated_cache / "ns" / f"{key}.png")
    assert cached_file("ns", key, ".png", produce).read_bytes() == good and len(calls) == 2
    cached_file("ns", key, ".png", produce)
    assert len(calls) == 2


# -- the real caches --------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def lander():
    from xrl_core.agents.agent import load_agent
    from xrl_core.data.assets import bundled
    from xrl_core.data.dataset import load_dataset

    b = bundled("LunarLander-v3")
    return load_agent(b.agent, "LunarLander-v3"), load_dataset(b.dataset("frozen"), "LunarLander-v3")


@pytest.mark.parametrize("corrupt", JSON_CORRUPTIONS.values(), ids=JSON_CORRUPTIONS.keys())
def test_counterfactual_cache(isolated_cache, lander, corrupt):
    from xrl_core.counterfactuals.records import CounterfactualConfig, cached_counterfactuals

    agent, ds = lander
    traj = ds.trajectories[0]
    config = CounterfactualConfig(branch_steps=(0,), alternatives=(1,))
    first = cached_counterfactuals(agent, traj, config, workers=1)
    (entry,) = (isolated_cache / "counterfactuals").glob("*.json")
    corrupt(entry)
    again = cached_counterfactuals(agent, traj, config, workers=1)  # recomputed, not an error
    assert again.to_dict(with_actions=True)["branches"] == first.to_dict(with_actions=True)["branches"]
    assert cached_counterfactuals(agent, traj, config, workers=1).summary == first.summary


def test_counterfactual_key_covers_the_whole_trajectory(lander):
    import dataclasses

    from xrl_core.counterfactuals.records import CounterfactualConfig, result_cache_key

    agent, ds = lander
    traj = ds.trajectories[0]
    config = CounterfactualConfig(branch_steps=(0,))
    key = result_cache_key(agent, traj, config, None, None)
    late_obs = traj.observations.copy()
    late_obs[-1, 0] += 0.5
    rewards = traj.rewards.copy()
    rewards[-1] += 1.0
    for changed in (dataclasses.replace(traj, observations=late_obs), dataclasses.replace(traj, rewards=rewards),
                    dataclasses.replace(traj, terminated=not traj.terminated),
                    dataclasses.replace(traj, truncated=not traj.truncated)):
        assert result_cache_key(agent, changed, config, None, None) != key
    # Extensible: further parts join the key (another module adds the policy this way).
    assert result_cache_key(agent, traj, config, None, None, policy="checkpoint-3") != key


def test_dataset_content_key_covers_rewards_flags_and_all_observations(lander):
    import dataclasses

    from xrl_core.data.dataset import Dataset

    _, ds = lander
    base = ds.content_key()
    t = ds.trajectories[3]
    rewards = t.rewards.copy()
    rewards[5] += 0.25
    obs = t.observations.copy()
    obs[-1, 2] += 0.1
    for changed in (dataclasses.replace(t, rewards=rewards), dataclasses.replace(t, observations=obs),
                    dataclasses.replace(t, terminated=not t.terminated), dataclasses.replace(t, truncated=not t.truncated),
                    dataclasses.replace(t, collected_at_timestep=t.collected_at_timestep + 1)):
        trajs = list(ds.trajectories)
        trajs[3] = changed
        assert Dataset(env_id=ds.env_id, trajectories=trajs).content_key() != base


@pytest.mark.parametrize("corrupt", JSON_CORRUPTIONS.values(), ids=JSON_CORRUPTIONS.keys())
def test_ranking_cache(isolated_cache, corrupt):
    from xrl_core.explain import ranking_store

    payload = {"rows": [{"episode_id": 1, "rank": 1, "importance": 0.5, "return": 10.0, "length": 3, "success": True,
                         "collected_at_timestep": -1}], "record": {}}
    key = content_key("ranking-test")
    calls = []

    def compute():
        calls.append(1)
        return payload

    ranking_store.cached_ranking(key, compute)
    corrupt(isolated_cache / "rankings" / f"{key}.json")
    assert ranking_store.stored_ranking(key) is None  # a corrupt entry is not a ranking
    assert ranking_store.cached_ranking(key, compute) == payload and len(calls) == 2
    assert ranking_store.stored_ranking(key) == payload


@pytest.mark.parametrize("fmt", ["png", "gif", "mp4"])
@pytest.mark.parametrize("corruption", ["truncated", "flipped_byte", "empty", "no_sidecar"])
def test_render_cache(isolated_cache, lander, tmp_path, fmt, corruption):
    from xrl_core.render import compose_grid_video, frame_png
    from xrl_core.render.paths import RenderPath

    _, ds = lander
    traj = ds.trajectories[0]

    def render(out):
        if fmt == "png":
            return frame_png("LunarLander-v3", traj, 2, out, scale=0.3)
        short = RenderPath("original", traj.seed, traj.actions[:12], traj.rewards[:12], False, False)
        return compose_grid_video("LunarLander-v3", [short], 4, out, fps=10, panel_scale=0.2, lead_in=2)

    fresh = Path(render(tmp_path / f"a.{fmt}")).read_bytes()
    entries = [p for p in (isolated_cache / "render").glob(f"*.{fmt}")]
    assert len(entries) == 1
    FILE_CORRUPTIONS[corruption](entries[0])
    again = Path(render(tmp_path / f"b.{fmt}")).read_bytes()
    assert again == fresh  # the corrupted entry was not copied out
    assert entries[0].read_bytes() == fresh  # and was made again


@pytest.mark.parametrize("corruption", ["truncated", "flipped_byte", "empty", "no_sidecar"])
def test_agent_outputs_cache(isolated_cache, lander, corruption):
    from xrl_core.metrics.agent_outputs import compute_agent_outputs

    agent, ds = lander
    trajs = ds.trajectories[:3]
    first = compute_agent_outputs(agent, trajs, cache_key="k-test")
    (entry,) = (isolated_cache / "agent_outputs").glob("*.npz")
    FILE_CORRUPTIONS[corruption](entry)
    again = compute_agent_outputs(agent, trajs, cache_key="k-test")
    assert np.array_equal(again.values, first.values) and np.array_equal(again.probs, first.probs)


# -- temp files of killed writers ---------------------------------------------------------------------------
def _dead_pid() -> int:
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def test_orphan_temp_files_are_removed_by_the_next_write(tmp_path):
    from xrl_core.foundations.io import atomic_write_text

    orphan = tmp_path / f".result.{_dead_pid()}.abcd1234.tmp.json"
    orphan.write_text("half")
    live = tmp_path / f".result.{os.getpid()}.efgh5678.tmp.json"
    live.write_text("being written")
    atomic_write_text(tmp_path / "result.json", "{}")
    assert not orphan.exists() and live.exists()
    assert (tmp_path / "result.json").read_text() == "{}"


def test_a_writer_killed_mid_write_leaves_nothing_after_the_next_run(tmp_path):
    script = (
        "import sys, time\n"
        "from xrl_core.foundations.io import atomic_path\n"
        "with atomic_path(sys.argv[1]) as tmp:\n"
        "    tmp.write_text('partial')\n"
        "    print('ready', flush=True)\n"
        "    time.sleep(60)\n"
    )
    target = tmp_path / "out.json"
    proc = subprocess.Popen([sys.executable, "-c", script, str(target)], stdout=subprocess.PIPE, text=True,
                            env={**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parent.parent)})
    assert proc.stdout.readline().strip() == "ready"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    temps = list(tmp_path.glob(".out.*.tmp*"))
    assert temps and not target.exists()  # kill -9: no partial target, but an orphan temp
    from xrl_core.foundations.io import atomic_write_text

    atomic_write_text(target, "whole")
    assert not list(tmp_path.glob(".out.*.tmp*")) and target.read_text() == "whole"


def test_the_cache_sweeps_orphans_once_per_process(tmp_path, monkeypatch):
    root = tmp_path / "c"
    (root / "render").mkdir(parents=True)
    orphan = root / "render" / f".abc.{_dead_pid()}.abcd1234.tmp.gif"
    orphan.write_bytes(b"GIF8")
    monkeypatch.setenv("XRL_CACHE_DIR", str(root))
    monkeypatch.setattr(cache, "_SWEPT", set())
    cache.cache_dir()
    assert not orphan.exists()


# -- the dashboard's upload folders ---------------------------------------------------------------------------
def test_upload_folders_of_ended_sessions_are_removed(tmp_path):
    pytest.importorskip("streamlit")
    from dashboard.session import UPLOAD_DIR_PREFIX, remove_ended_session_dirs

    old = tmp_path / f"{UPLOAD_DIR_PREFIX}old"
    new = tmp_path / f"{UPLOAD_DIR_PREFIX}new"
    other = tmp_path / "someone-elses"
    for d in (old, new, other):
        d.mkdir()
        (d / "x.zip").write_bytes(b"x")
    (old / ".session").write_text("gone-session")
    day_ago = time.time() - 2 * 86400
    os.utime(old, (day_ago, day_ago))
    os.utime(other, (day_ago, day_ago))
    removed = remove_ended_session_dirs(str(tmp_path))
    assert removed == [str(old)] and new.exists() and other.exists()
