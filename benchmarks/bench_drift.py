"""Speed of `xrl drift` (issue 29: < 10 s over 20 checkpoints at one step on the bundled LunarLander).

    python benchmarks/bench_drift.py [--repeat N]

The bundled LunarLander-v3 training data, episode 1610 at step 44 (the paper's pick under v_goal and
its most critical step), 20 checkpoints evenly spaced over training plus the final agent: every policy
plays every action and its own choice to the episode's end. Prints the best and every wall time of
`xrl_core.explain.drift.drift` (the agent and dataset loaded once, before timing). Quote it with the machine's
load: these machines are noisy.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


def main() -> int:
    from xrl_core.agents.agent import load_agent
    from xrl_core.data.assets import bundled
    from xrl_core.data.dataset import load_dataset
    from xrl_core.explain.drift import drift
    from xrl_core.counterfactuals.policies import resolve_policy_source

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeat", type=int, default=3)
    args = p.parse_args()
    env_id = "LunarLander-v3"
    b = bundled(env_id)
    agent = load_agent(b.agent, env_id)
    ds = load_dataset(b.dataset("training"), env_id=env_id)
    ids = resolve_policy_source(agent, ds, "episode").store.ids
    chosen = [ids[round(i * (len(ids) - 1) / 19)] for i in range(20)]
    traj = ds.by_id(1610)
    times = []
    for _ in range(args.repeat):
        started = time.perf_counter()
        result = drift(agent, ds, traj, 44, chosen)
        times.append(time.perf_counter() - started)
    print(f"xrl drift, {env_id} episode 1610 step 44, {len(result.rows) - 1} checkpoints + the final agent:"
          f" best {min(times):.2f} s of {', '.join(f'{t:.2f}' for t in times)} (load average {os.getloadavg()[0]:.1f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
