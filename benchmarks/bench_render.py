"""How long a 4-panel, 300-step LunarLander-v3 grid video takes to render and encode (no cache).

The paths come from Gymnasium's scripted lander controller, so the benchmark needs no trained agent
and is the same on every machine: the original from seed 7, and three branches forced at step 10
(each alternative action held for 10 steps, then the controller again), all cut at 300 steps. The
clip starts at step 0 (10 steps of lead-in) and runs to step 300.

    python benchmarks/bench_render.py [--json] [--repeat N]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

ENV_ID = "LunarLander-v3"
SEED = 7
SPLIT = 10
HOLD = 10
STEPS = 300
TARGET_S = 10.0


def scripted_paths():
    import numpy as np
    from gymnasium.envs.box2d.lunar_lander import heuristic

    from xrl_core.envs.spec import get_env_spec, make_env
    from xrl_core.render import RenderPath

    spec = get_env_spec(ENV_ID)

    def play(forced: int | None, label: str) -> RenderPath:
        env = make_env(ENV_ID)
        obs, _ = env.reset(seed=SEED)
        actions, rewards, terminated, truncated = [], [], False, False
        for t in range(STEPS):
            forcing = forced is not None and SPLIT <= t < SPLIT + HOLD
            a = forced if forcing else int(heuristic(env.unwrapped, obs))
            obs, r, terminated, truncated, _ = env.step(a)
            actions.append(a)
            rewards.append(float(r))
            if terminated or truncated:
                break
        env.close()
        return RenderPath(label, SEED, np.asarray(actions), np.asarray(rewards), terminated, truncated,
                          None if forced is None else SPLIT)

    original = play(None, "original (scripted)")
    taken = int(original.actions[SPLIT])
    branches = [play(k, spec.action_names[k]) for k in range(spec.n_actions) if k != taken]
    return [original, *branches]


def measure(paths, fmt: str, workers: int | None) -> dict:
    from xrl_core.render import compose_grid_video, plan_grid_video
    from xrl_core.render.panels import default_workers

    plan = plan_grid_video(ENV_ID, paths, SPLIT, fmt=fmt)
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / f"bench.{fmt}"
        started = time.perf_counter()
        compose_grid_video(ENV_ID, paths, SPLIT, out, cache=False, workers=workers)
        elapsed = time.perf_counter() - started
        size = out.stat().st_size
    panel_frames = sum(len(plan.panel_steps(i)) for i in range(len(paths)))
    return {
        "format": fmt,
        "workers": workers if workers is not None else f"auto={default_workers(plan)}",
        "seconds": round(elapsed, 2),
        "video_frames": plan.n_frames,
        "panel_frames_rendered": panel_frames,
        "panel_frames_per_s": round(panel_frames / elapsed, 1),
        "frame_size": list(plan.frame_size),
        "bytes": size,
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", action="store_true", help="print the figures as JSON")
    parser.add_argument("--repeat", type=int, default=1, metavar="N", help="runs per setting; the best counts")
    args = parser.parse_args(argv)
    os.environ["XRL_NO_CACHE"] = "1"

    paths = scripted_paths()
    settings = [("mp4", None), ("mp4", 2), ("gif", None)]
    rows = []
    for fmt, workers in settings:
        runs = [measure(paths, fmt, workers) for _ in range(max(1, args.repeat))]
        rows.append(min(runs, key=lambda r: r["seconds"]))
    report = {
        "env": ENV_ID,
        "panels": len(paths),
        "timeline_steps": STEPS + 1,
        "path_lengths": [p.length for p in paths],
        "cpu_count": os.cpu_count(),
        "load_average_1min": round(os.getloadavg()[0], 2),
        "target_seconds": TARGET_S,
        "results": rows,
    }
    if args.json:
        print(json.dumps(report, indent=2))
        return 0
    print(f"{ENV_ID}: {len(paths)} panels, steps 0..{STEPS}, path lengths {report['path_lengths']},"
          f" {report['cpu_count']} cores, load {report['load_average_1min']}")
    for r in rows:
        verdict = "ok" if r["seconds"] < TARGET_S else "SLOWER THAN TARGET"
        print(f"  {r['format']:<4} workers={r['workers']!s:<6} {r['seconds']:6.2f} s  {r['video_frames']} frames"
              f" {r['frame_size'][1]}x{r['frame_size'][0]}, {r['panel_frames_rendered']} panel frames"
              f" ({r['panel_frames_per_s']}/s), {r['bytes'] / 1e6:.2f} MB  [{verdict}: target < {TARGET_S:.0f} s]")
    return 0


if __name__ == "__main__":
    sys.exit(main())
