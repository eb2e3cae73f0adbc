"""Measure the bundled agents and datasets against their targets (quoted in docs/ASSETS.md).

    python assets/evaluate.py [--episodes 20] [--json]

Agents: mean return over deterministic episodes on seeds training never used (training draws
its seeds below 2**30; these start at 2**30 + 500000). Datasets: size, return spread, successes,
and an exact replay of a sample of episodes.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from xrl_core.agents.agent import load_agent  # noqa: E402
from xrl_core.data.assets import bundled  # noqa: E402
from xrl_core.training.collect import TRAIN_SEED_LIMIT, run_episodes  # noqa: E402
from xrl_core.data.dataset import load_dataset  # noqa: E402
from xrl_core.envs.spec import ENVS  # noqa: E402
from xrl_core.envs.replay import verify_replay  # noqa: E402

TARGETS = {"Acrobot-v1": -100.0, "LunarLander-v3": 200.0, "LunarLanderContinuous-v3": 200.0}
SEED_BASE = TRAIN_SEED_LIMIT + 500_000


def evaluate_env(env_id: str, episodes: int) -> dict:
    b = bundled(env_id)
    agent = load_agent(b.agent, env_id)
    trajs = run_episodes(agent, env_id, [SEED_BASE + i for i in range(episodes)], deterministic=True)
    returns = np.array([t.episode_return for t in trajs])
    out = {"env_id": env_id, "agent": {"episodes": episodes, "first_seed": SEED_BASE, "mean_return": float(returns.mean()),
                                       "std_return": float(returns.std()), "min_return": float(returns.min()),
                                       "target": TARGETS[env_id], "meets_target": bool(returns.mean() >= TARGETS[env_id])}}
    sizes = 0
    for kind in ("training", "frozen"):
        ds = load_dataset(b.dataset(kind), env_id=env_id)
        r = ds.returns()
        sample = ds.trajectories[:: max(1, len(ds) // 10)]
        for t in sample:
            verify_replay(t, env_id)
        sizes += b.dataset(kind).stat().st_size
        out[kind] = {"episodes": len(ds), "steps": ds.total_steps, "return_min": float(r.min()), "return_max": float(r.max()),
                     "below_0": int((r < 0).sum()), "at_or_above_200": int((r >= 200).sum()),
                     "successes": int(sum(agent.spec.is_success(t.episode_return, t.terminated) for t in ds.trajectories)),
                     "replayed_exactly": len(sample), "bytes": b.dataset(kind).stat().st_size}
    out["folder_bytes"] = int(sum(f.stat().st_size for f in b.folder.iterdir()))
    return out


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--json", action="store_true")
    args = p.parse_args()
    results = [evaluate_env(env_id, args.episodes) for env_id in ENVS.names()]
    total = sum(r["folder_bytes"] for r in results)
    if args.json:
        print(json.dumps({"envs": results, "assets_bytes": total}, indent=2))
        return 0
    for r in results:
        a = r["agent"]
        print(f"{r['env_id']}: agent mean return {a['mean_return']:.1f} ± {a['std_return']:.1f} (min {a['min_return']:.1f})"
              f" over {a['episodes']} deterministic episodes, target >= {a['target']:.0f}: {'met' if a['meets_target'] else 'NOT met'}")
        for kind in ("training", "frozen"):
            d = r[kind]
            print(f"  {kind}: {d['episodes']} episodes, {d['steps']} steps, returns {d['return_min']:.1f}..{d['return_max']:.1f},"
                  f" {d['below_0']} below 0, {d['at_or_above_200']} at or above 200, {d['successes']} successes,"
                  f" {d['replayed_exactly']} replayed exactly, {d['bytes'] / 1e6:.1f} MB")
    print(f"assets/ total: {total / 1e6:.1f} MB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
