"""Counterfactual engine speed against a naive loop and the raw env step rate.

On the top LunarLander-v3 trajectory of the bundled during-training dataset (the paper's
selection under the v_goal metric), every step a branch point, every alternative action:

- engine: ``generate_counterfactuals`` (``auto``: the tree engine here; ``--engine`` picks others);
- naive: one branch at a time, prefix replay, one ``model.predict`` call per step (measured on
  a sample of branch points, its rate is steps per second of branch play);
- raw: env steps per second with random actions on one core.

Usage: python benchmarks/bench_counterfactuals.py [--env ID] [--json] [--naive-branches N] [--engine E[,E...]] [--floor]
       [--episode ID|longest] [--every N]

``--engine`` times one or more of ``auto``, ``inline`` (prefix replay per branch, worker shards),
``tree`` (a walker follows the episode once and forks a copy per group of branches, which plays
them with a certified numpy copy of the policy) and ``server`` (a forked copy per branch, actions
sent each tick) on the same branches, and checks they agree bit for bit; ``both`` is
``inline,server``. The summary figures are the last engine's.

``--episode`` branches another episode of the dataset (``longest``: the longest), ``--every N`` every
N-th step instead of every step.

``--repeat N`` times the raw rate, every engine and the naive loop N times, interleaved, and keeps
the best of each (the least disturbed run; every engine's walls are listed too).

``--floor`` measures the env work alone of the engine's own branches: on one core, each worker's
share of them restored (reset + prefix replay) and stepped with the actions they took, in
lockstep order with as many live at once as the engine has, no policy and no bookkeeping. Its
time over the workers is the least wall time any engine that restores states by replay could
take here; without the replay, what a free exact copy of a state would allow.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from xrl_core.agents.agent import load_agent  # noqa: E402
from xrl_core.data.assets import bundled  # noqa: E402
from xrl_core.counterfactuals.records import (  # noqa: E402
    CounterfactualConfig,
    alternative_indices,
    default_workers,
    generate_counterfactuals,
)
from xrl_core.data.dataset import load_dataset  # noqa: E402
from xrl_core.envs.spec import make_env  # noqa: E402


def pick_trajectory(agent, ds, metric: str):
    """The paper's pick: the best outcome among the top-5 under ``metric``."""
    from xrl_core.metrics import Scorer

    pick = Scorer(agent, ds, "tabular").score_dataset(metric).select(5)
    return ds.by_id(pick.episode_id)


def raw_env_rate(env_id: str, steps: int = 20_000) -> float:
    env = make_env(env_id)
    env.action_space.seed(0)
    env.reset(seed=0)
    actions = [env.action_space.sample() for _ in range(steps)]
    started = time.perf_counter()
    for a in actions:
        _, _, term, trunc, _ = env.step(a)
        if term or trunc:
            env.reset()
    return steps / (time.perf_counter() - started)


def naive_rate(agent, traj, branch_steps) -> tuple[float, int]:
    """One branch at a time: reset + prefix replay, then one predict call per step."""
    spec = agent.spec
    steps = 0
    started = time.perf_counter()
    for t in branch_steps:
        for k in alternative_indices(spec, traj.actions[t]):
            env = make_env(spec.id)
            obs, _ = env.reset(seed=traj.seed)
            for a in traj.actions[:t]:
                obs, *_ = env.step(a)
            obs, _, term, trunc, _ = env.step(spec.env_action(k))
            steps += 1
            while not (term or trunc):
                action, _ = agent.model.predict(obs, deterministic=True)
                obs, _, term, trunc, _ = env.step(action)
                steps += 1
            env.close()
    return steps / (time.perf_counter() - started), steps


def env_floor(spec, traj, res, workers: int, batch: int) -> dict:
    """The env work alone of ``res``'s branches (module doc, ``--floor``), per worker, one core."""
    from xrl_core.envs.replay import restore_state

    branches = sorted(res.branches, key=lambda b: (b.step, b.action_index, b.sample))
    restore_s = step_s = 0.0
    for w in range(workers):
        share = branches[w::workers]  # the engine's cut: interleaved shards
        for start in range(0, len(share), batch):
            started = time.perf_counter()
            live = [(restore_state(traj, b.step, spec.id)[0], b.actions[b.step:].tolist() if not spec.is_continuous
                     else list(b.actions[b.step:])) for b in share[start:start + batch]]
            restore_s += time.perf_counter() - started
            started = time.perf_counter()
            for i in range(max(len(acts) for _, acts in live)):
                for env, acts in live:
                    if i < len(acts):
                        env.step(acts[i])
            step_s += time.perf_counter() - started
            for env, _ in live:
                env.close()
    steps = res.branch_env_steps
    return {"restore_s": round(restore_s, 2), "branch_step_s": round(step_s, 2),
            "best_wall_s": round((restore_s + step_s) / workers, 2),
            "best_steps_per_s": round(steps / ((restore_s + step_s) / workers), 1),
            "best_wall_without_replay_s": round(step_s / workers, 2),
            "best_steps_per_s_without_replay": round(steps / (step_s / workers), 1)}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env", default="LunarLander-v3")
    p.add_argument("--metric", default="v_goal")
    p.add_argument("--naive-branches", type=int, default=12, help="branch points sampled for the naive loop")
    p.add_argument("--json", action="store_true")
    p.add_argument("--engine", default="auto",
                   help="auto, inline, tree, or several joined by commas (both: inline,tree); default auto")
    p.add_argument("--floor", action="store_true", help="also time the env work alone (module doc)")
    p.add_argument("--episode", default=None, help="an episode id of the dataset, or 'longest' (default: the v_goal pick)")
    p.add_argument("--every", type=int, default=1, help="branch every N-th step (default: every step)")
    p.add_argument("--repeat", type=int, default=1,
                   help="time everything N times, interleaved, and keep the best of each (default 1)")
    args = p.parse_args()

    b = bundled(args.env)
    agent = load_agent(b.agent, args.env)
    ds = load_dataset(b.dataset("training"), env_id=args.env)
    if args.episode == "longest":
        traj = max(ds.trajectories, key=lambda t: t.length)
    elif args.episode is not None:
        traj = ds.by_id(int(args.episode))
    else:
        traj = pick_trajectory(agent, ds, args.metric)
    branch_steps = "all" if args.every == 1 else tuple(range(0, traj.length, args.every))

    engines = ["inline", "tree"] if args.engine == "both" else args.engine.split(",")
    timed, walls, raws = {}, {name: [] for name in engines}, []
    for _ in range(args.repeat):  # interleaved, so that a noisy spell hits every engine alike
        raws.append(raw_env_rate(args.env))
        for name in engines:
            started = time.perf_counter()
            # The mode, as measured before the null branches (which these runs play too: in branch_env_steps).
            res = generate_counterfactuals(agent, traj, CounterfactualConfig(branch_steps=branch_steps, stochastic=False),
                                           engine=name)
            walls[name].append(time.perf_counter() - started)
            timed[name] = (res, min(walls[name]))
    raw = max(raws)
    first = timed[engines[0]][0]
    for name in engines[1:]:
        other = timed[name][0]
        assert all(np.array_equal(x.actions, y.actions) and np.array_equal(x.rewards, y.rewards)
                   for x, y in zip(first.branches, other.branches, strict=True)), f"{name} disagrees with {engines[0]}"
    res, engine_wall = timed[engines[-1]]
    engine_rate = res.branch_env_steps / engine_wall
    sample = np.linspace(0, traj.length - 1, args.naive_branches).astype(int)
    naive, naive_steps = max(naive_rate(agent, traj, sample) for _ in range(args.repeat))
    workers = default_workers()
    out = {
        "env_id": args.env,
        "episode_id": traj.episode_id,
        "trajectory_length": traj.length,
        "trajectory_return": traj.episode_return,
        "every": args.every,
        "branches": len(res.branches),
        "branch_env_steps": res.branch_env_steps,
        "replay_env_steps": res.replay_env_steps,
        "engine_wall_s": round(engine_wall, 2),
        "engine_steps_per_s": round(engine_rate, 1),
        # With the env steps spent replaying prefixes to restore exact states (LunarLander has no
        # faster exact route), which the branch rate above leaves out.
        "engine_total_env_steps_per_s": round((res.branch_env_steps + res.replay_env_steps) / engine_wall, 1),
        "naive_steps_per_s": round(naive, 1),
        "naive_sampled_steps": naive_steps,
        "raw_env_steps_per_s": round(raw, 1),
        "cores": os.cpu_count(),
        "workers": workers,
        "speedup": round(engine_rate / naive, 2),
        "fraction_of_raw_times_cores": round(engine_rate / (raw * (os.cpu_count() or 1)), 3),
        "engine": engines[-1],
        "repeat": args.repeat,
        "by_engine": {n: {"wall_s": round(w, 2), "wall_s_each": [round(x, 2) for x in walls[n]], "branch_steps_per_s": round(r.branch_env_steps / w, 1),
                          "replay_env_steps": r.replay_env_steps,
                          "fraction_of_raw_times_cores": round(r.branch_env_steps / w / (raw * (os.cpu_count() or 1)), 3),
                          "speedup": round(r.branch_env_steps / w / naive, 2)} for n, (r, w) in timed.items()},
        "targets": {"speedup >= 10": engine_rate / naive >= 10,
                    "engine >= 0.75 * raw * cores": engine_rate >= 0.75 * raw * (os.cpu_count() or 1)},
    }
    if args.floor:
        from xrl_core.engines.lockstep import BATCH

        floor = env_floor(agent.spec, traj, res, workers, BATCH)
        cap = raw * (os.cpu_count() or 1)
        floor["best_fraction_of_raw_times_cores"] = round(floor["best_steps_per_s"] / cap, 3)
        floor["best_fraction_without_replay"] = round(floor["best_steps_per_s_without_replay"] / cap, 3)
        floor["engine_over_best"] = round(engine_rate / floor["best_steps_per_s"], 3)
        out["floor"] = floor
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        for k, v in out.items():
            print(f"{k:>28}: {v}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
