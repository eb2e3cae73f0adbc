"""Fidelity window test speed: one metric over 200 LunarLander-v3 episodes, both controls.

On the bundled during-training dataset: a seeded sample of 200 episodes, for each the critical
window of ``--metric`` (top 10 % of steps), a random window and the least-important window, each
randomized and played on by the policy (3 rollouts per episode, every one through
``xrl_core.engines.jobs.run_branches``). Target: under 120 s on the 2-core machine.

Usage: python benchmarks/bench_fidelity.py [--env ID] [--metric M] [--episodes N] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from xrl_core.agents.agent import load_agent  # noqa: E402
from xrl_core.data.assets import bundled  # noqa: E402
from xrl_core.data.dataset import load_dataset  # noqa: E402
from xrl_core.explain.fidelity import FidelityConfig, run_fidelity  # noqa: E402
from xrl_core.metrics import Scorer  # noqa: E402
from xrl_core.engines.jobs import default_workers

TARGET_S = 120.0


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env", default="LunarLander-v3")
    p.add_argument("--metric", default="v_goal")
    p.add_argument("--episodes", type=int, default=200)
    p.add_argument("--kind", default="training", choices=["training", "frozen"])
    p.add_argument("--json", action="store_true")
    args = p.parse_args()

    load_before = os.getloadavg()
    started = time.perf_counter()
    b = bundled(args.env)
    agent = load_agent(b.agent, args.env)
    ds = load_dataset(b.dataset(args.kind), env_id=args.env)
    scorer = Scorer(agent, ds, "tabular")
    loaded = time.perf_counter()
    res = run_fidelity(agent, ds, args.metric, FidelityConfig(episodes=args.episodes, tests=("window",)),
                       scorer=scorer)
    done = time.perf_counter()
    m = res.metrics[next(iter(res.metrics))]["window"]
    total = done - started
    replay = sum(r["branch_step"] for r in res.records)
    out = {
        "env_id": args.env,
        "dataset": args.kind,
        "metric": args.metric,
        "episodes": len(res.episodes),
        "rollouts": res.branches,
        "branch_env_steps": res.env_steps,
        "replay_env_steps": replay,
        "load_and_fit_s": round(loaded - started, 2),
        "fidelity_s": round(done - loaded, 2),
        "total_s": round(total, 2),
        "branch_steps_per_s": round(res.env_steps / (done - loaded), 1),
        "share_vs_random": m["vs_random"]["share"],
        "share_vs_least": m["vs_least"]["share"],
        "power": res.calibration.get("line"),
        "cores": os.cpu_count(),
        "workers": default_workers(),
        "load_average_before": [round(x, 2) for x in load_before],
        "load_average_after": [round(x, 2) for x in os.getloadavg()],
        "target_s": TARGET_S,
        "meets_target": total < TARGET_S,
    }
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        for k, v in out.items():
            print(f"{k:>22}: {v}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
