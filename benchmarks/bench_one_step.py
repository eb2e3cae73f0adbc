"""Counterfactuals + video of one step, as the dashboard makes them, for every bundled env (issue 15: < 5 s).

For each env: the paper's pick under v_goal on the bundled training dataset, its most critical step,
every alternative action branched there (by the policy that acted, as the dashboard does by default),
then the side-by-side MP4. The agent load and the scoring are done first and not timed; the disk cache
is off (XRL_NO_CACHE=1), so the branches and the video are computed, not read back.

    python benchmarks/bench_one_step.py --json
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
os.environ["XRL_NO_CACHE"] = "1"


def measure(env_id: str) -> dict:
    from xrl_core.agents.agent import load_agent
    from xrl_core.data.assets import bundled
    from xrl_core.counterfactuals.records import CounterfactualConfig
    from xrl_core.data.dataset import load_dataset
    from xrl_core.metrics import Scorer
    from xrl_core.explain.pipeline import explain
    from xrl_core.counterfactuals.policies import resolve_policy_source
    from xrl_core.render.video import counterfactual_video

    assets = bundled(env_id)
    agent = load_agent(assets.agent, env_id)
    dataset = load_dataset(assets.dataset("training"))
    scorer = Scorer(agent, dataset)
    scores = scorer.score_dataset("v_goal")
    pick = scores.select(5)
    own = scores.by_id(pick.episode_id)
    step = int(own.critical_steps(1)[0]) if hasattr(own, "critical_steps") else int(own.importance.argmax())
    source = resolve_policy_source(agent, dataset, None)
    traj = dataset.by_id(pick.episode_id)
    started = time.perf_counter()
    result = explain(scorer, "v_goal", episode_id=pick.episode_id, config=CounterfactualConfig(branch_steps=(step,)),
                     scores=scores, policy=source).result
    branched = time.perf_counter()
    video = counterfactual_video(result, traj, step)
    done = time.perf_counter()
    return {"env_id": env_id, "episode_id": pick.episode_id, "step": step, "branches": len(result.branches),
            "branch_steps": int(sum(b.length for b in result.branches)), "branches_s": round(branched - started, 2),
            "video_s": round(done - branched, 2), "total_s": round(done - started, 2),
            "video_bytes": Path(video).stat().st_size, "target_s": 5.0, "meets_target": done - started < 5.0}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env", action="append", help="env id (default: the three bundled ones)")
    p.add_argument("--json", action="store_true")
    args = p.parse_args()
    envs = args.env or ["Acrobot-v1", "LunarLander-v3", "LunarLanderContinuous-v3"]
    out = {"load_average_before": [round(x, 2) for x in os.getloadavg()], "cpus": os.cpu_count(),
           "runs": [measure(e) for e in envs]}
    out["load_average_after"] = [round(x, 2) for x in os.getloadavg()]
    print(json.dumps(out, indent=2) if args.json else "\n".join(
        f"{r['env_id']}: {r['total_s']} s ({r['branches']} branches, {r['branches_s']} s; video {r['video_s']} s)"
        for r in out["runs"]))


if __name__ == "__main__":
    main()
