"""Benchmark of the importance metrics: the two speed targets of issue 4.

1. Every metric (and kl with each reference) with the tabular Q-estimator over a whole bundled
   during-training dataset, from a cold start (no cached agent outputs): target < 10 s.
2. Lookahead Q for one whole LunarLander trajectory (the longest in the bundled dataset), branch
   cache off: target < 10 s.

    python benchmarks/bench_metrics.py [--env ID] [--lookahead-env ID] [--json]

Prints a table, or with --json one object whose keys are listed in docs/METRICS.md. The load
average is recorded because other work on the machine changes the figures.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

TARGET_S = 10.0


def _timed(fn):
    start = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - start


def bench_tabular(env_id: str, agent_path=None, dataset_path=None) -> dict:
    from xrl_core.agents.agent import load_agent
    from xrl_core.data.assets import resolve_agent, resolve_dataset
    from xrl_core.data.dataset import load_dataset
    from xrl_core.metrics import Scorer, report_metrics

    dataset, t_load = _timed(lambda: load_dataset(resolve_dataset(env_id, dataset_path), env_id=env_id))
    agent, t_agent = _timed(lambda: load_agent(resolve_agent(env_id, agent_path), env_id))
    metrics = report_metrics()

    def cold():
        scorer, t_fit = _timed(lambda: Scorer(agent, dataset, "tabular"))
        per_metric = {}
        for spec in metrics:
            _, t = _timed(lambda: scorer.score_dataset(spec))
            per_metric[spec.label] = round(t, 4)
        return scorer, t_fit, per_metric

    (scorer, t_fit, per_metric), t_total = _timed(cold)
    # Warm: the agent's outputs come from the disk cache, as on a second run of the CLI.
    (_, t_fit_warm, _), t_total_warm = _timed(cold)
    return {
        "env_id": env_id,
        "episodes": len(dataset),
        "steps": dataset.total_steps,
        "metrics": len(metrics),
        "load_dataset_s": round(t_load, 3),
        "load_agent_s": round(t_agent, 3),
        "agent_outputs_and_fit_s": round(t_fit, 3),
        "score_per_metric_s": per_metric,
        "tabular_all_metrics_s": round(t_total, 3),
        "tabular_all_metrics_warm_s": round(t_total_warm, 3),
        "cells": scorer.estimator.record()["fitted_on"]["cells"],
        "target_s": TARGET_S,
        "meets_target": t_total < TARGET_S,
    }


def bench_lookahead(env_id: str, agent_path=None, dataset_path=None, workers: int = 0) -> dict:
    from xrl_core.agents.agent import load_agent
    from xrl_core.data.assets import resolve_agent, resolve_dataset
    from xrl_core.data.dataset import load_dataset
    from xrl_core.engines.executors import default_workers
    from xrl_core.metrics import make_q_estimator
    from xrl_core.metrics.lookahead_pool import close_workers, same_as_earlier

    dataset = load_dataset(resolve_dataset(env_id, dataset_path), env_id=env_id)
    agent = load_agent(resolve_agent(env_id, agent_path), env_id)
    traj = max(dataset.trajectories, key=lambda t: (t.length, -t.episode_id))
    est = make_q_estimator("lookahead", {"route": "fork", "workers": workers}).fit(agent)
    v_t = agent.values(np.array(traj.observations))
    close_workers()
    # The first call also starts the branching processes; both figures are reported.
    _, t_first = _timed(lambda: est.q_trajectory(traj, v_t))
    _, t_second = _timed(lambda: est.q_trajectory(traj, v_t))
    cpu = est.last_branch_cpu_s
    K = agent.spec.n_actions
    distinct = int((same_as_earlier(agent.spec) < 0).sum())  # grid actions of one effect are stepped once
    forks = traj.length * (distinct if agent.spec.is_continuous else K - 1)
    return {
        "env_id": env_id,
        "episode_id": traj.episode_id,
        "trajectory_steps": traj.length,
        "forks": forks,
        "workers": est.params["workers"] or default_workers(),
        "lookahead_trajectory_s": round(t_second, 3),
        "lookahead_first_call_s": round(t_first, 3),
        "forks_per_s": round(forks / t_second, 1),
        "branch_cpu_s": round(cpu, 3),
        "cpu_ms_per_fork": round(1000 * cpu / forks, 3),
        "target_s": TARGET_S,
        "meets_target": t_second < TARGET_S,
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--env", default="LunarLander-v3", help="env of the tabular benchmark (default LunarLander-v3)")
    p.add_argument("--agent", help="agent zip instead of the bundled one (tabular benchmark)")
    p.add_argument("--dataset", help="dataset instead of the bundled one (tabular benchmark)")
    p.add_argument("--lookahead-env", default="LunarLander-v3", help="env of the lookahead benchmark")
    p.add_argument("--lookahead-agent", help="agent zip for the lookahead benchmark")
    p.add_argument("--lookahead-dataset", help="dataset for the lookahead benchmark")
    p.add_argument("--workers", type=int, default=0, help="branching processes (0: one per core, at most 2)")
    p.add_argument("--skip-lookahead", action="store_true")
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)

    # Cold means cold: a private cache directory, removed afterwards, and no branch cache.
    with tempfile.TemporaryDirectory() as cache:
        os.environ["XRL_CACHE_DIR"] = cache
        out = {"cpu_count": os.cpu_count(), "load_average_before": [round(x, 2) for x in os.getloadavg()]}
        out["tabular"] = bench_tabular(args.env, args.agent, args.dataset)
        if not args.skip_lookahead:
            os.environ["XRL_NO_CACHE"] = "1"
            out["lookahead"] = bench_lookahead(args.lookahead_env, args.lookahead_agent, args.lookahead_dataset, args.workers)
        out["load_average_after"] = [round(x, 2) for x in os.getloadavg()]
    if args.json:
        json.dump(out, sys.stdout, indent=2)
        sys.stdout.write("\n")
        return 0
    t = out["tabular"]
    print(f"machine: {out['cpu_count']} cores, load average {out['load_average_before']} -> {out['load_average_after']}")
    print(f"tabular, all {t['metrics']} metrics, {t['env_id']} ({t['episodes']} episodes, {t['steps']} steps):"
          f" {t['tabular_all_metrics_s']:.2f} s cold, {t['tabular_all_metrics_warm_s']:.2f} s warm"
          f" (target < {TARGET_S:.0f} s: {'met' if t['meets_target'] else 'MISSED'})")
    print(f"  agent outputs + Q-table fit {t['agent_outputs_and_fit_s']:.2f} s; dataset load {t['load_dataset_s']:.2f} s,"
          f" agent load {t['load_agent_s']:.2f} s (not counted)")
    if "lookahead" in out:
        la = out["lookahead"]
        print(f"lookahead Q, one {la['env_id']} trajectory of {la['trajectory_steps']} steps ({la['forks']} forks,"
              f" {la['workers']} workers): {la['lookahead_trajectory_s']:.2f} s ({la['forks_per_s']:.0f} forks/s;"
              f" first call {la['lookahead_first_call_s']:.2f} s; {la['branch_cpu_s']:.1f} CPU s in the branching"
              f" processes, {la['cpu_ms_per_fork']:.2f} ms per fork) (target < {TARGET_S:.0f} s:"
              f" {'met' if la['meets_target'] else 'MISSED'})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
