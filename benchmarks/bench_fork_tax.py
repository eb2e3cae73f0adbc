"""What an env step costs in a forked copy of the env, the exact-copy route for Box2D worlds.

A Box2D world cannot be copied inside a process, so the only exact copy of a LunarLander state is
a forked process. An engine that branches by fork keeps one process per live branch and, to batch
the policy's calls, wakes each of them once a tick. This measures that pattern without a policy:
N processes forked from one env (30 steps into an episode), woken one after the other by a pipe,
each stepping its env once per round; against the same env stepped in this process.

Reported: the env step's own time measured inside the children, and the wall time of a round
trip (wake, step, answer) per step, for N = 1, 4, 32, 128.

Usage: python benchmarks/bench_fork_tax.py [--env ID] [--rounds R] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import struct
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from xrl_core.envs.spec import make_env  # noqa: E402


def _fresh(env_id: str, warm_steps: int = 30):
    env = make_env(env_id, checked=False)
    env.reset(seed=3)
    for _ in range(warm_steps):
        env.step(_action(env))
    return env


def _action(env):
    """A fixed action: the first of a discrete set, the zero vector of a box."""
    return 0 if hasattr(env.action_space, "n") else env.action_space.low * 0


def in_process(env_id: str, rounds: int) -> float:
    """µs an env step, one env stepped ``rounds`` times here (reset when its episode ends)."""
    env, total = _fresh(env_id), 0.0
    a = _action(env)
    for _ in range(rounds):
        started = time.perf_counter()
        _, _, term, trunc, _ = env.step(a)
        total += time.perf_counter() - started
        if term or trunc:
            env = _fresh(env_id)
    return total / rounds * 1e6


def forked(env_id: str, n: int, rounds: int) -> dict:
    env = _fresh(env_id)
    a = _action(env)
    pipes = []
    for _ in range(n):
        go_r, go_w = os.pipe()
        done_r, done_w = os.pipe()
        if os.fork() == 0:  # pragma: no cover - child
            total, steps = 0.0, 0
            while os.read(go_r, 1) == b"s":
                started = time.perf_counter()
                _, _, term, trunc, _ = env.step(a)
                total += time.perf_counter() - started
                steps += 1
                if term or trunc:
                    env.reset(seed=3)
                os.write(done_w, b"x")
            os.write(done_w, struct.pack("<d", total / max(steps, 1) * 1e6))
            os._exit(0)
        os.close(go_r)
        os.close(done_w)
        pipes.append((go_w, done_r))
    started = time.perf_counter()
    for _ in range(rounds):
        for go_w, done_r in pipes:
            os.write(go_w, b"s")
            os.read(done_r, 1)
    wall = time.perf_counter() - started
    inside = []
    for go_w, done_r in pipes:
        os.write(go_w, b"q")
        inside.append(struct.unpack("<d", os.read(done_r, 8))[0])
        os.close(go_w)
        os.close(done_r)
    for _ in pipes:
        os.wait()
    return {"processes": n, "env_step_us": round(sum(inside) / n, 1), "round_trip_us": round(wall / rounds / n * 1e6, 1)}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env", default="LunarLander-v3")
    p.add_argument("--rounds", type=int, default=200)
    p.add_argument("--json", action="store_true")
    args = p.parse_args()
    out = {"env_id": args.env, "load_before": os.getloadavg()[0],
           "in_process_env_step_us": round(in_process(args.env, 2000), 1),
           "forked": [forked(args.env, n, args.rounds) for n in (1, 4, 32, 128)],
           "load_after": os.getloadavg()[0]}
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        print(f"{args.env}: an env step in this process {out['in_process_env_step_us']} µs")
        for r in out["forked"]:
            print(f"  {r['processes']:>4} forked processes: env step {r['env_step_us']} µs inside,"
                  f" {r['round_trip_us']} µs a step with the wake-up and the answer")
    return 0


if __name__ == "__main__":
    sys.exit(main())
