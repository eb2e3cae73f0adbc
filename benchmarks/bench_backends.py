"""The local backend against Ray (a local cluster on this machine): the same explain and fidelity work.

Workloads, on the bundled LunarLander-v3 agent and frozen dataset (no caches):

- explain: the counterfactual branches of one episode (every ``--stride``-th step, every other
  action, played to the end), as ``xrl explain --branch-steps`` runs them;
- fidelity: the window test of ``v_goal`` over ``--episodes`` episodes (critical, random and
  least-important windows, each randomized and played on);
- lookahead: the lookahead Q-estimator's one-step branches (every action from every step, by the
  fork route) of the same episode as explain.

Each workload runs on the local executor (``--workers`` processes, default: one per core, at
most two) and on a Ray cluster started here with ``ray.init(num_cpus=cores)`` (its start-up is
timed apart), twice on each, cold and warm: a cold run also loads the env code and, on Ray, starts
the worker processes, which import torch. The results of both backends are compared field by field (they
must be identical). Wall time and branch env steps per second are reported with the machine's
load (``uptime``). Needs ``pip install 'xrl[ray]'``.

Usage: python benchmarks/bench_backends.py [--stride N] [--episodes N] [--workers N] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
os.environ["XRL_NO_CACHE"] = "1"  # every run computes

from xrl_core.agents.agent import load_agent  # noqa: E402
from xrl_core.data.assets import bundled  # noqa: E402
from xrl_core.counterfactuals.records import CounterfactualConfig, generate_counterfactuals  # noqa: E402
from xrl_core.data.dataset import load_dataset  # noqa: E402
from xrl_core.engines.executors import LocalExecutor, RayExecutor, import_ray  # noqa: E402
from xrl_core.explain.fidelity import FidelityConfig, run_fidelity  # noqa: E402
from xrl_core.metrics import Scorer  # noqa: E402

ENV_ID = "LunarLander-v3"


def _uptime() -> str:
    try:
        return subprocess.run(["uptime"], capture_output=True, text=True, timeout=5, check=False).stdout.strip()
    except OSError:
        return ""


def _explain(agent, traj, stride: int, executor) -> tuple[dict, float, int]:
    steps = tuple(range(0, traj.length, stride))
    t0 = time.perf_counter()
    res = generate_counterfactuals(agent, traj, CounterfactualConfig(branch_steps=steps, stochastic=False), executor=executor)
    wall = time.perf_counter() - t0
    d = res.to_dict(with_actions=True)
    d.pop("elapsed_s", None)
    return d, wall, sum(len(b.actions) - b.step for b in res.branches)


def _fidelity(agent, ds, scorer, episodes: int, executor) -> tuple[dict, float, int]:
    t0 = time.perf_counter()
    res = run_fidelity(agent, ds, "v_goal", FidelityConfig(episodes=episodes, tests=("window",)), scorer=scorer,
                       executor=executor)
    wall = time.perf_counter() - t0
    d = res.to_dict()
    d.pop("elapsed_s", None)
    return d, wall, res.env_steps


def _lookahead(agent, traj, executor) -> tuple[list, float, int]:
    import numpy as np

    from xrl_core.metrics import make_q_estimator

    est = make_q_estimator("lookahead", {"route": "fork"}).fit(agent)
    est.executor = executor
    v_t = agent.values(np.array(traj.observations))
    t0 = time.perf_counter()
    q = est.q_trajectory(traj, v_t)
    wall = time.perf_counter() - t0
    return q.tolist(), wall, traj.length * (agent.spec.n_actions - 1)


def _noop_task(shared, task, report):
    return task


def _task_overhead(executor, shared, n: int = 200) -> dict:
    """Wall time per task of ``n`` tasks that do nothing, with ``shared`` (the agent) shipped once."""
    executor.map(_noop_task, list(range(8)), shared=shared)  # workers started
    t0 = time.perf_counter()
    executor.map(_noop_task, list(range(n)), shared=shared)
    return {"tasks": n, "ms_per_task": round(1000 * (time.perf_counter() - t0) / n, 2)}


def _row(label: str, wall: float, steps: int) -> dict:
    return {"backend": label, "wall_s": round(wall, 2), "branch_env_steps": steps,
            "branch_steps_per_s": round(steps / wall, 1) if wall > 0 else None}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--stride", type=int, default=4, help="explain: branch every N-th step (default 4)")
    p.add_argument("--episodes", type=int, default=20, help="fidelity: episodes (default 20)")
    p.add_argument("--workers", type=int, default=None, help="local processes (default: one per core, at most 2)")
    p.add_argument("--json", action="store_true")
    args = p.parse_args()

    import_ray()  # names the extra to install when Ray is missing
    b = bundled(ENV_ID)
    agent = load_agent(b.agent, ENV_ID)
    ds = load_dataset(b.dataset("frozen"), env_id=ENV_ID)
    scorer = Scorer(agent, ds, "tabular")
    lengths = sorted(t.length for t in ds.trajectories)
    traj = next(t for t in ds.trajectories if t.length == lengths[len(lengths) // 2])  # a median-length episode

    out: dict = {"env_id": ENV_ID, "cores": os.cpu_count(), "uptime_before": _uptime(),
                 "explain": {"episode": traj.episode_id, "length": traj.length, "stride": args.stride, "runs": []},
                 "fidelity": {"episodes": args.episodes, "runs": []},
                 "lookahead": {"episode": traj.episode_id, "length": traj.length, "runs": [],
                               "note": "branch_env_steps here: one-step branches (forks)"}}
    local = LocalExecutor(args.workers)
    out["local_workers"] = local.workers
    for run in ("cold", "warm"):  # the first run also loads the env code and warms the policy
        ex_local, wall, steps = _explain(agent, traj, args.stride, local)
        out["explain"]["runs"].append(_row(f"local, {local.workers} processes ({run})", wall, steps))
        fid_local, wall, steps = _fidelity(agent, ds, scorer, args.episodes, local)
        out["fidelity"]["runs"].append(_row(f"local, {local.workers} processes ({run})", wall, steps))
        la_local, wall, steps = _lookahead(agent, traj, None)
        out["lookahead"]["runs"].append(_row(f"local, {local.workers} walkers ({run})", wall, steps))

    t0 = time.perf_counter()
    ray_ex = RayExecutor(num_cpus=os.cpu_count())
    out["ray_start_s"] = round(time.perf_counter() - t0, 2)
    out["ray_cpus"] = ray_ex.slots
    identical = True
    try:
        out["ray_task_overhead"] = _task_overhead(ray_ex, agent)
        for run in ("cold", "warm"):
            d, wall, steps = _explain(agent, traj, args.stride, ray_ex)
            identical &= d == ex_local
            out["explain"]["runs"].append(_row(f"ray local cluster ({run})", wall, steps))
            d, wall, steps = _fidelity(agent, ds, scorer, args.episodes, ray_ex)
            identical &= d == fid_local
            out["fidelity"]["runs"].append(_row(f"ray local cluster ({run})", wall, steps))
            q, wall, steps = _lookahead(agent, traj, ray_ex)
            identical &= q == la_local
            out["lookahead"]["runs"].append(_row(f"ray local cluster ({run})", wall, steps))
    finally:
        ray_ex.close()
    out["identical_results"] = bool(identical)
    out["uptime_after"] = _uptime()
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        print(f"{ENV_ID}, {out['cores']} cores; before: {out['uptime_before']}")
        print(f"Ray local cluster started in {out['ray_start_s']} s ({out['ray_cpus']} CPUs);"
              f" {out['ray_task_overhead']['ms_per_task']} ms per empty task (the agent shipped once)")
        for name in ("explain", "fidelity", "lookahead"):
            print(name)
            for r in out[name]["runs"]:
                print(f"  {r['backend']:<30} {r['wall_s']:>8.2f} s  {r['branch_env_steps']:>9} steps"
                      f"  {r['branch_steps_per_s']:>10.1f} steps/s")
        print(f"identical results: {out['identical_results']}; after: {out['uptime_after']}")
    return 0 if identical else 1


if __name__ == "__main__":
    sys.exit(main())
