"""``xrl report``: one self-contained HTML file explaining one decision, for people without xrl."""

from __future__ import annotations

import sys

from xrl_core.cli.common import (
    add_env_options,
    add_metric_options,
    add_pick_options,
    add_policy_option,
    check_episode_count,
    load_agent_arg,
    load_dataset_arg,
    parse_metric,
    policy_source_arg,
    progress_bar,
)
from xrl_core.cli.paths import FILE, path_role
from xrl_core.data.shipped import take_problems
from xrl_core.envs.replay import check_step
from xrl_core.explain.fidelity import known_fidelity
from xrl_core.explain.report_html import (
    build_report,
    check_report_path,
    reproduce_commands,
    require_report_support,
    write_report,
)
from xrl_core.foundations.errors import InvalidParameterError
from xrl_core.foundations.params import parse_assignments, resolve_params
from xrl_core.metrics import Scorer
from xrl_core.metrics.q_estimators import Q_ESTIMATORS
from xrl_core.render.video import require_ffmpeg


def register(sub) -> None:
    p = sub.add_parser(
        "report",
        help="write an offline HTML report: verdict, video, charts, ranking vs chance, reproduce commands",
        description="Without --trajectory, reports the trajectory the paper's rule picks under --metric; without"
        " --step, its most critical step. The file embeds its video and charts and opens with no network.",
    )
    add_env_options(p)
    add_metric_options(p)
    add_policy_option(p)
    add_pick_options(p, "report")
    p.add_argument("--step", type=int, metavar="T", help="the branch step (default: the most critical step)")
    path_role(p.add_argument("--out", required=True, metavar="FILE.html"), "out", FILE)
    p.set_defaults(func=cmd_report)


def cmd_report(args) -> int:
    # Everything that can be checked is checked before any scoring or branching.
    check_report_path(args.out)
    if args.top < 1:
        raise InvalidParameterError(f"--top must be at least 1, got {args.top}")
    check_episode_count("--top", args.top)
    metric = parse_metric(args.metric, args.param)  # as rank and explain: a parameter set twice is refused
    require_report_support()
    require_ffmpeg()
    agent = load_agent_arg(args)
    dataset = load_dataset_arg(args)
    policy = policy_source_arg(args, agent, dataset)
    if args.trajectory is not None:
        traj = dataset.by_id(args.trajectory)
        policy.check(traj)
        if args.step is not None:
            check_step(traj, args.step)
    elif args.step is not None:
        raise InvalidParameterError("--step needs --trajectory (the pick is only known after scoring)")
    scorer = Scorer(agent, dataset, args.q_estimator, parse_assignments(args.q_param, "--q-param"))

    q_params = resolve_params(Q_ESTIMATORS[args.q_estimator].PARAMS, parse_assignments(args.q_param, "--q-param"),
                              f"Q-estimator {args.q_estimator!r}")
    trust = known_fidelity(agent.sha256, dataset, metric.label, policy.kind if policy.kind != "file" else None,
                           args.q_estimator, q_params, args.top)

    for line in take_problems():  # a shipped result that fails its check is ignored, and said so
        print(f"warning: {line}", file=sys.stderr)
    # Two bars: the branches, then the video's frames (seconds for a long episode; it showed nothing).
    with progress_bar(0, "branching", unit="branch") as update, \
            progress_bar(None, "rendering", unit="frame") as render_update:
        content = build_report(scorer, metric, args.trajectory, args.step, policy=policy, top_k=args.top,
                               dataset_label=f"{dataset.kind} dataset, {len(dataset)} episodes", fidelity=trust,
                               progress=update, aggregate=args.aggregate, render_progress=render_update)
    source = [*(a for m in args.env_module or () for a in ("--env-module", m)),
              *(["--algo", args.algo] if args.algo else []), *(["--trust-agent"] if args.trust_agent else []),
              *(["--dataset-kind", args.dataset_kind] if args.dataset is None and args.dataset_kind != "training" else [])]
    scoring = [*(["--q-estimator", args.q_estimator] if args.q_estimator != "tabular" else []),
               *(a for item in args.q_param or () for a in ("--q-param", item)),
               *(["--aggregate", args.aggregate] if args.aggregate != "mean" else [])]
    content.commands = reproduce_commands(args.env, metric.label, content.episode_id, content.step, args.policy,
                                          args.agent, args.dataset, args.out, source_options=source,
                                          scoring_options=scoring, checkpoints=args.checkpoints, top_k=args.top)
    out = write_report(content, args.out)
    print(f"wrote {out}: episode {content.episode_id}, step {content.step}; {content.result.verdict}", file=sys.stderr)
    return 0
