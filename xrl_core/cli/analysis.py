"""``xrl rank``, ``xrl inspect``, ``xrl reproduce``: importance metrics from the command line."""

from __future__ import annotations

import json
import re
import sys
from argparse import Namespace
from pathlib import Path

from xrl_core.agents.agent import load_agent
from xrl_core.cli.common import (
    SEED_MAX,
    add_backend_options,
    add_env_options,
    add_json_option,
    add_metric_options,
    add_sample_options,
    check_episode_count,
    check_range,
    executor_arg,
    load_agent_arg,
    load_dataset_arg,
    parse_metric,
    print_json,
    progress_bar,
    sample_filters,
)
from xrl_core.cli.confirm import add_yes_option, confirm_job
from xrl_core.cli.paths import FILE, FOLDER, path_role
from xrl_core.counterfactuals.job_cost import q_estimate
from xrl_core.data.assets import resolve_dataset
from xrl_core.data.dataset import load_dataset
from xrl_core.data.dataset.stream import DatasetStream
from xrl_core.data.episode_filter import describe, filter_dataset
from xrl_core.data.summary import format_share
from xrl_core.envs.spec import ENVS, get_env_spec
from xrl_core.explain.exports import ranking_export
from xrl_core.explain.report import (
    default_results_path,
    ranking_summary,
    reproduce,
    seed_summary,
    seeds_markdown,
    v_final_columns,
    write_results,
)
from xrl_core.foundations.errors import AssetNotFoundError, DatasetError, InvalidParameterError, OutputPathError
from xrl_core.foundations.io import check_writable
from xrl_core.foundations.params import parse_assignments
from xrl_core.metrics import Q_ESTIMATORS, Scorer, make_q_estimator
from xrl_core.metrics.baselines import band_text, chance_sentences, p_text
from xrl_core.metrics.intervals import MAX_DRAWS, bootstrap_intervals
from xrl_core.metrics.streaming import stream_scores


def register(sub) -> None:
    p = sub.add_parser("rank", help="rank a dataset's trajectories by importance",
                       description="Score every trajectory of the dataset under a metric and list them by"
                                   " trajectory importance I_tau, descending, with the paper's pick.")
    add_env_options(p)
    add_metric_options(p)
    p.add_argument("--top", type=int, default=10, metavar="K", help="how many to list (default 10; 0 lists all)")
    p.add_argument("--pick-from", type=int, default=5, metavar="K",
                   help="the paper's rule picks the best outcome among the top K (default 5); the top-k figures,"
                        " chance and oracle are for this K")
    add_sample_options(p)
    add_backend_options(p)
    add_json_option(p)
    add_yes_option(p)
    p.add_argument("--stream", action="store_true",
                   help="score the file a chunk of episodes at a time (for datasets too large to hold; same scores)")
    p.add_argument("--chunk-episodes", type=int, metavar="N",
                   help=f"episodes per chunk with --stream (default {DEFAULT_CHUNK_EPISODES})")
    p.set_defaults(func=cmd_rank)

    p = sub.add_parser("inspect", help="per-step Q, dQ, radical term and importance of one trajectory")
    add_env_options(p)
    p.add_argument("--trajectory", type=int, required=True, metavar="EPISODE_ID", help="episode id in the dataset")
    add_metric_options(p)
    add_json_option(p)
    add_yes_option(p)
    p.set_defaults(func=cmd_inspect)

    p = sub.add_parser("reproduce", help="the paper's tables: top-5 length, return, success and Spearman per metric",
                       description="Every metric (and kl with each reference) on the bundled datasets. Without --env"
                                   " it covers all envs, during-training and frozen datasets, and writes docs/RESULTS.md.")
    add_env_options(p, env_required=False)
    add_metric_options(p, metric=False)
    p.add_argument("--top", type=int, default=5, metavar="K", help="size of the top group (default 5, as the paper)")
    path_role(p.add_argument("--results", metavar="FILE.md",
                             help="where to write the results page (default: docs/RESULTS.md)"), "out", FILE)
    p.add_argument("--no-write", action="store_true", help="do not write the results page")
    path_role(p.add_argument("--runs", metavar="DIR",
                             help="also tabulate every training seed found in DIR/<env>/seed<S>/ (mean and range over seeds;"
                                  " `python assets/build.py --seeds 0,1,2` writes them)"), "in", FOLDER)
    add_sample_options(p)
    add_backend_options(p)
    add_json_option(p)
    add_yes_option(p)
    p.set_defaults(func=cmd_reproduce)


def _scorer(args, agent, dataset, executor=None):
    return Scorer(agent, dataset, args.q_estimator, parse_assignments(args.q_param, "--q-param"), executor=executor)


def _confirm_q(args, agent, dataset, trajectories=None) -> None:
    """The Q-estimator's cost (lookahead, rollout) said before it runs; above the threshold, asked (--yes)."""
    confirm_job(args, q_estimate(args.q_estimator, parse_assignments(args.q_param, "--q-param"), agent, dataset,
                                 trajectories))


def _metric(args):
    return parse_metric(args.metric, args.param)


def _check_choices(args) -> None:
    """Fail on a bad name before loading anything."""
    Q_ESTIMATORS[args.q_estimator](parse_assignments(args.q_param, "--q-param"))  # validates the parameters
    if getattr(args, "metric", None) is not None:
        _metric(args)


def _check_draws(args) -> None:
    if not 0 <= args.draws <= MAX_DRAWS:
        raise InvalidParameterError(f"--draws must be between 0 (no intervals) and {MAX_DRAWS}; got {args.draws}")

    check_range("--seed", args.seed, 0, SEED_MAX, why="seeds are 64-bit integers")


DEFAULT_CHUNK_EPISODES = 256
MAX_CHUNK_EPISODES = 10_000_000  # as --episodes of collect: past that a chunk no longer fits in memory anyway


def cmd_rank(args) -> int:
    if args.top < 0 or args.pick_from < 1:
        raise InvalidParameterError("--top must be 0 or more and --pick-from at least 1")
    check_episode_count("--top", args.top, least=0)
    check_episode_count("--pick-from", args.pick_from)
    _check_choices(args)
    _check_draws(args)
    filters = sample_filters(args)
    metric = _metric(args)
    if args.chunk_episodes is not None:
        check_range("--chunk-episodes", args.chunk_episodes, 1, MAX_CHUNK_EPISODES)
        if not args.stream:
            raise InvalidParameterError("--chunk-episodes sets the chunk size of --stream: add --stream, or drop"
                                        " --chunk-episodes")
    else:
        args.chunk_episodes = DEFAULT_CHUNK_EPISODES
    if getattr(args, "stream", False):
        return _rank_streamed(args, metric, filters)
    with executor_arg(args) as executor:
        agent, dataset = load_agent_arg(args), load_dataset_arg(args)
        total = len(dataset)
        dataset = filter_dataset(dataset, filters)
        _confirm_q(args, agent, dataset)
        scorer = _scorer(args, agent, dataset, executor)
        with progress_bar(len(dataset), f"scoring {metric.label}", unit="episode",
                          quiet=scorer.estimator.obs_only) as update:
            scores = scorer.score_dataset(metric, aggregate=args.aggregate, progress=update)
        intervals = None
        if args.draws:
            with progress_bar(args.draws, "bootstrap draws", unit="draw") as update:
                intervals = bootstrap_intervals(scorer, [metric], args.pick_from, args.draws, args.seed,
                                                aggregate=args.aggregate, progress=update, executor=executor)
    if args.json:
        print_json(ranking_export(scorer, scores, args.pick_from, args.top, filters, total, args.aggregate, intervals,
                                  seed=args.seed))
        return 0
    summary = ranking_summary(scorer, scores, args.pick_from, intervals, seed=args.seed)
    ranked = scores.ranking()
    shown = ranked if args.top == 0 else ranked[: args.top]
    pick = scores.select(args.pick_from)
    v_final = v_final_columns(scores)
    subset = f" (filter {describe(filters)}: {len(dataset)} of {total})" if filters else ""
    print(f"{dataset.env_id}: {len(dataset)} episodes{subset} ranked by {metric.label} ({args.aggregate}),"
          f" Q-estimator {scorer.estimator.name}")
    print(f"{'rank':>4} {'episode':>8} {'importance':>12} {'return':>9} {'length':>6} {'|V(o_T)|':>9} {'pct':>6}  success")
    for r in shown:
        vf, pct = v_final[r.episode_id]
        print(f"{r.rank:>4} {r.episode_id:>8} {r.importance:>12.5g} {r.episode_return:>9.1f} {r.length:>6}"
              f" {vf:>9.3g} {pct:>5.1f}%  {'yes' if r.success else 'no'}")
    print(f"paper's pick (best outcome among the top {min(args.pick_from, len(scores))}): episode {pick.episode_id}"
          f" (rank {pick.rank}, return {pick.episode_return:.1f}, length {pick.length})")
    for line in summary_lines(summary):
        print(line)
    return 0


def _rank_streamed(args, metric, filters) -> int:
    """``xrl rank --stream``: the ranking of a file read a chunk of episodes at a time."""
    if filters or args.draws:
        raise InvalidParameterError("--stream ranks the whole file: drop --filter/--policy-filter and --draws, or drop --stream")
    estimator = make_q_estimator(args.q_estimator, parse_assignments(args.q_param, "--q-param"))
    if args.backend != "local" and not estimator.branches:
        raise InvalidParameterError(f"--stream --backend ray runs lookahead's branches on the cluster; the"
                                    f" {estimator.name} estimator does not branch, so there is nothing to run there:"
                                    " drop --backend ray, or use --q-estimator lookahead")
    path = resolve_dataset(args.env, getattr(args, "dataset", None), getattr(args, "dataset_kind", "training"))
    stream = DatasetStream(path, args.env, args.chunk_episodes)  # refuses a foreign or broken file before the agent loads
    stream.validate()  # and a corrupt value anywhere in it, before the scoring passes start
    with executor_arg(args) as executor:  # lookahead's branches run there, a chunk of episodes at a time
        estimator.executor = executor
        agent = load_agent_arg(args)
        with progress_bar(None, f"scoring {metric.label} (streamed)", unit="episode") as update:
            scores = stream_scores(agent, stream.path, [metric], estimator, aggregate=args.aggregate,
                                   chunk_episodes=args.chunk_episodes, progress=update)[metric.label]
    out = scores.export(args.pick_from, args.top, args.chunk_episodes)
    if args.json:
        print_json(out)
        return 0
    print(f"{args.env}: {len(scores)} episodes ranked by {metric.label} ({args.aggregate}), Q-estimator"
          f" {out['q_estimator']['name']}, streamed in chunks of {args.chunk_episodes} episodes")
    print(f"{'rank':>4} {'episode':>8} {'importance':>12} {'return':>9} {'length':>6} {'|V(o_T)|':>9} {'pct':>6}  success")
    for r in out["trajectories"]:
        print(f"{r['rank']:>4} {r['episode_id']:>8} {r['importance']:>12.5g} {r['return']:>9.1f} {r['length']:>6}"
              f" {r['v_final_abs']:>9.3g} {r['v_final_percentile']:>5.1f}%  {'yes' if r['success'] else 'no'}")
    pick = out["selected"]
    print(f"paper's pick (best outcome among the top {min(args.pick_from, len(scores))}): episode {pick['episode_id']}"
          f" (rank {pick['rank']}, return {pick['return']:.1f}, length {pick['length']})")
    for line in summary_lines(out):
        print(line)
    return 0


def _interval(ranges: dict | None, figure: str, digits: int = 1, widened: bool = False) -> str:
    r = (ranges or {}).get(figure)
    return "" if not r else f" [bootstrap 5-95%: {r[0]:.{digits}f} to {r[1]:.{digits}f}{'*' if widened else ''}]"


def summary_lines(summary: dict) -> list[str]:
    """Plain lines for a ranking's top-k figures, baselines, diagnostics and warning."""
    top, base = summary["top_k"], summary["baselines"]
    chance, oracle = base["chance"], base["oracle"]

    iv = summary.get("intervals") or {}
    k = base["k"]
    band = base.get("chance_band") or {}
    widened = set(iv.get("top_k_widened") or ())

    def chance_text(figure: str, digits: int) -> str:
        text = f"chance {chance[figure]:.{digits}f}"
        return text + (f", band {band_text(band[figure], figure)}" if band.get(figure) else "")

    lines = [
        f"top {k}: {top['success_count']:.0f} successes"
        f"{_interval(iv.get('top_k'), 'success_count', 0, 'success_count' in widened)}"
        f" ({chance_text('success_count', 2)}; oracle {oracle['success_count']:.0f});"
        f" mean return {top['mean_return']:.1f}{_interval(iv.get('top_k'), 'mean_return', 1, 'mean_return' in widened)}"
        f" ({chance_text('mean_return', 1)}; oracle {oracle['mean_return']:.1f});"
        f" mean length {top['mean_length']:.1f}{_interval(iv.get('top_k'), 'mean_length', 1, 'mean_length' in widened)}"
        f" ({chance_text('mean_length', 1)}; oracle {oracle['mean_length']:.1f}, the best {k} by {base['oracle_by']})",
    ]
    lines += chance_sentences(summary.get("against_chance") or {}, k)
    if band:
        how = ("every k-subset" if str(band.get("mean_method", "")).startswith("exact")
               else f"{band['subsets']:,} random k-subsets, seed {band['seed']}")
        lines.append(f"chance band: 5-95% of {k} episodes drawn at random (successes exact hypergeometric;"
                     f" means over {how})")
    if iv:
        lines.append(f"intervals: {iv['draws']} bootstrap resamples of {iv['episodes_per_draw']} episodes (with"
                     f" replacement), seed {iv['seed']}, Q-estimator refitted on each"
                     + ("; * widened to reach the figure" if widened else ""))
    vf = summary["v_final"]
    rho = vf["spearman_inverse"]
    lines.append(f"Spearman(I_tau, 1/|V(s_final)|) = {'n/a' if rho is None else f'{rho:.2f}'};"
                 f" {vf['top_k_in_lowest']} of the top {k} lie in the lowest {vf['low_percent']:g}% of |V(s_final)|")
    trend = (summary.get("diagnostics") or {}).get("value_along_successes")
    if trend is None:
        lines.append("V along successful episodes: not measured by a streamed ranking")
    elif trend["episodes"]:
        rho_t = trend["mean_spearman_v_t"]
        lines.append(f"V along the {trend['episodes']} successful episodes: {trend['direction'] or 'n/a'}"
                     f" (mean V at start {trend['mean_v_start']:.1f}, at the last non-terminal step"
                     f" {trend['mean_v_last_nonterminal']:.1f}, at o_T {trend['mean_v_final']:.1f};"
                     f" mean Spearman(V(o_t), t) {'n/a' if rho_t is None else f'{rho_t:.2f}'})")
    else:
        lines.append("V along successful episodes: no successful episode to measure")
    cov = summary.get("q_coverage")
    if cov and cov["steps"]:
        lines.append(f"dQ = 0 at {cov['dq_zero_steps']:,} of the {cov['steps']:,} steps ({cov['dq_zero_share']:.0%})")
    if summary.get("warning"):
        lines.append(f"WARNING: {summary['warning']}")
    if cov and cov.get("warning"):
        lines.append(f"WARNING: {cov['warning']}")
    return lines


def cmd_inspect(args) -> int:
    _check_choices(args)
    metric = _metric(args)
    agent, dataset = load_agent_arg(args), load_dataset_arg(args)
    traj = dataset.by_id(args.trajectory)
    _confirm_q(args, agent, dataset, [traj])
    scorer = _scorer(args, agent, dataset)
    quiet = scorer.estimator.obs_only
    with progress_bar(traj.length, f"Q for episode {traj.episode_id}", unit="step", quiet=quiet) as update:
        score = scorer.score_trajectory(traj, metric, aggregate=args.aggregate, progress=update)
    spec = get_env_spec(dataset.env_id)
    steps = score.steps(spec, traj.actions)
    if args.json:
        print_json({
            "episode_id": traj.episode_id,
            "steps": steps,
            "importance": score.trajectory_importance,
            "return": traj.episode_return,
            "length": traj.length,
            "metric": metric.to_dict(),
            "aggregate": args.aggregate,
            "q_estimator": scorer.estimator.record(),
            "action_names": list(spec.action_names),
        })
        return 0
    print(f"{dataset.env_id} episode {traj.episode_id}: return {traj.episode_return:.1f}, length {traj.length};"
          f" I_tau ({metric.label}, {args.aggregate}) = {score.trajectory_importance:.5g}")
    # Actions by name (issue 29): "fire main engine", not 2; a continuous action as what it did.
    names = [spec.taken_action_name(traj.actions[s["t"]]) for s in steps]
    width = max([len("action"), *map(len, names)])
    print(f"Q(o_t, .) per action: {' | '.join(spec.action_names)}")
    print(f"{'t':>5} {'action':<{width}} {'reward':>9} {'V(o_t)':>9} {'dQ':>9} {'R':>9} {'I':>10}  Q(o_t, .)")
    for s, name in zip(steps, names):
        q = " ".join(f"{x:.2f}" for x in s["q"])
        print(f"{s['t']:>5} {name:<{width}} {s['reward']:>9.3f} {s['value']:>9.3f} {s['delta_q']:>9.4f}"
              f" {s['radical']:>9.4f} {s['importance']:>10.5f}  {q}")
    return 0


def cmd_reproduce(args) -> int:
    if args.top < 1:
        raise InvalidParameterError("--top must be at least 1")
    check_episode_count("--top", args.top)
    _check_choices(args)
    _check_draws(args)
    filters = sample_filters(args)
    sample = {"draws": args.draws, "seed": args.seed, "filters": filters}
    q_params = parse_assignments(args.q_param, "--q-param")
    if args.results:
        _check_results_path(args.results)
    if args.env is not None and args.results:
        raise InvalidParameterError("--results needs the full run: the results page covers every env, so drop --env"
                                    " (or drop --results to print this env's table)")
    if args.env is not None and args.runs:  # it was ignored: the seed tables are part of the full run only
        raise InvalidParameterError("--runs tabulates the training seeds of every env in the full run, so drop --env"
                                    " (or drop --runs to print this env's table)")
    if args.env is None and (args.agent or args.dataset):
        raise InvalidParameterError("--agent and --dataset need --env; without --env the bundled assets of every env are used")
    with executor_arg(args) as executor:
        return _reproduce(args, filters, {**sample, "executor": executor}, q_params)


def _reproduce(args, filters: dict, sample: dict, q_params) -> int:
    if args.env is not None:
        agent, dataset = load_agent_arg(args), load_dataset_arg(args)
        kind = "custom" if args.dataset else args.dataset_kind
        _confirm_q(args, agent, dataset)
        with progress_bar(0, f"metrics on {args.env} ({kind})", unit="metric") as update:
            result = reproduce(agent, dataset, kind, args.q_estimator, q_params, k=args.top, progress=update, **sample)
        if args.json:
            print_json(result.metrics_json())
        else:
            _print_result(result)
        if not args.no_write:
            print("docs/RESULTS.md is written by `xrl reproduce` without --env (all envs, both datasets)", file=sys.stderr)
        return 0

    seed_runs = _seed_runs(args.runs) if args.runs else {}

    results, missing, emptied = [], [], []
    jobs = [(env_id, kind) for env_id in ENVS.names() for kind in ("training", "frozen")]
    with progress_bar(len(jobs), "reproducing", unit="table") as update:
        for j, (env_id, kind) in enumerate(jobs):
            job_args = Namespace(env=env_id, agent=None, algo=None, dataset=None, dataset_kind=kind)
            try:
                agent, dataset = load_agent_arg(job_args), load_dataset_arg(job_args)
            except AssetNotFoundError as exc:
                missing.append(f"{env_id} {kind}: {exc}")
                update(j + 1)
                continue
            try:
                results.append(reproduce(agent, dataset, kind, args.q_estimator, q_params, k=args.top, **sample))
            except DatasetError as exc:  # a filter that leaves none of this dataset's episodes
                emptied.append(f"{env_id} {kind}: {exc}")
            update(j + 1)
    if args.json:
        out: dict = {"envs": {}}
        for r in results:
            out["envs"].setdefault(r.env_id, {})[r.kind] = r.metrics_json()
        if missing:
            out["missing"] = missing
        if emptied:
            out["emptied_by_filter"] = emptied
        print_json(out)
    else:
        for r in results:
            _print_result(r)
    for m in missing + emptied:
        print(f"skipped {m}", file=sys.stderr)
    if args.no_write:
        return 0
    if missing:
        print("not writing the results page: some bundled assets are missing (see above)", file=sys.stderr)
        return 0
    if emptied:
        print("not writing the results page: the filter leaves some datasets empty (see above)", file=sys.stderr)
        return 0
    command = "xrl reproduce" + (f" --q-estimator {args.q_estimator}" if args.q_estimator != "tabular" else "") + "".join(
        f" --q-param {p}" for p in (args.q_param or [])) + (f" --top {args.top}" if args.top != 5 else "") + (
        f" --draws {args.draws} --seed {args.seed}" if args.draws else "") + "".join(
        f" --filter {k}={v}" for k, v in filters.items())
    across = []
    if seed_runs:
        command += f" --runs {args.runs}"
        todo = [(env, kind, runs) for env, runs in seed_runs.items() for kind in ("training", "frozen")]
        with progress_bar(sum(len(r) for _, _, r in todo), "training seeds", unit="table") as update:
            done = 0
            for env_id, kind, runs in todo:
                per_seed, evaluations = [], []
                for seed, folder, manifest in runs:
                    agent = load_agent(folder / "agent.zip", env_id)
                    dataset = load_dataset(folder / f"{kind}.parquet", env_id=env_id)
                    per_seed.append(reproduce(agent, dataset, kind, args.q_estimator, q_params, k=args.top,
                                              filters=filters))
                    evaluations.append((manifest.get("final_evaluation") or {}).get("mean_return"))
                    done += 1
                    update(done)
                across.append(seeds_markdown(env_id, kind, seed_summary(per_seed), [s for s, _, _ in runs],
                                             evaluations if kind == "training" and None not in evaluations else []))
    path = write_results(results, args.results or default_results_path(), command, across)
    print(f"wrote {path}", file=sys.stderr)
    return 0


def _seed_runs(root: str) -> dict:
    """env id -> [(seed, folder, manifest)] of the complete training runs under ``root``, checked up front."""
    base = Path(root)
    if not base.is_dir():
        raise InvalidParameterError(f"--runs {root}: not a folder; give the folder `python assets/build.py --seeds`"
                                    " trains into (runs/)")
    found = {}
    for env_id in ENVS.names():
        runs = []
        for folder in sorted((base / env_id).glob("seed*")):
            m = re.fullmatch(r"seed(\d+)", folder.name)
            files = [folder / n for n in ("manifest.json", "agent.zip", "training.parquet", "frozen.parquet")]
            if not m or not all(f.is_file() for f in files):
                continue
            try:
                manifest = json.loads((folder / "manifest.json").read_text())
            except ValueError:
                raise InvalidParameterError(f"--runs: {folder / 'manifest.json'} is not valid JSON") from None
            if manifest.get("interrupted") or manifest.get("env_id") != env_id:
                continue
            runs.append((int(m.group(1)), folder, manifest))
        if len(runs) >= 2:
            found[env_id] = sorted(runs, key=lambda r: r[0])
    if not found:
        raise InvalidParameterError(f"--runs {root}: no env has two or more complete training runs in <env>/seed<S>/")
    return found


def _check_results_path(results: str) -> None:
    """``--results FILE.md``, checked before the run: writable, and if it exists, a text page to update."""
    path = check_writable(results)
    if path.suffix.lower() != ".md":
        raise OutputPathError(f"--results {results}: the results page is Markdown; give a name ending in .md")
    if path.exists():
        try:
            path.read_text(encoding="utf-8")
        except (UnicodeDecodeError, OSError):
            raise OutputPathError(f"--results {results} exists and is not a text file; choose another path") from None


def _print_result(result) -> None:
    d = result.dataset
    k = result.baselines.get("k", 5)
    subset = f", filter {', '.join(f'{a}={b}' for a, b in result.filters.items())}" if result.filters else ""
    print(f"\n{result.env_id} ({result.kind}{subset}): {d['episodes']} episodes, mean return {d['mean_return']:.1f},"
          f" success {format_share(d['success_rate'])}")
    iv = result.intervals

    def cell(value: float, label: str, figure: str, width: int, digits: int = 1) -> str:
        text = f"{value:.{digits}f}"
        if iv is not None:
            r = iv.range_of(label, figure)
            if r is not None:
                text += f" [{r[0]:.{digits}f},{r[1]:.{digits}f}]" + ("*" if iv.widened(label, figure) else "")
        return f"{text:>{width}}"

    band = result.baselines.get("chance_band") or {}

    def chance_cell(figure: str, width: int, digits: int = 1) -> str:
        text = f"{result.baselines['chance'][figure]:.{digits}f}"
        return f"{text + (f' ({band_text(band[figure], figure)})' if band.get(figure) else ''):>{width}}"

    w = 26 if iv is not None else 22
    print(f"{'metric':<30} {f'top{k} length':>{w}} {f'top{k} return':>{w}} {f'top{k} succ.':>{w}}"
          f" {'P(random >= succ.)':>18} {'P(random >= return)':>19} {'spearman':>9} {'rho(1/|V_T|)':>12}  pick")
    print(f"{'chance (band)':<30} {chance_cell('mean_length', w)} {chance_cell('mean_return', w)}"
          f" {chance_cell('success_count', w, 2)}")
    f = result.baselines["oracle"]
    print(f"{'oracle (by ' + result.baselines['oracle_by'] + ')':<30} {cell(f['mean_length'], 'oracle', 'mean_length', w)}"
          f" {cell(f['mean_return'], 'oracle', 'mean_return', w)} {cell(f['success_count'], 'oracle', 'success_count', w, 0)}")
    for label, row in result.rows.items():
        rho = "n/a" if row.spearman is None else f"{row.spearman:.2f}"
        inv = row.v_final.get("spearman_inverse")
        inv = "n/a" if inv is None else f"{inv:.2f}"
        flag = "  !" if row.warning else ""
        print(f"{label:<30} {cell(row.top5_mean_length, label, 'mean_length', w)}"
              f" {cell(row.top5_mean_return, label, 'mean_return', w)}"
              f" {cell(row.top_k_success_count, label, 'success_count', w, 0)}"
              f" {p_text(row.against_chance.get('success_count')):>18} {p_text(row.against_chance.get('mean_return')):>19}"
              f" {rho:>9} {inv:>12}  #{row.selected_episode_id}{flag}")
    family = max((row.against_chance.get("holm_family", 0) for row in result.rows.values()), default=0)
    print(f"chance (band): expectation and 5-95% band of {k} random episodes; P(random >= ...): the probability that"
          f" {k} random episodes do at least as well as the top {k}" + (f", Holm-adjusted over {family} metrics in"
                                                                         " brackets" if family > 1 else ""))
    if iv is not None:
        print(f"[5-95%] over {iv.draws} bootstrap resamples of {iv.episodes} episodes (with replacement, seed {iv.seed}),"
              " Q-estimator refitted on each; * widened to reach the figure")
    trend = result.diagnostics.get("value_along_successes", {})
    if trend.get("episodes"):
        print(f"V along the {trend['episodes']} successful episodes {trend['direction'] or 'n/a'}: mean V at start"
              f" {trend['mean_v_start']:.1f}, last non-terminal {trend['mean_v_last_nonterminal']:.1f},"
              f" o_T {trend['mean_v_final']:.1f}")
    for label, warning in result.warnings.items():
        print(f"WARNING ({label}): {warning}")
