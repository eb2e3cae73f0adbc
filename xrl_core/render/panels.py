"""Panel frames of a grid video, streamed: in this process, or in spawned workers that send chunks back."""

from __future__ import annotations

import os
from collections.abc import Iterator, Sequence

import queue as queue_mod

from xrl_core.engines.executors import process_context
from xrl_core.render.frames import iter_frames_at
from xrl_core.render.paths import RenderPath
from xrl_core.render.plan import GridPlan

# Below this many frames in total, starting worker processes costs more than it saves.
PARALLEL_MIN_FRAMES = 400


# Render workers need a second core. Measured on the 2-core reference machine (quiet, 2026-12-13, with
# the preloaded forkserver of xrl_core.engines.executors): two workers beat one process on every bundled env,
# 4.3 s against 5.2-5.5 s for the continuous lander's 9 panels, 2.4-2.5 s against 2.7-2.9 s for 4
# panels (benchmarks/bench_one_step.py; docs/RENDERING.md). Above that, ffmpeg and the main process
# keep two cores busy, so the workers get the rest.
PARALLEL_MIN_CPUS = 2


def _panel_stream(env_id: str, paths: Sequence[RenderPath], timeline: Sequence[int], scale: float):
    """Per timeline entry, one item per path: its new frame, or None when it shows the same step again."""
    iters = [iter_frames_at(env_id, p, [min(s, p.length) for s in timeline], scale) for p in paths]
    shown = [-1] * len(paths)
    for s in timeline:
        out = []
        for i, p in enumerate(paths):
            need = min(s, p.length)
            if need == shown[i]:
                out.append(None)
                continue
            step, frame = next(iters[i])
            shown[i] = step
            out.append(frame)
        yield out


def _worker_main(env_id, paths, timeline, scale, out_queue, chunk) -> None:
    try:
        batch = []
        for item in _panel_stream(env_id, paths, timeline, scale):
            batch.append(item)
            if len(batch) == chunk:
                out_queue.put(("frames", batch))
                batch = []
        if batch:
            out_queue.put(("frames", batch))
        out_queue.put(("done", None))
    except BaseException as exc:  # handed to the parent, which raises it
        out_queue.put(("error", exc))


def _remote_stream(process, in_queue) -> Iterator[list]:
    while True:
        try:
            kind, payload = in_queue.get(timeout=1.0)
        except queue_mod.Empty:
            if not process.is_alive():
                raise RuntimeError(f"a render worker died (exit code {process.exitcode})") from None
            continue
        if kind == "error":
            raise payload
        if kind == "done":
            return
        yield from payload


def _assign(paths: Sequence[RenderPath], workers: int) -> list[list[int]]:
    """Panel indices per worker, longest paths first to the least loaded worker."""
    groups: list[list[int]] = [[] for _ in range(workers)]
    load = [0] * workers
    for i in sorted(range(len(paths)), key=lambda i: -paths[i].length):
        w = load.index(min(load))
        groups[w].append(i)
        load[w] += paths[i].length
    return [g for g in groups if g]


def default_workers(plan: GridPlan) -> int:
    total = sum(len(plan.panel_steps(i)) for i in range(len(plan.paths)))
    cpus = os.cpu_count() or 1
    if len(plan.paths) < 2 or total < PARALLEL_MIN_FRAMES or cpus < PARALLEL_MIN_CPUS:
        return 1
    return max(1, min(max(2, cpus - 2), len(plan.paths)))


def _panel_frames(plan: GridPlan, workers: int | None) -> Iterator[list]:
    """Per frame of the plan, one new-frame-or-None per panel, in panel order."""
    workers = default_workers(plan) if workers is None else max(1, int(workers))
    workers = min(workers, len(plan.paths))
    if workers == 1:
        yield from _panel_stream(plan.env_id, plan.paths, plan.timeline, plan.panel_scale)
        return

    # The one start-method policy: fork from the single-threaded CLI, a forkserver in the threaded dashboard.
    ctx = process_context()
    groups = _assign(plan.paths, workers)
    procs, streams = [], []
    try:
        for group in groups:
            q = ctx.Queue(maxsize=4)
            proc = ctx.Process(
                target=_worker_main,
                args=(plan.env_id, [plan.paths[i] for i in group], plan.timeline, plan.panel_scale, q, 16),
                daemon=True,
            )
            proc.start()
            procs.append((proc, q))
            streams.append(_remote_stream(proc, q))
        for parts in zip(*streams):
            out = [None] * len(plan.paths)
            for group, items in zip(groups, parts):
                for i, frame in zip(group, items):
                    out[i] = frame
            yield out
    finally:
        for proc, q in procs:
            if proc.is_alive():
                proc.terminate()
            proc.join(timeout=5)
            q.close()
            q.cancel_join_thread()
