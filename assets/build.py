"""Rebuild the bundled agents and datasets: train PPO per env, keep what the dashboard opens on.

    python assets/build.py                 # all three envs (about 12 min each on 2 cores)
    python assets/build.py --env Acrobot-v1

Each run trains in ``runs/<env>/`` (gitignored) with the settings below and copies
``agent.zip``, ``training.parquet``, ``frozen.parquet`` and ``manifest.json`` into
``assets/<env>/``. Then ``python assets/evaluate.py`` measures the agents (docs/ASSETS.md).
"""

from __future__ import annotations

import argparse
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


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env", choices=list(PLAN), action="append", help="only these envs (repeatable)")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    for env_id in args.env or PLAN:
        build(env_id, args.seed)
    return 0


if __name__ == "__main__":
    sys.exit(main())
