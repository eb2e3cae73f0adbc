"""Benchmark of `xrl reproduce --env ID --draws N`: one env's table with bootstrap intervals.

Target (issue 10): `xrl reproduce --draws 20` for one env within 60 s on the project's 2-core
machine. Times the same work as the command, in process: load the bundled agent and dataset, fit
the Q-estimator, score every metric of the report, the baselines and diagnostics, then N draws
(each: the episodes resampled with replacement, the Q-estimator refitted, every metric ranked). Agent outputs come from
a private, empty cache, so the first pass is cold as on a fresh machine.

    python benchmarks/bench_reproduce.py [--env ID] [--draws N] [--seed S] [--json]

``total_s`` = load + the cold table + the draws (the draws timed as a run with draws minus a warm
run without). The load average before and after is recorded: other work on the machine moves
the figures.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

TARGET_S = 60.0


def bench(env_id: str, draws: int, seed: int, kind: str = "training") -> dict:
    from xrl_core.agents.agent import load_agent
    from xrl_core.data.assets import resolve_agent, resolve_dataset
    from xrl_core.data.dataset import load_dataset
    from xrl_core.metrics import report_metrics
    from xrl_core.explain.report import reproduce

    load_before = os.getloadavg()
    start = time.perf_counter()
    dataset = load_dataset(resolve_dataset(env_id, None, kind), env_id=env_id)
    agent = load_agent(resolve_agent(env_id, None), env_id)
    t_load = time.perf_counter() - start
    t0 = time.perf_counter()
    table = reproduce(agent, dataset, kind, metrics=report_metrics(), draws=0)
    t_table = time.perf_counter() - t0
    t0 = time.perf_counter()
    reproduce(agent, dataset, kind, metrics=report_metrics(), draws=0)
    t_table_warm = time.perf_counter() - t0
    t0 = time.perf_counter()
    result = reproduce(agent, dataset, kind, metrics=report_metrics(), draws=draws, seed=seed)
    t_with_draws = time.perf_counter() - t0
    t_draws = t_with_draws - t_table_warm
    # What the command costs on a fresh cache: load, the cold table, then the draws.
    total = t_load + t_table + t_draws
    return {
        "env_id": env_id,
        "kind": kind,
        "episodes": len(dataset),
        "steps": dataset.total_steps,
        "metrics": len(table.rows),
        "draws": draws,
        "seed": seed,
        "load_s": round(t_load, 3),
        "table_s": round(t_table, 3),
        "table_warm_s": round(t_table_warm, 3),
        "draws_s": round(t_draws, 3),
        "per_draw_s": round(t_draws / max(draws, 1), 3),
        "total_s": round(total, 3),
        "target_s": TARGET_S,
        "meets_target": total < TARGET_S,
        "load_average_before": [round(x, 2) for x in load_before],
        "load_average_after": [round(x, 2) for x in os.getloadavg()],
        "cpus": os.cpu_count(),
        "v_goal_interval_mean_return": result.intervals.ranges("v_goal").get("mean_return"),
    }


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env", default="LunarLander-v3")
    p.add_argument("--kind", default="training", choices=["training", "frozen"])
    p.add_argument("--draws", type=int, default=20)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true")
    args = p.parse_args()
    with tempfile.TemporaryDirectory(prefix="xrl-bench-") as cache:
        os.environ["XRL_CACHE_DIR"] = cache  # cold: no agent outputs from earlier runs
        out = bench(args.env, args.draws, args.seed, args.kind)
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        print(f"{out['env_id']} ({out['kind']}): {out['episodes']} episodes, {out['steps']} steps, {out['metrics']} metrics")
        print(f"  load {out['load_s']} s; table {out['table_s']} s cold, {out['table_warm_s']} s warm;"
              f" {out['draws']} draws {out['draws_s']} s ({out['per_draw_s']} s per draw)")
        print(f"  total {out['total_s']} s (target < {TARGET_S:.0f} s: {'met' if out['meets_target'] else 'missed'});"
              f" load average {out['load_average_before']} -> {out['load_average_after']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
