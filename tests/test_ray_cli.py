"""`xrl explain --backend ray --ray-address` against a cluster started with `ray start --head` on
127.0.0.1: the same JSON as the local backend (but for the timing), and the cluster stopped after.

The cluster runs as Ray 2.61 makes every cluster run, with token authentication: a token made with
`ray get-auth-token --generate` (in a HOME of the test's own), handed to `ray start` and to the xrl
client through RAY_AUTH_TOKEN_PATH, as a user would on a real cluster; a client without it is refused
in one line."""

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
RAY_ENV = {"RAY_USAGE_STATS_ENABLED": "0"}  # no stats upload
AUTH_VARS = ("RAY_AUTH_MODE", "RAY_AUTH_TOKEN", "RAY_AUTH_TOKEN_PATH")  # RAY_AUTH_TOKEN would win over the path


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _ray_cli() -> str:
    path = Path(sys.executable).with_name("ray")
    return str(path) if path.exists() else (shutil.which("ray") or "ray")


def _env(cache: Path | None = None, auth: dict | None = None) -> dict:
    """This environment for a subprocess; ``auth``: the token variables (else none of the user's)."""
    env = {k: v for k, v in os.environ.items() if k not in AUTH_VARS} | RAY_ENV | (auth or {})
    if cache is not None:
        env["XRL_CACHE_DIR"] = str(cache)
        env.pop("XRL_NO_CACHE", None)
    env["PYTHONPATH"] = str(ROOT) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    return env


def _generate_token(home: Path) -> Path:
    """A new token from `ray get-auth-token --generate`, saved in ``home``/.ray/auth_token (mode 600)."""
    home.mkdir()
    made = subprocess.run([_ray_cli(), "get-auth-token", "--generate"], env=_env() | {"HOME": str(home)},
                          capture_output=True, text=True, timeout=120, check=False)
    token = home / ".ray" / "auth_token"
    assert made.returncode == 0 and token.read_text() == made.stdout, made.stderr[-2000:]
    return token


@pytest.fixture
def ray_head(tmp_path):
    """(address, the token variables a client needs) of a head started with a token of its own."""
    auth = {"RAY_AUTH_MODE": "token", "RAY_AUTH_TOKEN_PATH": str(_generate_token(tmp_path / "head-home"))}
    port = _free_port()
    started = subprocess.run(
        [_ray_cli(), "start", "--head", f"--port={port}", "--node-ip-address=127.0.0.1", "--num-cpus=2",
         "--include-dashboard=false", "--disable-usage-stats"],
        env=_env(auth=auth), capture_output=True, text=True, timeout=120, check=False)
    try:
        assert started.returncode == 0, started.stderr[-2000:]
        yield f"127.0.0.1:{port}", auth
    finally:
        subprocess.run([_ray_cli(), "stop", "--force"], env=_env(), capture_output=True, timeout=120, check=False)


def _explain(cache: Path, *extra: str, auth: dict | None = None) -> dict:
    from xrl_core.data.dataset import load_dataset

    ds = load_dataset(ROOT / "assets/LunarLander-v3/frozen.parquet", env_id="LunarLander-v3")
    shortest = min(ds.trajectories, key=lambda t: t.length)
    proc = subprocess.run(
        [sys.executable, "-m", "xrl_core.cli.main", "explain", "--env", "LunarLander-v3", "--dataset-kind", "frozen",
         "--trajectory", str(shortest.episode_id), "--branch-steps", f"0,{shortest.length // 2}", "--json", *extra],
        env=_env(cache, auth), capture_output=True, text=True, timeout=300, cwd=ROOT, check=False)
    assert proc.returncode == 0, proc.stderr[-2000:]
    out = json.loads(proc.stdout)
    assert out.pop("elapsed_s") >= 0
    return out


@pytest.mark.slow
def test_explain_on_a_ray_start_cluster_equals_the_local_backend(ray_head, tmp_path):
    # One private cache: the local run reads the agent's V and pi over the dataset that the Ray run
    # computed (the driver computes them in both, not the backend, and MKL's float32 sums can round
    # differently in another process), but plays every branch again: the branch results are removed
    # between the runs, and their file written anew is the proof that the local backend played them.
    cache = tmp_path / "cache"
    address, auth = ray_head
    ray_out = _explain(cache, "--backend", "ray", "--ray-address", address, "--with-actions", auth=auth)
    assert list((cache / "agent_outputs").glob("*.npz"))
    played = sorted((cache / "counterfactuals").iterdir())
    assert played
    shutil.rmtree(cache / "counterfactuals")
    local = _explain(cache, "--backend", "local", "--with-actions")
    assert [p.name for p in sorted((cache / "counterfactuals").iterdir())] == [p.name for p in played]
    assert ray_out["branches"] and ray_out == local, f"differs at {_differences(ray_out, local)[:8]}"


def _differences(a, b, path: str = "") -> list[str]:
    """Where two JSON values differ, as paths with both values (the assertion's message)."""
    if isinstance(a, dict) and isinstance(b, dict):
        return [d for k in sorted(set(a) | set(b), key=str) for d in _differences(a.get(k), b.get(k), f"{path}.{k}")]
    if isinstance(a, list) and isinstance(b, list) and len(a) == len(b):
        return [d for i, (x, y) in enumerate(zip(a, b)) for d in _differences(x, y, f"{path}[{i}]")]
    return [] if a == b else [f"{path}: {str(a)[:80]} != {str(b)[:80]}"]


@pytest.mark.slow
def test_a_client_without_the_clusters_token_is_refused_in_one_line(ray_head, tmp_path):
    """No token (a fresh HOME, none of the variables), or another one: one line naming the variables to set."""
    address, _ = ray_head
    argv = [sys.executable, "-m", "xrl_core.cli.main", "explain", "--env", "Acrobot-v1", "--metric", "classic",
            "--trajectory", "0", "--branch-steps", "0", "--backend", "ray", "--ray-address", address]
    (tmp_path / "client-home").mkdir()
    for auth in ({"HOME": str(tmp_path / "client-home")}, {"RAY_AUTH_TOKEN": "0123456789abcdef" * 4}):
        proc = subprocess.run(argv, env=_env(tmp_path / "cache", auth), capture_output=True, text=True, timeout=120,
                              cwd=ROOT, check=False)
        err = proc.stderr.strip()
        assert proc.returncode == 2 and "\n" not in err, err[-2000:]
        assert err.startswith(f"error: --ray-address {address}: this client could not authenticate"), err
        assert "set RAY_AUTH_TOKEN to the cluster's token, or RAY_AUTH_TOKEN_PATH" in err, err


def test_ray_stop_left_no_ray_processes():
    """Runs after the test above (same module, in order): `ray stop` ended the head's processes."""
    left = subprocess.run(["pgrep", "-f", "ray/core/src/ray/(gcs/gcs_server|raylet/raylet)"], capture_output=True,
                          text=True, check=False)
    assert left.stdout.strip() == "", f"ray processes left behind: {left.stdout}"
