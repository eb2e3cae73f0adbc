"""The executors: the local one (order, progress, errors, the start-method policy), bad backend input,
and the Ray backend on a real local cluster giving the local backend's results bit for bit."""

from __future__ import annotations

import importlib.util
import json
import socket
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

from xrl_core.engines import executors as ex
from xrl_core.foundations.errors import (
    ClusterError,
    InvalidParameterError,
    MissingDependencyError,
    ReplayMismatchError,
)

ROOT = Path(__file__).resolve().parents[1]
HAS_RAY = importlib.util.find_spec("ray") is not None
needs_ray = pytest.mark.skipif(not HAS_RAY, reason="Ray is not installed (pip install 'xrl[ray]'); CI installs it")


def _square_task(shared, task, report):
    """A task: ``shared`` plus each number squared, reporting after each."""
    out = []
    for j, x in enumerate(task):
        if x < 0:
            raise InvalidParameterError(f"negative input {x}; give numbers >= 0")
        out.append(shared + x * x)
        report(j + 1)
    return out


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# -- local ------------------------------------------------------------------------------------
@pytest.mark.parametrize("workers,method", [(1, None), (2, "fork"), (2, "forkserver")])
def test_local_map_keeps_order_adds_up_progress_and_reraises(workers, method):
    tasks = [[1, 2], [3], [4, 5, 6], [7]]
    seen = []
    out = ex.LocalExecutor(workers, method).map(_square_task, tasks, shared=10, sizes=[len(t) for t in tasks],
                                                progress=lambda d, n: seen.append((d, n)))
    assert out == [[11, 14], [19], [26, 35, 46], [59]]
    assert seen[-1] == (7, 7) and all(n == 7 for _, n in seen) and len(seen) == 7
    with pytest.raises(InvalidParameterError, match="negative input -3; give numbers >= 0"):
        ex.LocalExecutor(workers, method).map(_square_task, [[1], [-3], [2]], shared=0)


def test_the_start_method_forks_only_from_a_single_threaded_main_thread():
    assert threading.active_count() == 1  # pytest itself: the CLI's situation
    assert ex.start_method() == "fork"
    seen = []
    t = threading.Thread(target=lambda: seen.append(ex.start_method()))  # the dashboard: a script thread
    t.start()
    t.join()
    assert seen == ["forkserver"]
    stop = threading.Event()
    other = threading.Thread(target=stop.wait)  # any second thread, even an idle one
    other.start()
    try:
        assert ex.start_method() == "forkserver"
    finally:
        stop.set()
        other.join()


def test_the_cli_progress_bar_leaves_the_process_single_threaded():
    from xrl_core.cli.common import progress_bar

    with progress_bar(3, "x", quiet=False) as update:
        update(1)
        assert threading.active_count() == 1 and ex.start_method() == "fork"


def test_one_worker_default_everywhere():
    from xrl_core.metrics import lookahead_pool
    from xrl_core.engines.jobs import default_workers

    assert default_workers() == ex.default_workers() == max(1, min(2, __import__("os").cpu_count() or 1))
    assert ex.LocalExecutor().workers == ex.default_workers()
    assert "default_workers" in lookahead_pool.fork_branches.__code__.co_names


def test_branches_run_from_a_server_thread_equal_the_inline_ones(lander):
    """The dashboard's case: worker processes from a forkserver (the agent is pickled to them), same branches."""
    from xrl_core.engines.spec import BranchSpec
    from xrl_core.engines.jobs import run_branches

    agent, dataset = lander
    traj = min(dataset.trajectories, key=lambda t: t.length)
    specs = [BranchSpec.hold(t, k) for t in range(0, traj.length, max(1, traj.length // 5)) for k in (1, 3)]
    inline = run_branches(agent, traj, specs, workers=1)
    got = {}
    t = threading.Thread(target=lambda: got.update(out=run_branches(agent, traj, specs, workers=2)))
    t.start()
    t.join(timeout=120)
    _same_rollouts(got["out"], inline)


# -- bad backend input ----------------------------------------------------------------------------
def test_backend_ray_without_ray_names_the_extra(monkeypatch, capsys):
    from xrl_core.cli.main import main

    monkeypatch.setitem(sys.modules, "ray", None)  # import ray -> ImportError
    with pytest.raises(MissingDependencyError, match=r"pip install 'xrl\[ray\]'"):
        ex.make_executor("ray")
    code = main(["explain", "--env", "LunarLander-v3", "--trajectory", "3", "--branch-steps", "0", "--backend", "ray"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and err.count("\n") == 0 and "pip install 'xrl[ray]'" in err


@pytest.mark.timeout(30)
@pytest.mark.parametrize("address,error", [("127.0.0.1:{free}", ClusterError), ("nohost", InvalidParameterError),
                                           ("ray://10.0.0.1:10001", InvalidParameterError)])
def test_an_unreachable_or_malformed_ray_address_fails_at_once_in_one_line(address, error, capsys):
    from xrl_core.cli.main import main

    address = address.format(free=_free_port())
    with pytest.raises(error, match="--ray-address"):
        ex.make_executor("ray", ray_address=address)
    code = main(["rank", "--env", "LunarLander-v3", "--backend", "ray", "--ray-address", address])
    err = capsys.readouterr().err.strip()
    assert code == 2 and err.startswith("error: --ray-address") and "\n" not in err


@pytest.mark.timeout(30)
@pytest.mark.parametrize("reply", [None, b"HTTP/1.1 400 Bad Request\r\n\r\n"])
def test_a_port_that_is_no_ray_head_fails_in_seconds(reply):
    """A port that accepts and stays silent (ray.init would wait two minutes), or answers in another protocol."""
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(4)
    held = []

    def serve():
        try:
            conn, _ = srv.accept()
        except OSError:
            return
        held.append(conn)
        if reply is not None:
            conn.recv(64)
            conn.sendall(reply)

    t = threading.Thread(target=serve, daemon=True)
    t.start()
    try:
        with pytest.raises(ClusterError, match="--ray-address 127.0.0.1"):
            ex.check_reachable(f"127.0.0.1:{srv.getsockname()[1]}", timeout=2.0)
    finally:
        srv.close()
        t.join(timeout=5)
        for c in held:
            c.close()


@needs_ray
@pytest.mark.parametrize("client_mode", [None, "disabled"])
def test_a_cluster_token_this_client_lacks_is_one_line_naming_the_variables(client_mode, monkeypatch, capsys):
    """Ray 2.61 runs every cluster with token auth; its refusal (a paragraph) becomes one line that says
    which variables to set; a local cluster with an unusable RAY_AUTH_TOKEN_PATH likewise. No cluster is started:
    ray.init is replaced by one that raises Ray's error; the real refusal is in tests/test_ray_cli.py."""
    from xrl_core.cli.main import main

    ray = ex.import_ray()
    if not hasattr(ray.exceptions, "AuthenticationError"):
        pytest.skip("this Ray (< 2.52) has no token authentication")
    refusal = ("Token authentication is enabled on this client, but it has no token or the cluster has token"
               " authentication disabled. To connect to a cluster with token authentication, run ...")

    def init(*args, **kwargs):
        raise ray.exceptions.AuthenticationError(refusal)

    monkeypatch.setattr(ray, "is_initialized", lambda: False)
    monkeypatch.setattr(ray, "init", init)
    monkeypatch.setattr(ex, "check_reachable", lambda address: None)
    monkeypatch.delenv("RAY_AUTH_MODE", raising=False)
    if client_mode:
        monkeypatch.setenv("RAY_AUTH_MODE", client_mode)
    with pytest.raises(ClusterError) as caught:
        ex.make_executor("ray", ray_address="10.0.0.5:6379")
    msg = str(caught.value)
    assert msg.startswith("--ray-address 10.0.0.5:6379: this client could not authenticate to the Ray cluster"
                          " (Token authentication is enabled on this client, but it has no token"), msg
    assert "\n" not in msg and "To connect to" not in msg
    assert "set RAY_AUTH_TOKEN to the cluster's token, or RAY_AUTH_TOKEN_PATH to a file holding it" in msg
    assert ("this client has RAY_AUTH_MODE=disabled: unset it" in msg) == (client_mode == "disabled")
    code = main(["rank", "--env", "LunarLander-v3", "--backend", "ray", "--ray-address", "10.0.0.5:6379"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and err == f"error: {msg}"
    with pytest.raises(ClusterError, match=r"^--backend ray: Ray found no usable authentication token \(Token .*"
                                           r" point RAY_AUTH_TOKEN_PATH at a file holding a token, or unset it"):
        ex.make_executor("ray")


def test_ray_address_without_the_ray_backend_is_refused():
    with pytest.raises(InvalidParameterError, match="--ray-address needs --backend ray"):
        ex.make_executor("local", ray_address="127.0.0.1:6379")
    with pytest.raises(InvalidParameterError, match="local, ray"):
        ex.make_executor("spark")
    with pytest.raises(InvalidParameterError, match="drop --workers"):
        ex.make_executor("ray", workers=2)


# -- Ray: the same results as local ---------------------------------------------------------------
@pytest.fixture(scope="module")
def ray_executor():
    if not HAS_RAY:
        pytest.skip("Ray is not installed (pip install 'xrl[ray]'); CI installs it")
    ray = ex.import_ray()
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])  # the workers cannot import this test module
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        yield ex.RayExecutor()  # joins the cluster above
    finally:
        ray.shutdown()


@pytest.fixture(scope="module")
def lander():
    from xrl_core.agents.agent import load_agent
    from xrl_core.data.dataset import load_dataset

    agent = load_agent(ROOT / "assets/LunarLander-v3/agent.zip", "LunarLander-v3")
    dataset = load_dataset(ROOT / "assets/LunarLander-v3/frozen.parquet", env_id="LunarLander-v3")
    return agent, dataset


def _same_rollouts(a, b) -> None:
    assert len(a) == len(b)
    for x, y in zip(a, b):
        assert x.spec == y.spec and (x.terminated, x.truncated) == (y.terminated, y.truncated)
        for f in ("actions", "rewards", "observations"):
            np.testing.assert_array_equal(getattr(x, f), getattr(y, f))


@needs_ray
@pytest.mark.slow
def test_ray_map_keeps_order_and_reraises_the_tasks_error(ray_executor):
    seen = []
    tasks = [[1, 2], [3], [4, 5, 6]]
    assert ray_executor.map(_square_task, tasks, shared=1, sizes=[2, 1, 3], progress=lambda d, n: seen.append((d, n))) \
        == [[2, 5], [10], [17, 26, 37]]
    assert seen[-1] == (6, 6) and len(seen) == 3
    with pytest.raises(InvalidParameterError, match="negative input -1; give numbers >= 0"):
        ray_executor.map(_square_task, [[1], [-1]], shared=0)


@needs_ray
@pytest.mark.slow
def test_ray_branches_and_fidelity_equal_the_local_ones_bit_for_bit(ray_executor, lander):
    from xrl_core.explain.fidelity import FidelityConfig, run_fidelity
    from xrl_core.engines.spec import BranchSpec
    from xrl_core.engines.jobs import run_branches

    agent, dataset = lander
    traj = min(dataset.trajectories, key=lambda t: t.length)
    specs = [BranchSpec.hold(t, k, 2, s) for t in range(0, traj.length, max(1, traj.length // 6)) for k in (0, 2)
             for s in range(2)]
    local = run_branches(agent, traj, specs, stochastic=True, seed=3, workers=2)
    _same_rollouts(run_branches(agent, traj, specs, stochastic=True, seed=3, executor=ray_executor), local)

    config = FidelityConfig(frac=0.1, episodes=2, seed=1, top_k=2, top_m=2, tests=("window", "worse_rate"))
    a = run_fidelity(agent, dataset, "v_goal", config, workers=2).to_dict()
    b = run_fidelity(agent, dataset, "v_goal", config, executor=ray_executor).to_dict()
    for d in (a, b):
        d.pop("elapsed_s", None)
    assert a == b


@needs_ray
@pytest.mark.slow
def test_ray_draws_and_lookahead_equal_the_local_ones(ray_executor, lander):
    from _metrics_fakes import real_prefix

    from xrl_core.metrics import Scorer, make_q_estimator
    from xrl_core.metrics.intervals import bootstrap_intervals

    agent, dataset = lander
    scorer = Scorer(agent, dataset)
    a = bootstrap_intervals(scorer, ["v_goal", "classic"], k=3, draws=5, seed=2)
    b = bootstrap_intervals(scorer, ["v_goal", "classic"], k=3, draws=5, seed=2, executor=ray_executor)
    assert a.values == b.values and len(a.values["v_goal"]["success_count"]) == 5

    traj = real_prefix("LunarLander-v3", 10)
    est = make_q_estimator("lookahead", {"route": "fork"}).fit(agent)
    local = est._branch_all(traj)
    est.executor = ray_executor
    remote = est._branch_all(traj)
    for x, y in zip(local, remote):
        np.testing.assert_array_equal(x, y)

    bad = real_prefix("LunarLander-v3", 10)
    bad.observations[6] += 1.0  # the recorded observation no longer matches the replay
    with pytest.raises(ReplayMismatchError, match="different observation"):
        est._branch_all(bad)


@needs_ray
@pytest.mark.slow
def test_rank_with_lookahead_and_reproduce_draws_on_ray_print_the_local_json(ray_executor, tmp_path, monkeypatch,
                                                                             capsys):
    from xrl_core.cli.main import main
    from xrl_core.data.dataset import load_dataset, save_dataset
    from xrl_core.metrics.intervals import subset_dataset

    monkeypatch.setenv("XRL_NO_CACHE", "1")  # the second backend computes too
    ds = load_dataset(ROOT / "assets/Acrobot-v1/frozen.parquet", env_id="Acrobot-v1")
    shortest = sorted(range(len(ds)), key=lambda i: ds.trajectories[i].length)[:6]
    small = save_dataset(subset_dataset(ds, shortest), tmp_path / "small.parquet")
    commands = [
        ["rank", "--env", "Acrobot-v1", "--dataset", str(small), "--q-estimator", "lookahead", "--draws", "4",
         "--pick-from", "2", "--json"],
        ["reproduce", "--env", "Acrobot-v1", "--dataset", str(small), "--draws", "4", "--top", "2", "--json",
         "--no-write"],
        ["rank", "--env", "Acrobot-v1", "--dataset", str(small), "--q-estimator", "lookahead", "--stream",
         "--chunk-episodes", "4", "--pick-from", "2", "--json"],
    ]
    for argv in commands:
        outs = []
        for backend in ("local", "ray"):
            assert main([*argv, "--backend", backend]) == 0
            outs.append(json.loads(capsys.readouterr().out))
        for out in outs:
            out.pop("seconds", None)
        assert outs[0] == outs[1], argv[0]


def test_streamed_ranking_on_ray_checks_the_file_and_the_address_before_any_work(tmp_path, capsys):
    from xrl_core.cli.main import main

    bad = tmp_path / "bad.parquet"
    bad.write_bytes(b"PAR1 not really")
    code = main(["rank", "--env", "LunarLander-v3", "--stream", "--q-estimator", "lookahead", "--backend", "ray",
                 "--dataset", str(bad)])
    err = capsys.readouterr().err.strip()
    assert code == 2 and "\n" not in err and "bad.parquet" in err
    code = main(["rank", "--env", "LunarLander-v3", "--stream", "--q-estimator", "lookahead", "--backend", "ray",
                 "--ray-address", "127.0.0.1:1"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and err.startswith("error: --ray-address") and "\n" not in err

def test_the_cli_progress_bar_puts_a_space_between_count_and_unit(capsys):
    from xrl_core.cli.common import progress_bar

    with progress_bar(None, "branching", unit="branch") as update:  # tqdm wrote "0branch" here
        update(3)
    err = capsys.readouterr().err
    assert "3 branch [" in err and "0branch" not in err and "3branch" not in err
