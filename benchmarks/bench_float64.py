"""What the float64 analysis costs: V and pi over a bundled training dataset, float32 against float64.

    python benchmarks/bench_float64.py [--env ID] [--repeats N] [--json]

One pass is what :func:`xrl_core.metrics.agent_outputs.compute_agent_outputs` does (batches of
65,536 observations): float32 is the agent's own network on float32 inputs (what the analysis
used before issue 27, and what acting still uses), float64 is ``Agent.values`` and
``Agent.action_probs`` (a float64 copy of the weights, made before the timing). Best of N of
each; the first float64 call, which makes the copy, is timed on its own. The load average is
printed because other work on the machine changes the figures.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

BATCH = 65536


def _best(fn, repeats: int) -> float:
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - start)
    return best


def bench(env_id: str, repeats: int) -> dict:
    import torch

    from xrl_core.agents.agent import load_agent
    from xrl_core.data.assets import bundled
    from xrl_core.data.dataset import load_dataset

    b = bundled(env_id)
    agent = load_agent(b.agent, env_id)
    obs = np.concatenate([t.observations for t in load_dataset(b.dataset("training"), env_id=env_id).trajectories])
    obs = np.ascontiguousarray(obs, dtype=np.float32)

    def float32_pass():
        with torch.no_grad():
            for i in range(0, len(obs), BATCH):
                x = agent._obs_tensor(obs[i:i + BATCH])
                agent.kind.values(x), agent.kind.action_probs(x)

    def float64_pass():
        for i in range(0, len(obs), BATCH):
            agent.values(obs[i:i + BATCH]), agent.action_probs(obs[i:i + BATCH])

    start = time.perf_counter()
    agent._analysis()  # the float64 copy of the weights, made once per policy
    copy_s = time.perf_counter() - start
    t32 = _best(float32_pass, repeats)
    t64 = _best(float64_pass, repeats)
    return {"env_id": env_id, "algorithm": agent.algorithm, "observations": len(obs), "repeats": repeats,
            "float32_s": round(t32, 4), "float64_s": round(t64, 4), "ratio": round(t64 / t32, 2),
            "copy_s": round(copy_s, 4), "threads": torch.get_num_threads(),
            "load_average": [round(x, 2) for x in os.getloadavg()]}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env", default="LunarLander-v3")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--json", action="store_true")
    args = p.parse_args()
    r = bench(args.env, args.repeats)
    if args.json:
        print(json.dumps(r))
    else:
        print(f"{r['env_id']} ({r['algorithm']}), V + pi of {r['observations']:,} observations, best of {r['repeats']},"
              f" {r['threads']} threads, load {r['load_average']}:")
        print(f"  float32 {r['float32_s']:.3f} s   float64 {r['float64_s']:.3f} s   ratio {r['ratio']:.2f}"
              f"   (float64 copy of the weights: {r['copy_s'] * 1e3:.1f} ms, once)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
