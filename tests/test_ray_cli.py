"""`xrl explain --backend ray --ray-address` against a cluster started with `ray start --head` on
127.0.0.1: the same JSON as the local backend (but for the timing), and the cluster stopped after."""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("ray", reason="Ray is not installed (pip install 'xrl[ray]'); CI installs it")

ROOT = Path(__file__).resolve().parents[1]
RAY_ENV = {"RAY_USAGE_STATS_ENABLED": "0", "XRL_NO_CACHE": "1"}  # no stats upload; every run computes


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _ray_cli() -> str:
    path = Path(sys.executable).with_name("ray")
    return str(path) if path.exists() else (shutil.which("ray") or "ray")


def _env() -> dict:
    # XRL_NO_CACHE: both backends compute their branches, so the comparison is of the two backends and not of
    # whatever the session's shared disk cache already holds for this trajectory.
    env = {**os.environ, **RAY_ENV, "XRL_NO_CACHE": "1"}
    env["PYTHONPATH"] = str(ROOT) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    return env


@pytest.fixture
def ray_head():
    port = _free_port()
    started = subprocess.run(
        [_ray_cli(), "start", "--head", f"--port={port}", "--node-ip-address=127.0.0.1", "--num-cpus=2",
         "--include-dashboard=false", "--disable-usage-stats"],
        env=_env(), capture_output=True, text=True, timeout=120, check=False)
    try:
        assert started.returncode == 0, started.stderr[-2000:]
        yield f"127.0.0.1:{port}"
    finally:
        subprocess.run([_ray_cli(), "stop", "--force"], env=_env(), capture_output=True, timeout=120, check=False)


def _explain(*extra: str) -> dict:
    from xrl_core.dataset import load_dataset

    ds = load_dataset(ROOT / "assets/LunarLander-v3/frozen.parquet", env_id="LunarLander-v3")
    shortest = min(ds.trajectories, key=lambda t: t.length)
    proc = subprocess.run(
        [sys.executable, "-m", "xrl_core.cli.main", "explain", "--env", "LunarLander-v3", "--dataset-kind", "frozen",
         "--trajectory", str(shortest.episode_id), "--branch-steps", f"0,{shortest.length // 2}", "--json", *extra],
        env=_env(), capture_output=True, text=True, timeout=300, cwd=ROOT, check=False)
    assert proc.returncode == 0, proc.stderr[-2000:]
    out = json.loads(proc.stdout)
    assert out.pop("elapsed_s") >= 0
    return out


@pytest.mark.slow
def test_explain_on_a_ray_start_cluster_equals_the_local_backend(ray_head):
    ray_out = _explain("--backend", "ray", "--ray-address", ray_head, "--with-actions")
    local = _explain("--backend", "local", "--with-actions")
    assert ray_out["branches"] and ray_out == local, f"differs at {_differences(ray_out, local)[:8]}"


def _differences(a, b, path: str = "") -> list[str]:
    """Where two JSON values differ, as paths with both values (the assertion's message)."""
    if isinstance(a, dict) and isinstance(b, dict):
        return [d for k in sorted(set(a) | set(b), key=str) for d in _differences(a.get(k), b.get(k), f"{path}.{k}")]
    if isinstance(a, list) and isinstance(b, list) and len(a) == len(b):
        return [d for i, (x, y) in enumerate(zip(a, b)) for d in _differences(x, y, f"{path}[{i}]")]
    return [] if a == b else [f"{path}: {str(a)[:80]} != {str(b)[:80]}"]


def test_ray_stop_left_no_ray_processes():
    """Runs after the test above (same module, in order): `ray stop` ended the head's processes."""
    left = subprocess.run(["pgrep", "-f", "ray/core/src/ray/(gcs/gcs_server|raylet/raylet)"], capture_output=True,
                          text=True, check=False)
    assert left.stdout.strip() == "", f"ray processes left behind: {left.stdout}"
