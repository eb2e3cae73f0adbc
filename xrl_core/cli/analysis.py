"""``xrl rank``, ``xrl inspect``, ``xrl reproduce``: importance metrics from the command line."""

from __future__ import annotations

import sys

from xrl_core.cli.common import (
    add_env_options,
    add_json_option,
    add_metric_options,
    load_agent_arg,
    load_dataset_arg,
    print_json,
    progress_bar,
)

def register(sub) -> None:
    p = sub.add_parser("rank", help="rank a dataset's trajectories by importance",
                       description="Score every trajectory of the dataset under a metric and list them by"
                                   " trajectory importance I_tau, descending, with the paper's pick.")
    add_env_options(p)
    add_metric_options(p)
    p.add_argument("--top", type=int, default=10, metavar="K", help="how many to list (default 10; 0 lists all)")
    p.add_argument("--pick-from", type=int, default=5, metavar="K",
                   help="the paper's rule picks the best outcome among the top K (default 5)")
    add_json_option(p)
    p.set_defaults(func=cmd_rank)

    p = sub.add_parser("inspect", help="per-step Q, dQ, radical term and importance of one trajectory")
    add_env_options(p)
    p.add_argument("--trajectory", type=int, required=True, metavar="EPISODE_ID", help="episode id in the dataset")
    add_metric_options(p)
    add_json_option(p)
    p.set_defaults(func=cmd_inspect)

    p = sub.add_parser("reproduce", help="the paper's tables: top-5 length, return, success and Spearman per metric",
                       description="Every metric (and kl with each reference) on the bundled datasets. Without --env"
                                   " it covers all envs, during-training and frozen datasets, and writes docs/RESULTS.md.")
    add_env_options(p, env_required=False)
    add_metric_options(p, metric=False)
    p.add_argument("--top", type=int, default=5, metavar="K", help="size of the top group (default 5, as the paper)")
    p.add_argument("--results", metavar="FILE.md", help="where to write the results page (default: docs/RESULTS.md)")
    p.add_argument("--no-write", action="store_true", help="do not write the results page")
    add_json_option(p)
    p.set_defaults(func=cmd_reproduce)


def _scorer(args, agent, dataset):
    from xrl_core.metrics import Scorer
    from xrl_core.metrics.params import parse_assignments

    return Scorer(agent, dataset, args.q_estimator, parse_assignments(args.q_param, "--q-param"))


def _metric(args):
    from xrl_core.metrics import MetricSpec
    from xrl_core.metrics.params import parse_assignments

    return MetricSpec.parse(args.metric, parse_assignments(args.param, "--param"))


def _check_choices(args) -> None:
    """Fail on a bad name before loading anything."""
    from xrl_core.metrics import Q_ESTIMATORS

    Q_ESTIMATORS[args.q_estimator]
    if getattr(args, "metric", None) is not None:
        _metric(args)


def cmd_rank(args) -> int:
    from xrl_core.errors import InvalidParameterError

    if args.top < 0 or args.pick_from < 1:
        raise InvalidParameterError("--top must be 0 or more and --pick-from at least 1")
    _check_choices(args)
    metric = _metric(args)
    agent, dataset = load_agent_arg(args), load_dataset_arg(args)
    scorer = _scorer(args, agent, dataset)
    with progress_bar(len(dataset), f"scoring {metric.label}", unit="episode", quiet=scorer.estimator.obs_only) as update:
        scores = scorer.score_dataset(metric, aggregate=args.aggregate, progress=update)
    ranked = scores.ranking()
    shown = ranked if args.top == 0 else ranked[: args.top]
    pick = scores.select(args.pick_from)
    if args.json:
        print_json({
            "env_id": dataset.env_id,
            "dataset": str(dataset.path) if dataset.path else None,
            "episodes": len(dataset),
            "trajectories": [{"episode_id": r.episode_id, "importance": r.importance, "return": r.episode_return,
                              "length": r.length, "success": r.success, "rank": r.rank,
                              "collected_at_timestep": r.collected_at_timestep} for r in shown],
            "selected": {**pick.to_dict(), "rule": f"best return, then shortest, among the top {args.pick_from}"},
            "metric": metric.to_dict(),
            "aggregate": args.aggregate,
            "q_estimator": scorer.estimator.record(),
        })
        return 0
    print(f"{dataset.env_id}: {len(dataset)} episodes ranked by {metric.label} ({args.aggregate}),"
          f" Q-estimator {scorer.estimator.name}")
    print(f"{'rank':>4} {'episode':>8} {'importance':>12} {'return':>9} {'length':>6}  success")
    for r in shown:
        print(f"{r.rank:>4} {r.episode_id:>8} {r.importance:>12.5g} {r.episode_return:>9.1f} {r.length:>6}  {'yes' if r.success else 'no'}")
    print(f"paper's pick (best outcome among the top {args.pick_from}): episode {pick.episode_id}"
          f" (rank {pick.rank}, return {pick.episode_return:.1f}, length {pick.length})")
    return 0


def cmd_inspect(args) -> int:
    from xrl_core.envs import get_env_spec

    _check_choices(args)
    metric = _metric(args)
    agent, dataset = load_agent_arg(args), load_dataset_arg(args)
    traj = dataset.by_id(args.trajectory)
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
    print(f"{'t':>5} {'action':>8} {'reward':>9} {'V(o_t)':>9} {'dQ':>9} {'R':>9} {'I':>10}  Q(o_t, .)")
    for s in steps:
        action = s["action"] if isinstance(s["action"], int) else "[" + ",".join(f"{x:+.2f}" for x in s["action"]) + "]"
        q = " ".join(f"{x:.2f}" for x in s["q"])
        print(f"{s['t']:>5} {action!s:>8} {s['reward']:>9.3f} {s['value']:>9.3f} {s['delta_q']:>9.4f}"
              f" {s['radical']:>9.4f} {s['importance']:>10.5f}  {q}")
    return 0


def cmd_reproduce(args) -> int:
    from xrl_core.envs import ENVS
    from xrl_core.errors import AssetNotFoundError, InvalidParameterError
    from xrl_core.metrics.params import parse_assignments
    from xrl_core.metrics.report import default_results_path, reproduce, write_results

    if args.top < 1:
        raise InvalidParameterError("--top must be at least 1")
    _check_choices(args)
    q_params = parse_assignments(args.q_param, "--q-param")
    if args.env is not None:
        if args.results:
            raise InvalidParameterError("--results needs the full run: the results page covers every env, so drop --env"
                                        " (or drop --results to print this env's table)")
        agent, dataset = load_agent_arg(args), load_dataset_arg(args)
        kind = "custom" if args.dataset else args.dataset_kind
        with progress_bar(0, f"metrics on {args.env} ({kind})", unit="metric") as update:
            result = reproduce(agent, dataset, kind, args.q_estimator, q_params, k=args.top, progress=update)
        if args.json:
            print_json(result.metrics_json())
        else:
            _print_result(result)
        if not args.no_write:
            print("docs/RESULTS.md is written by `xrl reproduce` without --env (all envs, both datasets)", file=sys.stderr)
        return 0

    if args.agent or args.dataset:
        raise InvalidParameterError("--agent and --dataset need --env; without --env the bundled assets of every env are used")
    from argparse import Namespace

    results, missing = [], []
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
            results.append(reproduce(agent, dataset, kind, args.q_estimator, q_params, k=args.top))
            update(j + 1)
    if args.json:
        out: dict = {"envs": {}}
        for r in results:
            out["envs"].setdefault(r.env_id, {})[r.kind] = r.metrics_json()
        if missing:
            out["missing"] = missing
        print_json(out)
    else:
        for r in results:
            _print_result(r)
    for m in missing:
        print(f"skipped {m}", file=sys.stderr)
    if args.no_write:
        return 0
    if missing:
        print("not writing the results page: some bundled assets are missing (see above)", file=sys.stderr)
        return 0
    command = "xrl reproduce" + (f" --q-estimator {args.q_estimator}" if args.q_estimator != "tabular" else "") + "".join(
        f" --q-param {p}" for p in (args.q_param or [])) + (f" --top {args.top}" if args.top != 5 else "")
    path = write_results(results, args.results or default_results_path(), command)
    print(f"wrote {path}", file=sys.stderr)
    return 0


def _print_result(result) -> None:
    from xrl_core.summary import format_share

    d = result.dataset
    print(f"\n{result.env_id} ({result.kind}): {d['episodes']} episodes, mean return {d['mean_return']:.1f},"
          f" success {format_share(d['success_rate'])}")
    print(f"{'metric':<16} {'top5 length':>11} {'top5 return':>11} {'top5 success':>12} {'spearman':>9}  pick")
    for label, row in result.rows.items():
        rho = "n/a" if row.spearman is None else f"{row.spearman:.2f}"
        print(f"{label:<16} {row.top5_mean_length:>11.1f} {row.top5_mean_return:>11.1f} {row.top5_success_rate:>12.0%}"
              f" {rho:>9}  #{row.selected_episode_id}")
