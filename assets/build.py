"""Rebuild the bundled agents and datasets: train PPO per env, keep what the dashboard opens on.

    python assets/build.py                 # all three envs (about 12 min each on 2 cores)
    python assets/build.py --env Acrobot-v1
    python assets/build.py --rankings       # only the shipped rankings (after a change of metric code)

Each run trains in ``runs/<env>/`` (gitignored) with the settings below and copies
``agent.zip``, ``training.parquet``, ``frozen.parquet`` and ``manifest.json`` into
``assets/<env>/``, then stores the ranking of each bundled dataset under the default metric in
``assets/rankings/`` (keyed by content: the dashboard's first page reads it instead of loading
torch and the agent). Then ``python assets/evaluate.py`` measures the agents (docs/ASSETS.md).
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

# timesteps and record-every per env: the paper trained about 320k steps on Acrobot; LunarLander
# with the Zoo's tuned PPO settings (xrl_core/training.py) lands reliably after about 1M.
PLAN = {
    "Acrobot-v1": {"timesteps": 320_000, "record_every": 3},
    "LunarLander-v3": {"timesteps": 1_000_000, "record_every": 5},
    "LunarLanderContinuous-v3": {"timesteps": 1_000_000, "record_every": 5},
}
FILES = ("agent.zip", "training.parquet", "frozen.parquet", "manifest.json")


def build(env_id: str, seed: int) -> None:
    plan = PLAN[env_id]
    run_dir = ROOT / "runs" / env_id
    cmd = [sys.executable, "-m", "xrl_core.cli.main", "train", env_id, "--timesteps", str(plan["timesteps"]),
           "--seed", str(seed), "--record-every", str(plan["record_every"]), "--out", str(run_dir)]
    print("$", " ".join(cmd), flush=True)
    subprocess.run(cmd, check=True, cwd=ROOT)
    dest = ROOT / "assets" / env_id
    dest.mkdir(parents=True, exist_ok=True)
    for name in FILES:
        shutil.copy2(run_dir / name, dest / name)
    print(f"copied {', '.join(FILES)} to {dest}", flush=True)
    build_rankings(env_id)


def build_rankings(env_id: str) -> None:
    sys.path.insert(0, str(ROOT))
    from xrl_core.agents import load_agent
    from xrl_core.assets import bundled
    from xrl_core.dataset import load_dataset
    from xrl_core.explain import bundled_ranking
    from xrl_core.io import atomic_write_text

    b = bundled(env_id)
    agent = load_agent(b.agent, env_id)
    folder = ROOT / "assets" / "rankings"
    for kind in ("training", "frozen"):
        key, payload = bundled_ranking(agent, load_dataset(b.dataset(kind), env_id=env_id))
        atomic_write_text(folder / f"{key}.json", json.dumps(payload, separators=(",", ":")))
        print(f"ranking of {env_id} {kind} -> assets/rankings/{key}.json", flush=True)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env", choices=list(PLAN), action="append", help="only these envs (repeatable)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--rankings", action="store_true", help="only rebuild assets/rankings/ from the bundled files")
    args = p.parse_args()
    if args.rankings:
        for old in (ROOT / "assets" / "rankings").glob("*.json"):
            old.unlink()
    for env_id in args.env or PLAN:
        build_rankings(env_id) if args.rankings else build(env_id, args.seed)
    return 0


if __name__ == "__main__":
    sys.exit(main())
