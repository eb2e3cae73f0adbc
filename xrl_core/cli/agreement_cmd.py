"""``xrl agreement``: does a metric rank the same episodes, and point at the same steps, across training?"""

from __future__ import annotations

import sys

from xrl_core.cli.common import (
    SEED_MAX,
    add_env_options,
    add_json_option,
    add_metric_options,
    check_episode_count,
    check_range,
    load_agent_arg,
    load_dataset_arg,
    parse_metric,
    print_json,
    progress_bar,
)
from xrl_core.cli.confirm import add_yes_option, confirm_job
from xrl_core.cli.paths import FILE, path_role
from xrl_core.counterfactuals.policies import resolve_policy_source
from xrl_core.explain.agreement import (
    DEFAULT_CHECKPOINTS,
    DEFAULT_DRAWS,
    DEFAULT_TOP_K,
    DEFAULT_WINDOW,
    MAX_DRAWS,
    agreement,
    agreement_estimate,
    check_choice,
    choose_checkpoints,
)
from xrl_core.explain.metric_choice import MetricChoice
from xrl_core.foundations.errors import DatasetError
from xrl_core.foundations.params import parse_assignments


def register(sub) -> None:
    p = sub.add_parser(
        "agreement",
        help="rank agreement across training: score the episodes with each checkpoint as the agent and compare"
             " the rankings (Spearman with a bootstrap interval, top-k in common) and the critical steps",
        description="The same episodes scored under --metric with each chosen checkpoint, and with the final agent;"
        " each checkpoint is compared with the final agent and with the next one chosen: Spearman of I_tau (95%"
        " bootstrap interval over episodes), the share of the top K in common beside chance (K/n), and the share of"
        " episodes whose critical step lies within +-W steps (beside chance). Checkpoints keep no critic, so the"
        " metric must read the policy (entropy, kl) or use --q-estimator rollout. See docs/METRICS.md.",
    )
    add_env_options(p)
    add_metric_options(p)
    path_role(p.add_argument("--checkpoints-file", metavar="FILE",
                             help="the training run's checkpoints.npz (default: the one the dataset names)"), "in", FILE)
    p.add_argument("--checkpoints", metavar="all|first,last|ID,...",
                   help=f"which checkpoints to ask (default: {DEFAULT_CHECKPOINTS} spread over training, the first and"
                        " the last among them); the final agent is always asked")
    p.add_argument("--top", type=int, default=DEFAULT_TOP_K, metavar="K",
                   help=f"the top-k compared (default {DEFAULT_TOP_K})")
    p.add_argument("--window", type=int, default=DEFAULT_WINDOW, metavar="W",
                   help=f"critical steps agree when within +-W steps (default {DEFAULT_WINDOW})")
    p.add_argument("--episodes", type=int, metavar="N",
                   help="score a seeded sample of N episodes (default: all of them)")
    p.add_argument("--draws", type=int, default=DEFAULT_DRAWS, metavar="N",
                   help=f"bootstrap resamples of the episodes for the intervals (default {DEFAULT_DRAWS}; 0: none)")
    p.add_argument("--seed", type=int, default=0, metavar="S", help="seed of the sample and the resamples (default 0)")
    add_json_option(p)
    add_yes_option(p)
    p.set_defaults(func=cmd_agreement)


def cmd_agreement(args) -> int:
    # Every input a user can get wrong fails here, in one line, before an agent is loaded.
    check_episode_count("--top", args.top)
    check_range("--window", args.window, 0, 100_000)
    check_episode_count("--episodes", args.episodes, least=2)
    check_range("--draws", args.draws, 0, MAX_DRAWS)
    check_range("--seed", args.seed, 0, SEED_MAX, why="seeds are 64-bit integers")
    metric = parse_metric(args.metric, args.param)
    choice = MetricChoice.make(metric, None, args.q_estimator, parse_assignments(args.q_param, "--q-param"),
                               args.aggregate)
    check_choice(choice)
    dataset = load_dataset_arg(args)
    agent = load_agent_arg(args)
    if not dataset.has_checkpoints and not args.checkpoints_file:
        raise DatasetError(f"{dataset.path or 'the dataset'} names no training checkpoints, so there is no training to"
                           " compare across: record the data with `xrl train`, or pass --checkpoints-file")
    store = resolve_policy_source(agent, dataset, "episode", args.checkpoints_file).store
    ids = choose_checkpoints(args.checkpoints, store.ids)  # a bad choice fails before any scoring
    n = min(len(dataset), args.episodes or len(dataset))
    confirm_job(args, agreement_estimate(agent, dataset, choice, len(ids) + 1, args.episodes, args.seed))
    with progress_bar(n * (len(ids) + 1), f"scoring {choice.label} under {len(ids)} checkpoints and the final agent",
                      unit="episode") as update:
        result = agreement(agent, dataset, choice, ids, k=args.top, window=args.window, episodes=args.episodes,
                           draws=args.draws, seed=args.seed, checkpoints_file=args.checkpoints_file, progress=update)
    if args.json:
        print_json(result.to_dict())
        return 0
    _print(result)
    return 0


def _rho(s: dict) -> str:
    return "undefined" if s["value"] is None else f"{s['value']:.2f} [{s['low']:.2f}, {s['high']:.2f}]"


def _share(s: dict) -> str:
    return "n/a" if s["value"] is None else f"{s['value']:.0%} [{s['low']:.0%}, {s['high']:.0%}]"


def _table(rows: list[dict], k: int, window: int, against: bool) -> list[str]:
    vs = "" if against else f"  {'next':<16}"
    lines = [f"{'checkpoint':<16} {'training step':>13}{vs} {'Spearman [95%]':>20}  {f'top-{k} shared':>13}"
             f"  {f'critical ±{window} [95%]':>22}"]
    for r in rows:
        crit, top = r["critical_steps"], r["top_k"]
        vs = "" if against else f"  {r['b']:<16}"
        same = "  (same scores)" if r["same_scores"] else ""
        lines.append(f"{r['a']:<16} {r['a_training_step']:>13,}{vs} {_rho(r['spearman']):>20}"
                     f"  {top['shared']:>5} of {top['k']:<5}  {_share(crit['share']):>22}{same}")
    return lines


def _print(result) -> None:
    d = result.to_dict()
    k, w = d["k"], d["window"]
    sample = (f" (a seeded sample of the dataset's {d['dataset_episodes']:,})"
              if d["episodes"] < d["dataset_episodes"] else "")
    print(f"{d['env_id']}: {d['episodes']:,} episodes{sample} scored by {d['label']} ({d['metric']['aggregate']},"
          f" Q-estimator {d['metric']['q_estimator']}) under {len(d['vs_final'])} checkpoints and the final agent")
    rows = d["vs_final"]
    if rows:
        top, crit = rows[0]["top_k"], rows[0]["critical_steps"]
        chance_crit = "n/a" if crit["chance"] is None else f"{crit['chance']:.0%}"
        print(f"chance: {top['chance'] * top['k']:.2f} of the top {top['k']} shared on average (a share of k/n ="
              f" {top['chance']:.1%}), critical steps within ±{w} in {chance_crit} of episodes; intervals:"
              f" {d['draws']} bootstrap resamples of the episodes, seed {d['seed']}")
    print("\nagainst the final agent")
    for line in _table(rows, k, w, against=True):
        print(line)
    if d["consecutive"]:
        print("\nbetween consecutive checkpoints")
        for line in _table(d["consecutive"], k, w, against=False):
            print(line)
    widened = any(r["spearman"]["widened"] or r["critical_steps"]["share"]["widened"]
                  for r in rows + d["consecutive"])
    if widened:
        print("(an interval was widened to reach its figure: the figure is biased under resampling)")
    print()
    print(d["sentence"])
    print(f"({d['elapsed_s']:.1f} s)", file=sys.stderr)
