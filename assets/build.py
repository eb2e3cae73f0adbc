"""Rebuild the bundled agents and datasets: train PPO per env, keep what the dashboard opens on.

    python assets/build.py                          # all three envs, seed 0
    python assets/build.py --env Acrobot-v1
    python assets/build.py --seeds 0,1,2 --jobs 2   # three seeds, two trainings at a time; seed 0 is bundled
    python assets/build.py --rankings               # only the shipped rankings and episode inputs (after a change of metric code)
    python assets/build.py --demo                   # only the shipped guided-demo bundles (assets/demo/)

Each run trains in ``runs/<env>/seed<S>/`` (gitignored) with the settings of ``PLAN`` and, for the
first seed given, copies ``agent.zip``, ``training.parquet``, ``checkpoints.npz``,
``frozen.parquet`` and ``manifest.json`` into ``assets/<env>/``, then stores the ranking of each
bundled dataset under the default metric in ``assets/rankings/`` (keyed by content: the
dashboard's first page reads it instead of loading torch and the agent), and the Q, V and pi of its
top-ranked episodes in ``assets/episode_inputs/`` (One trajectory draws the paper's pick from them). The other seeds stay in
``runs/`` for the tables across seeds (docs/RESULTS.md). Then ``python assets/evaluate.py``
measures the agents (docs/ASSETS.md), and ``python docs/fidelity.py`` rebuilds the shipped
fidelity results in ``assets/fidelity/`` with docs/FIDELITY.md (about 21 minutes on 2 cores).
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor, as_completed
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

# Acrobot and LunarLanderContinuous follow the paper's recipe at its budgets (about 317k and 837k
# steps; xrl_core/training/presets.py, PRESETS["paper"]). A 2M-step LunarLanderContinuous run was measured and
# not bundled (docs/ASSETS.md, "Longer training"). LunarLander-v3 keeps the RL Zoo's tuned values
# (PRESETS["zoo"]), which land reliably within 1M steps, so the two recipes can be compared.
# record_every counts rollouts: the episodes that begin in every k-th rollout are recorded.
# multi_seed: whether the seeds after the first are trained too (for the tables across seeds).
PLAN = {
    "Acrobot-v1": {"preset": "paper", "timesteps": 317_000, "record_every": 3, "multi_seed": True},
    "LunarLander-v3": {"preset": "zoo", "timesteps": 1_000_000, "record_every": 5, "multi_seed": False},
    "LunarLanderContinuous-v3": {"preset": "paper", "timesteps": 837_000, "record_every": 4, "multi_seed": True},
}
FILES = ("agent.zip", "training.parquet", "checkpoints.npz", "frozen.parquet", "manifest.json")


def run_dir(env_id: str, seed: int) -> Path:
    return ROOT / "runs" / env_id / f"seed{seed}"


def train_run(env_id: str, seed: int) -> Path:
    plan = PLAN[env_id]
    out = run_dir(env_id, seed)
    cmd = [sys.executable, "-m", "xrl_core.cli.main", "train", env_id, "--preset", plan["preset"],
           "--timesteps", str(plan["timesteps"]), "--seed", str(seed), "--record-every", str(plan["record_every"]),
           "--out", str(out), "--overwrite"]
    print("$", " ".join(cmd), flush=True)
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "train.log", "w") as log:
        subprocess.run(cmd, check=True, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT)
    print(f"done: {out}", flush=True)
    return out


def bundle(env_id: str, seed: int) -> None:
    dest = ROOT / "assets" / env_id
    dest.mkdir(parents=True, exist_ok=True)
    for name in FILES:
        shutil.copy2(run_dir(env_id, seed) / name, dest / name)
    print(f"copied {', '.join(FILES)} of seed {seed} to {dest}", flush=True)


def build_rankings(env_id: str) -> None:
    sys.path.insert(0, str(ROOT))
    from xrl_core.agents.agent import load_agent
    from xrl_core.data.assets import bundled
    from xrl_core.data.dataset import load_dataset
    from xrl_core.foundations.io import atomic_write_text
    from xrl_core.explain.ranking_store import bundled_ranking
    from xrl_core.data.shipped import entry_text
    from xrl_core.explain.episode_store import NAMESPACE, bundled_episode_inputs
    from xrl_core.explain.metric_choice import MetricChoice, make_scorer

    b = bundled(env_id)
    agent = load_agent(b.agent, env_id)
    folder = ROOT / "assets" / "rankings"
    for kind in ("training", "frozen"):
        dataset = load_dataset(b.dataset(kind), env_id=env_id)
        key, payload = bundled_ranking(agent, dataset)
        # A verified entry (xrl_core.data.shipped): header with namespace, key, sha256 and size, then the payload.
        atomic_write_text(folder / f"{key}.json", entry_text("rankings", key, json.dumps(payload, separators=(",", ":")).encode()))
        print(f"ranking of {env_id} {kind} -> assets/rankings/{key}.json", flush=True)
        # The top-ranked episodes' Q, V and pi (xrl_core.explain.episode_store): One trajectory draws the
        # paper's pick on a fresh server without the agent.
        choice = MetricChoice.make()
        ikey, inputs = bundled_episode_inputs(make_scorer(agent, dataset, choice), payload["rows"], agent.sha256, choice)
        (ROOT / "assets" / NAMESPACE).mkdir(exist_ok=True)
        atomic_write_text(ROOT / "assets" / NAMESPACE / f"{ikey}.json",
                          entry_text(NAMESPACE, ikey, json.dumps(inputs, separators=(",", ":")).encode()))
        print(f"episode inputs of {env_id} {kind} -> assets/{NAMESPACE}/{ikey}.json", flush=True)


def build_demo(env_id: str) -> None:
    """The guided demo's bundle of the bundled training dataset under the dashboard's defaults (xrl_core.explain.demo),
    computed in a scratch cache and copied into assets/demo/: a fresh server shows the demo at once."""
    import os
    import tempfile

    sys.path.insert(0, str(ROOT))
    os.environ["XRL_CACHE_DIR"] = tempfile.mkdtemp(prefix="xrl-demo-build-")
    from xrl_core.data.assets import bundled
    from xrl_core.cli.warm_cmd import warm
    from xrl_core.explain.demo import copy_demo, shipped_dir
    from xrl_core.explain.metric_choice import MetricChoice

    b = bundled(env_id)
    out = warm(b.agent, b.dataset("training"), env_id, MetricChoice.make(), None, 5)
    shipped = copy_demo(Path(out["demo"]), shipped_dir())
    print(f"guided demo of {env_id}: episode {out['episode_id']}, step {out['critical_step']} ->"
          f" assets/demo/{shipped.name}", flush=True)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env", choices=list(PLAN), action="append", help="only these envs (repeatable)")
    p.add_argument("--seeds", default="0", help="training seeds, comma-separated; the first is bundled (default 0)")
    p.add_argument("--jobs", type=int, default=1, help="trainings run at the same time (default 1)")
    p.add_argument("--no-rankings", action="store_true", help="do not rebuild assets/rankings/ after bundling")
    p.add_argument("--rankings", action="store_true", help="only rebuild assets/rankings/ from the bundled files")
    p.add_argument("--demo", action="store_true", help="only rebuild assets/demo/ (the guided demo's bundles)")
    args = p.parse_args()
    envs = args.env or list(PLAN)
    if args.demo:
        if not args.env:  # every env rebuilt: no bundle of an older agent or format stays behind
            for old in (ROOT / "assets" / "demo").glob("*"):
                old.unlink()
        for env_id in envs:
            build_demo(env_id)
        return 0
    if args.rankings:
        for old in [*(ROOT / "assets" / "rankings").glob("*.json"), *(ROOT / "assets" / "episode_inputs").glob("*.json")]:
            old.unlink()
        for env_id in envs:
            build_rankings(env_id)
        return 0
    seeds = [int(s) for s in args.seeds.split(",")]
    runs = [(e, s) for s in seeds for e in envs if s == seeds[0] or PLAN[e]["multi_seed"]]
    # The bundled seed first (it is copied into assets/ as soon as it is done), then longest first.
    runs.sort(key=lambda r: (r[1] != seeds[0], -PLAN[r[0]]["timesteps"]))
    with ThreadPoolExecutor(max(1, args.jobs)) as pool:
        futures = {pool.submit(train_run, e, s): (e, s) for e, s in runs}
        for future in as_completed(futures):
            future.result()
            env_id, seed = futures[future]
            if seed == seeds[0]:
                bundle(env_id, seed)
    if not args.no_rankings:
        for env_id in envs:
            build_rankings(env_id)
            build_demo(env_id)
    return 0


if __name__ == "__main__":
    sys.exit(main())
