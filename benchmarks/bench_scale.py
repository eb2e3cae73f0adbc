"""Scoring and ranking large datasets: time and peak memory at 0.1M, 1M (and 10M) steps.

The large datasets are **concatenations** of the bundled during-training dataset's real episodes
(copies with re-numbered episode ids, the last copy cut at an episode boundary), written into a
temp dir (never committed) in row groups as :func:`xrl_core.data.dataset.save_dataset` writes them.
Every size is measured in its own subprocess, so the peak resident memory (``ru_maxrss``) is that
size's alone; ``baseline_rss_mb`` is the same process after imports and the agent load, before any
episode is read.

- ``stream``: :func:`xrl_core.metrics.streaming.stream_scores` (the default metric, tabular Q, every
  pass) and the ranking it gives.
- ``memory``: ``load_dataset`` + ``Scorer.score_dataset`` + the ranking, the whole file in memory.
- ``dashboard`` (one size, ``--dashboard-size``): the core calls the Overview and Ranking pages make,
  cold (nothing cached: read the file, fit, score, rows) and warm (the ranking stored on disk, as a
  relaunch or a second visit finds it).

    python benchmarks/bench_scale.py [--env ID] [--sizes 100000,1000000] [--modes stream,memory]
                                     [--chunk-episodes N] [--dashboard-size 1000000] [--json]

``per_step_us`` (wall time per step) and ``ratio_to_previous`` (time ratio against the previous size,
next to its step ratio) show how the cost grows. The load average before and after every run is
recorded: the machine is shared and the figures move with it.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


def _load() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


def make_concatenated(env_id: str, steps: int, out: Path) -> dict:
    """A dataset of at least ``steps`` steps made by concatenating the bundled training episodes."""
    import numpy as np
    import pyarrow as pa
    import pyarrow.parquet as pq

    from xrl_core.data.assets import bundled
    from xrl_core.data.dataset.parquet import row_group_bounds

    source = pq.read_table(bundled(env_id).dataset("training"))
    lengths = source.column("length").to_numpy()
    ids = source.column("episode_id").to_numpy()
    stride = int(ids.max()) + 1
    written, episodes, copy = 0, 0, 0
    floats = ["observations.list.element.list.element", "rewards.list.element"]
    if pa.types.is_list(source.schema.field("actions").type.value_type):
        floats.append("actions.list.element.list.element")
    with pq.ParquetWriter(out, source.schema, compression="zstd", compression_level=3, use_compliant_nested_type=True,
                          use_byte_stream_split=floats, use_dictionary=["policy"], write_page_checksum=True) as w:
        while written < steps:
            need = steps - written
            n = len(lengths) if lengths.sum() <= need else int(np.searchsorted(np.cumsum(lengths), need) + 1)
            part = source.slice(0, n).set_column(0, "episode_id", pa.array(ids[:n] + copy * stride, pa.int64()))
            for a, b in row_group_bounds(lengths[:n]):
                w.write_table(part.slice(a, b - a), row_group_size=b - a)
            written += int(lengths[:n].sum())
            episodes += n
            copy += 1
    return {"steps": written, "episodes": episodes, "copies": copy, "file_mb": round(out.stat().st_size / 2**20, 1)}


# -- one measurement, in a child process -------------------------------------------------------------
def _rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # Linux: KiB


def child(mode: str, env_id: str, path: str, chunk: int) -> dict:
    os.environ["XRL_NO_CACHE"] = "1"  # cold: no agent outputs or rankings from an earlier run
    from xrl_core.agents.agent import load_agent
    from xrl_core.data.assets import bundled

    agent = load_agent(bundled(env_id).agent, env_id)
    base = _rss_mb()
    start = time.perf_counter()
    if mode == "stream":
        from xrl_core.metrics.streaming import stream_scores

        scores = next(iter(stream_scores(agent, path, ["v_goal"], chunk_episodes=chunk).values()))
        ranked = scores.ranking()
    else:
        from xrl_core.data.dataset import load_dataset
        from xrl_core.metrics import Scorer

        scores = Scorer(agent, load_dataset(path, env_id)).score_dataset("v_goal")
        ranked = scores.ranking()
    wall = time.perf_counter() - start
    return {"mode": mode, "wall_s": round(wall, 2), "peak_rss_mb": round(_rss_mb(), 1), "baseline_rss_mb": round(base, 1),
            "episodes": len(ranked), "top_episode": ranked[0].episode_id}


def _overview_visit(visit, timed, agent, env_id, path, choice) -> list:
    """One visit of the Overview page's core calls; returns the ranking rows."""
    from xrl_core.explain import ranking_store, ui_records
    from xrl_core.data.dataset import load_dataset
    from xrl_core.explain.metric_choice import make_scorer, score_choice
    from xrl_core.data.summary import dataset_summary

    ds = timed(f"{visit}_read_dataset_s", lambda: load_dataset(path, env_id))
    key = timed(f"{visit}_content_key_s", lambda: ranking_store.ranking_cache_key(agent.sha256, ds.content_key(), choice))
    stored = ranking_store.stored_ranking(key)
    if stored is None:
        scorer = timed(f"{visit}_fit_s", lambda: make_scorer(agent, ds, choice))
        scores = timed(f"{visit}_score_s", lambda: score_choice(scorer, choice))
        stored = timed(f"{visit}_rows_and_store_s", lambda: ranking_store.cached_ranking(
            key, lambda: ranking_store.ranking_payload(ds, scores)))
    else:
        stored = timed(f"{visit}_stored_ranking_s", lambda: ranking_store.stored_ranking(key))
    rows = stored["rows"]
    timed(f"{visit}_page_s", lambda: (dataset_summary(ds), ui_records.pick_record(rows, 5),
                                      ui_records.top_k_report(agent.spec, rows, 5)))
    return rows


def dashboard_child(env_id: str, path: str, cache: str) -> dict:
    """The Overview page's core calls (dashboard/state.py: load_ranking, then the page itself), timed."""
    os.environ["XRL_CACHE_DIR"] = cache
    os.environ.pop("XRL_NO_CACHE", None)
    from xrl_core.agents.agent import load_agent
    from xrl_core.data.assets import bundled
    from xrl_core.explain.metric_choice import MetricChoice

    t = {}
    choice = MetricChoice.make()

    def timed(name, fn):
        s = time.perf_counter()
        out = fn()
        t[name] = round(time.perf_counter() - s, 3)
        return out

    agent = load_agent(bundled(env_id).agent, env_id)
    rows = []
    for visit in ("cold", "warm"):
        rows = _overview_visit(visit, timed, agent, env_id, path, choice)
        t[f"{visit}_total_s"] = round(sum(v for k, v in t.items() if k.startswith(visit)), 3)
    t["episodes"] = len(rows)
    t["peak_rss_mb"] = round(_rss_mb(), 1)
    return t


def apptest_child(env_id: str, path: str, cache: str, root: str) -> dict:
    """The Overview page, then the Ranking page, through Streamlit's AppTest with ``path`` as the
    env's training dataset (an assets root under ``root`` that links the bundled agent)."""
    from xrl_core.data.assets import bundled

    folder = Path(root) / env_id
    if not folder.exists():
        folder.mkdir(parents=True)
        src = bundled(env_id)
        for name in ("agent.zip", "manifest.json", "checkpoints.npz", "frozen.parquet"):
            if (src.folder / name).exists():
                os.symlink(src.folder / name, folder / name)
        os.symlink(path, folder / "training.parquet")
    os.environ.update(XRL_ASSETS=root, XRL_CACHE_DIR=cache, SDL_VIDEODRIVER="dummy")
    os.environ.pop("XRL_NO_CACHE", None)
    from streamlit.testing.v1 import AppTest

    app = str(Path(__file__).resolve().parent.parent / "dashboard" / "app.py")
    at = AppTest.from_file(app, default_timeout=900)
    at.session_state["env"] = env_id
    t = {}

    def timed(name):
        s = time.perf_counter()
        at.run()
        t[name] = round(time.perf_counter() - s, 2)
        if at.exception:
            raise RuntimeError(at.exception[0].value)

    timed("overview_first_s")
    timed("overview_rerun_s")
    at.switch_page("views/ranking.py")
    timed("ranking_first_s")
    timed("ranking_rerun_s")
    t["ranking_rows"] = len(at.dataframe[0].value) if at.dataframe else None
    t["peak_rss_mb"] = round(_rss_mb(), 1)
    return t


def run_child(args: list[str]) -> dict:
    cmd = [sys.executable, __file__, "--child", *args]
    before = _load()
    out = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if out.returncode != 0:
        return {"error": (out.stderr.strip().splitlines() or ["failed"])[-1], "load_before": before}
    res = json.loads(out.stdout.strip().splitlines()[-1])
    res["load_before"], res["load_after"] = before, _load()
    return res


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--env", default="LunarLander-v3")
    p.add_argument("--sizes", default="100000,1000000", help="steps per dataset, comma-separated (e.g. 100000,1000000,10000000)")
    p.add_argument("--modes", default="stream,memory")
    p.add_argument("--chunk-episodes", type=int, default=256)
    p.add_argument("--dashboard-size", type=int, default=1000000, help="steps of the dataset the dashboard is timed on (0: skip)")
    p.add_argument("--workdir", help="where the datasets are written (default: a temp dir, removed after)")
    p.add_argument("--json", action="store_true")
    p.add_argument("--child", nargs="+", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.child:
        kind, *rest = args.child
        if kind == "dashboard":
            res = dashboard_child(*rest)
        elif kind == "apptest":
            res = apptest_child(*rest)
        else:
            res = child(kind, rest[0], rest[1], int(rest[2]))
        print(json.dumps(res))
        return 0

    sizes = [int(float(s)) for s in args.sizes.split(",") if s]
    modes = [m for m in args.modes.split(",") if m]
    tmp = tempfile.TemporaryDirectory(prefix="xrl-bench-scale-") if not args.workdir else None
    work = Path(args.workdir or tmp.name)
    work.mkdir(parents=True, exist_ok=True)
    result = {"env_id": args.env, "cpu_count": os.cpu_count(), "chunk_episodes": args.chunk_episodes,
              "load_average_before": _load(), "datasets": "concatenations of the bundled training episodes"
              " (re-numbered ids), generated in a temp dir", "runs": []}
    paths = {}
    try:
        for size in sorted(set(sizes + ([args.dashboard_size] if args.dashboard_size else []))):
            path = work / f"{args.env}-{size}.parquet"
            s = time.perf_counter()
            facts = make_concatenated(args.env, size, path)
            facts["make_s"] = round(time.perf_counter() - s, 1)
            paths[size] = (path, facts)
        prev = {}
        for size in sizes:
            path, facts = paths[size]
            for mode in modes:
                res = run_child([mode, args.env, str(path), str(args.chunk_episodes)])
                res.update(size=size, **{k: facts[k] for k in ("steps", "episodes", "file_mb")})
                if "wall_s" in res:
                    res["per_step_us"] = round(res["wall_s"] / facts["steps"] * 1e6, 3)
                    if mode in prev:
                        p_steps, p_wall = prev[mode]
                        res["steps_ratio_to_previous"] = round(facts["steps"] / p_steps, 2)
                        res["time_ratio_to_previous"] = round(res["wall_s"] / p_wall, 2)
                    prev[mode] = (facts["steps"], res["wall_s"])
                result["runs"].append(res)
                if not args.json:
                    print(json.dumps(res))
        if args.dashboard_size:
            path, facts = paths[args.dashboard_size]
            cache = work / "dashboard-cache"
            res = run_child(["dashboard", args.env, str(path), str(cache)])
            res.update(size=args.dashboard_size, steps=facts["steps"])
            result["dashboard"] = res
            # The pages themselves: a first launch (nothing cached) and a relaunch (the ranking on disk).
            pages = {}
            for visit in ("launch", "relaunch"):
                pages[visit] = run_child(["apptest", args.env, str(path), str(work / "apptest-cache"),
                                          str(work / "apptest-assets")])
            result["dashboard_pages"] = pages
    finally:
        if tmp is not None:
            tmp.cleanup()
    result["load_average_after"] = _load()
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        print(json.dumps(result.get("dashboard"), indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
