"""The engine wing, old against new, interleaved, on one machine in one run (issue 28).

    python benchmarks/bench_engines.py --old /tmp/base47 [--repeat N] [--json]

``--old`` is a checkout of the code to compare with (e.g. ``git worktree add /tmp/base47 47803f5``).
Every measurement runs in a fresh subprocess with ``PYTHONPATH`` pointing at one checkout, in the
order old, new, old, new... (so a busy spell hits both alike), and the best of ``--repeat`` is kept.
A subprocess loads the bundled LunarLander-v3 agent and data, then times two runs of its case: the
first as a command meets it (``cold``: the walker starts with the run), the second in the same
process (``warm``: where the old code had left a walker waiting, the new one starts its own). The
CPU seconds of each (the process and all it waited for) are kept beside: on a busy machine they move
less than the wall time.

Cases:

- ``pick``: the benchmark pick of ``benchmarks/bench_counterfactuals.py`` (the v_goal pick of the
  during-training dataset, every step a branch point, every alternative and the null branches,
  greedy), through ``generate_counterfactuals``: the old tree engine against the new ``auto``.
- ``long``: the dataset's longest episode (1000 steps), branches late in it (every 4th step of its
  last 40 %, every alternative), through ``run_branches``: the new tree engine against the new
  inline one (and the old ones beside them).

Every run's branches are hashed (returns, actions, observations): old and new must agree.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import subprocess
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ENV = "LunarLander-v3"


def _cpu() -> float:
    """CPU seconds of this process and of every process it has waited for (the walker, its copies, workers)."""
    import resource

    return sum(u.ru_utime + u.ru_stime for u in (resource.getrusage(resource.RUSAGE_SELF),
                                                  resource.getrusage(resource.RUSAGE_CHILDREN)))


def _child(case: str, engine: str, episode: int) -> dict:
    import numpy as np

    try:  # the layout of issue 28
        from xrl_core.agents.agent import load_agent
        from xrl_core.counterfactuals.records import CounterfactualConfig, generate_counterfactuals
        from xrl_core.data.assets import bundled
        from xrl_core.data.dataset import load_dataset
        from xrl_core.engines.jobs import run_branches
        from xrl_core.engines.spec import BranchSpec
    except ImportError:  # the flat layout of the base commit
        from xrl_core.agents import load_agent
        from xrl_core.assets import bundled
        from xrl_core.counterfactuals import CounterfactualConfig, generate_counterfactuals
        from xrl_core.dataset import load_dataset
        from xrl_core.rollouts import BranchSpec, run_branches

    b = bundled(ENV)
    agent = load_agent(b.agent, ENV)
    traj = load_dataset(b.dataset("training"), env_id=ENV).by_id(episode)
    walls, cpus, h = [], [], hashlib.sha256()
    for _ in range(2):
        started, cpu = time.perf_counter(), _cpu()
        if case == "pick":
            res = generate_counterfactuals(agent, traj, CounterfactualConfig(branch_steps="all", stochastic=False),
                                           engine=engine)
            arrays = [(br.rewards, br.actions) for br in res.branches + res.nulls]
        else:
            specs = [BranchSpec.hold(t, k) for t in range(int(traj.length * 0.6), traj.length, 4)
                     for k in range(agent.spec.n_actions) if k != int(traj.actions[t])]
            arrays = [(r.rewards, r.actions, r.observations) for r in run_branches(agent, traj, specs, engine=engine)]
        walls.append(time.perf_counter() - started)
        cpus.append(_cpu() - cpu)
    for parts in arrays:
        for a in parts:
            h.update(np.ascontiguousarray(a).tobytes())
    return {"cold_s": walls[0], "warm_s": walls[1], "cold_cpu_s": cpus[0], "warm_cpu_s": cpus[1], "hash": h.hexdigest()[:16], "branches": len(arrays),
            "length": int(traj.length)}


def _run(root: str, case: str, engine: str, episode: int) -> dict:
    env = {**os.environ, "PYTHONPATH": root, "XRL_NO_CACHE": "1"}
    out = subprocess.run([sys.executable, os.path.abspath(__file__), "--child", case, engine, str(episode)],
                         cwd=root, env=env, capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def _episodes() -> dict:
    sys.path.insert(0, ROOT)
    from xrl_core.agents.agent import load_agent
    from xrl_core.data.assets import bundled
    from xrl_core.data.dataset import load_dataset
    from xrl_core.metrics import Scorer

    b = bundled(ENV)
    agent = load_agent(b.agent, ENV)
    ds = load_dataset(b.dataset("training"), env_id=ENV)
    pick = Scorer(agent, ds, "tabular").score_dataset("v_goal").select(5)
    return {"pick": int(pick.episode_id), "long": int(max(ds.trajectories, key=lambda t: t.length).episode_id)}


def main() -> int:
    if len(sys.argv) > 1 and sys.argv[1] == "--child":
        print(json.dumps(_child(sys.argv[2], sys.argv[3], int(sys.argv[4]))))
        return 0
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--old", required=True, help="a checkout of the code to compare with")
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument("--json", action="store_true")
    args = p.parse_args()
    episodes = _episodes()
    runs = [("pick", "old", "tree"), ("pick", "new", "auto"), ("long", "old", "tree"), ("long", "new", "tree"),
            ("long", "old", "inline"), ("long", "new", "inline")]
    got: dict = {r: [] for r in runs}
    load = [os.getloadavg()[0]]
    for _ in range(args.repeat):
        for case, code, engine in runs:
            root = os.path.abspath(args.old) if code == "old" else ROOT
            got[(case, code, engine)].append(_run(root, case, engine, episodes[case]))
            load.append(os.getloadavg()[0])
    table = {}
    for (case, code, engine), rs in got.items():
        assert len({r["hash"] for r in rs}) == 1, f"{case} {code} {engine}: branches differ between repeats"
        table[f"{case} {code} {engine}"] = {"cold_s": round(min(r["cold_s"] for r in rs), 2),
                                            "warm_s": round(min(r["warm_s"] for r in rs), 2),
                                            "cold_cpu_s": round(min(r["cold_cpu_s"] for r in rs), 2),
                                            "warm_cpu_s": round(min(r["warm_cpu_s"] for r in rs), 2),
                                            "cold_each": [round(r["cold_s"], 2) for r in rs],
                                            "hash": rs[0]["hash"], "branches": rs[0]["branches"]}
    for case in ("pick", "long"):
        assert len({v["hash"] for k, v in table.items() if k.startswith(case)}) == 1, f"{case}: old and new differ"
    t = table
    summary = {
        "pick_new_auto_over_old_tree_cold": round(t["pick new auto"]["cold_s"] / t["pick old tree"]["cold_s"], 3),
        "pick_new_auto_over_old_tree_warm": round(t["pick new auto"]["warm_s"] / t["pick old tree"]["warm_s"], 3),
        "pick_new_auto_over_old_tree_cold_cpu": round(t["pick new auto"]["cold_cpu_s"] / t["pick old tree"]["cold_cpu_s"], 3),
        "long_new_inline_over_new_tree": round(t["long new inline"]["cold_s"] / t["long new tree"]["cold_s"], 2),
        "long_old_inline_over_old_tree": round(t["long old inline"]["cold_s"] / t["long old tree"]["cold_s"], 2),
        "load_1min": [round(x, 2) for x in (min(load), max(load))],
        "episodes": episodes, "repeat": args.repeat, "uptime": subprocess.run(["uptime"], capture_output=True,
                                                                             text=True).stdout.strip()}
    if args.json:
        print(json.dumps({"runs": table, "summary": summary}, indent=1))
    else:
        for k, v in table.items():
            print(f"{k:20s} cold {v['cold_s']:6.2f} s ({v['cold_cpu_s']:.2f} CPU s)  warm {v['warm_s']:6.2f} s  each {v['cold_each']}  "
                  f"{v['branches']} branches  {v['hash']}")
        for k, v in summary.items():
            print(f"{k}: {v}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
