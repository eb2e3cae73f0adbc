"""``xrl drift``: one moment of a recorded episode, replayed by every training checkpoint."""

from __future__ import annotations

import sys

from xrl_core.cli.common import (
    add_env_options,
    add_json_option,
    add_metric_options,
    check_range,
    check_step_count,
    load_agent_arg,
    load_dataset_arg,
    parse_metric,
    print_json,
    progress_bar,
)
from xrl_core.cli.confirm import add_yes_option, confirm_job
from xrl_core.cli.paths import FILE, path_role
from xrl_core.counterfactuals.job_cost import branches_estimate, q_estimate
from xrl_core.counterfactuals.policies import resolve_policy_source
from xrl_core.envs.replay import check_step
from xrl_core.explain.drift import drift, parse_checkpoint_choice
from xrl_core.foundations.params import parse_assignments
from xrl_core.metrics import Scorer


def register(sub) -> None:
    p = sub.add_parser(
        "drift",
        help="one moment, every checkpoint: what each training checkpoint (and the final agent) does from the"
             " exact state of a step, its probability, the counterfactual Q of every action under it, its outcome",
        description="Without --trajectory, the episode the paper's rule picks under --metric; without --step, its"
        " most critical step. Each checkpoint plays its mode to the episode's end, so every figure is one"
        " deterministic rollout that `--json --with-actions` lets anyone re-simulate.",
    )
    add_env_options(p)
    add_metric_options(p)
    path_role(p.add_argument("--checkpoints-file", metavar="FILE",
                             help="the training run's checkpoints.npz (default: the one the dataset names)"), "in", FILE)
    p.add_argument("--checkpoints", default="all", metavar="all|first,last|ID,...",
                   help="which checkpoints to ask (default all); the final agent is always asked last")
    p.add_argument("--trajectory", type=int, metavar="EPISODE_ID", help="episode (default: the paper's pick)")
    p.add_argument("--step", type=int, metavar="T", help="the step (default: the episode's most critical step)")
    p.add_argument("--top", type=int, default=5, metavar="K", help="top-k of the paper's selection rule (default 5)")
    p.add_argument("--with-actions", action="store_true", help="with --json: each continuation's actions")
    add_json_option(p)
    add_yes_option(p)
    p.set_defaults(func=cmd_drift)


def cmd_drift(args) -> int:
    check_range("--top", args.top, 1, 10_000)
    if args.trajectory is None:  # the pick's steps are known only after scoring; none lies past the time limit

        check_step_count("--step", args.step, args.env, least=0)
    metric = parse_metric(args.metric, args.param)
    agent = load_agent_arg(args)
    dataset = load_dataset_arg(args)
    source = resolve_policy_source(agent, dataset, "episode", args.checkpoints_file)
    parse_checkpoint_choice(args.checkpoints, source.store.ids)  # a bad choice fails before any scoring
    if args.trajectory is not None:
        traj = dataset.by_id(args.trajectory)
        if args.step is not None:
            check_step(traj, args.step)
    if args.trajectory is None or args.step is None:
        q_params = parse_assignments(args.q_param, "--q-param")
        confirm_job(args, q_estimate(args.q_estimator, q_params, agent, dataset))  # the whole dataset is scored
        scorer = Scorer(agent, dataset, args.q_estimator, q_params)
        with progress_bar(len(dataset), f"scoring ({metric.label})", unit="episode") as update:
            scores = scorer.score_dataset(metric, aggregate=args.aggregate, progress=update)
        if args.trajectory is None:
            traj = dataset.by_id(scores.select(args.top).episode_id)
        step = args.step if args.step is not None else int(scores.by_id(traj.episode_id).critical_steps(1)[0])
    else:
        step = args.step

    asked = len(parse_checkpoint_choice(args.checkpoints, source.store.ids)) + 1  # and the final agent
    confirm_job(args, branches_estimate(agent.spec, traj, [step] * asked * (agent.spec.n_actions + 1),
                                        "fewer checkpoints (--checkpoints first,last or a list of ids)"))
    with progress_bar(0, "every checkpoint plays on", unit="rollout") as update:
        result = drift(agent, dataset, traj, step, args.checkpoints, progress=update)
    if args.json:
        print_json(result.to_dict(with_actions=args.with_actions))
        return 0
    print(f"{result.env_id}, episode {result.episode_id}, step {result.step} (recorded action:"
          f" {result.recorded_action}); Q = return from here with the policy's mode to the end")
    names = ", ".join(agent.spec.action_names)
    print(f"{'policy':<16} {'training step':>13}  {'chooses':<28} {'prob':>5}  return   Q per action ({names})")
    for r in result.rows:
        ts = f"{r.training_step:,}" if r.training_step is not None else "-"
        qs = " ".join(f"{q:8.1f}" for q in r.q)
        print(f"{r.policy:<16} {ts:>13}  {r.action_name[:28]:<28} {r.probability:5.2f} {r.ret:7.1f} {r.outcome:<14} {qs}")
    print(result.sentence.replace("**", ""))
    print(f"({result.elapsed_s:.1f} s)", file=sys.stderr)
    return 0
