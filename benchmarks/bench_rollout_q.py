"""Speed of the ``rollout`` Q-estimator (issue 25's targets), branch cache off.

- ``episode``: every step of one 1000-step LunarLander-v3 episode (the first such episode of the
  bundled frozen dataset: the final agent's mode, cut by the time limit), every action, the policy's
  mode playing on for the horizon (default: the estimator's, 50). Target < 20 s.
- ``top50``: the 50 top-ranked trajectories (v_goal, tabular Q) of a bundled dataset (default: the
  LunarLander-v3 during-training one, whose episodes the checkpoints that played them continue), H = 50,
  all in one engine run (:func:`xrl_core.metrics.rollout_q.rollout_importance`). Target < 60 s.

Each figure: wall seconds, branches, env steps played by the branches and their rate, and the load
average around the run (the machine may be shared: quote it with the figure).

Usage: nice python benchmarks/bench_rollout_q.py [--case episode,top50] [--env ID] [--dataset-kind K]
       [--horizon H] [--repeat N] [--engine E] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
os.environ["XRL_NO_CACHE"] = "1"  # time the branches, not the cache

from xrl_core.agents.agent import load_agent  # noqa: E402
from xrl_core.data.assets import bundled  # noqa: E402
from xrl_core.data.dataset import load_dataset  # noqa: E402
from xrl_core.metrics import Scorer  # noqa: E402
from xrl_core.metrics.rollout_q import DEFAULT_HORIZON, RolloutQ  # noqa: E402


def _timed(agent, ds, trajs, params: dict, engine: str) -> dict:
    est = RolloutQ(params)
    est.engine = engine
    est.fit(agent, ds)
    load = os.getloadavg()[0]
    started = time.perf_counter()
    est.q_trajectories(trajs)
    wall = time.perf_counter() - started
    run = est.last_run
    return {"wall_s": round(wall, 2), "branches": run["branches"], "branch_steps": run["branch_steps"],
            "steps_per_s": round(run["branch_steps"] / wall), "load_before": round(load, 2),
            "load_after": round(os.getloadavg()[0], 2), "policy": est.source.kind}


def case_episode(env: str, horizon: int, engine: str) -> dict:
    b = bundled(env)
    agent = load_agent(b.agent, env)
    ds = load_dataset(b.dataset("frozen"), env_id=env)
    traj = next(t for t in ds.trajectories if t.length == 1000)
    out = _timed(agent, ds, [traj], {"horizon": horizon}, engine)
    return {"case": "episode", "env": env, "episode_id": traj.episode_id, "steps": traj.length, "horizon": horizon,
            "target_s": 20, **out}


def case_top50(env: str, kind: str, horizon: int, engine: str) -> dict:
    b = bundled(env)
    agent = load_agent(b.agent, env)
    ds = load_dataset(b.dataset(kind), env_id=env)
    top = Scorer(agent, ds, "tabular").score_dataset("v_goal").top(50)
    trajs = [ds.by_id(r.episode_id) for r in top]
    out = _timed(agent, ds, trajs, {"horizon": horizon}, engine)
    return {"case": "top50", "env": env, "dataset": kind, "episodes": len(trajs),
            "steps": sum(t.length for t in trajs), "horizon": horizon, "target_s": 60, **out}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--case", default="episode,top50")
    p.add_argument("--env", default="LunarLander-v3")
    p.add_argument("--dataset-kind", default="training", help="the top50 case's bundled dataset")
    p.add_argument("--horizon", type=int, default=None, help=f"episode case (default {DEFAULT_HORIZON}); top50 uses 50")
    p.add_argument("--repeat", type=int, default=1, help="runs of each case; the best is kept")
    p.add_argument("--engine", default="auto")
    p.add_argument("--json", action="store_true")
    args = p.parse_args()
    results = []
    for case in args.case.split(","):
        runs = []
        for _ in range(args.repeat):
            if case == "episode":
                runs.append(case_episode(args.env, DEFAULT_HORIZON if args.horizon is None else args.horizon,
                                         args.engine))
            elif case == "top50":
                runs.append(case_top50(args.env, args.dataset_kind, 50, args.engine))
            else:
                p.error(f"unknown case {case!r}: episode or top50")
        best = min(runs, key=lambda r: r["wall_s"])
        best["walls_s"] = [r["wall_s"] for r in runs]
        results.append(best)
    if args.json:
        print(json.dumps(results, indent=1))
    else:
        for r in results:
            what = (f"one {r['steps']}-step episode of {r['env']} (#{r['episode_id']})" if r["case"] == "episode" else
                    f"top {r['episodes']} v_goal trajectories of {r['env']} {r['dataset']} ({r['steps']} steps)")
            print(f"{what}, H={r['horizon'] or 'end'}: {r['wall_s']} s (target < {r['target_s']} s; runs {r['walls_s']});"
                  f" {r['branches']:,} branches, {r['branch_steps']:,} env steps, {r['steps_per_s']:,}/s;"
                  f" policy {r['policy']}; load average {r['load_before']} -> {r['load_after']} on {os.cpu_count()} cores")
    return 0


if __name__ == "__main__":
    sys.exit(main())
