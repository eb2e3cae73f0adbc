"""``xrl fidelity``: does an importance metric point at the steps that matter? (xrl_core.explain.fidelity)"""

from __future__ import annotations

import sys

from xrl_core.cli.common import (
    MAX_WORKERS,
    add_backend_options,
    add_env_options,
    add_json_option,
    add_metric_options,
    add_policy_option,
    check_episode_count,
    check_range,
    check_step_count,
    executor_arg,
    load_agent_arg,
    load_dataset_arg,
    policy_source_arg,
    print_json,
    progress_bar,
)
from xrl_core.cli.confirm import add_yes_option, confirm_job
from xrl_core.cli.paths import FILE, path_role
from xrl_core.counterfactuals.job_cost import combine, q_estimate, rollout_estimate
from xrl_core.data.summary import format_share
from xrl_core.explain.fidelity import (
    DEFAULT_CONTROLS,
    DEFAULT_EPISODES,
    DEFAULT_FRAC,
    DEFAULT_REFERENCE_EPISODES,
    DEFAULT_REFERENCE_HORIZON,
    REFERENCES,
    TESTS,
    FidelityConfig,
    calibration_episodes,
    check_inputs,
    overall_sentence,
    reference_cost,
    run_fidelity,
)
from xrl_core.foundations.errors import InvalidParameterError, UnsupportedFormatError
from xrl_core.foundations.io import check_writable
from xrl_core.foundations.params import parse_assignments
from xrl_core.metrics import Q_ESTIMATORS
from xrl_core.metrics.baselines import band_text, p_text


def register(sub) -> None:
    p = sub.add_parser(
        "fidelity",
        help="test whether a metric's critical steps matter: randomize them and compare with controls",
        description="For each metric: replace the actions of its critical window (the longest run among the"
        " top --frac of steps by importance) by other actions and let the policy play on; per episode, the share"
        " of --controls random windows of the same length whose change of return it exceeds (0.5 is chance, 95%"
        " bootstrap interval), the least-important window, the deletion curve against random and"
        " position-matched steps, the counterfactual worse-rate and the ranking's top-k against chance and oracle."
        " Every run also scores a faithful reference (counterfactual ΔQ) and a random importance and says whether"
        " the test had the power to tell them apart. See docs/FIDELITY.md.",
    )
    add_env_options(p)
    p.add_argument("--metrics", required=True, metavar="M1,M2",
                   help="metrics to test, e.g. v_goal,classic,kl:gaussian, or all (every metric, kl per reference)")
    p.add_argument("--episodes", type=int, default=DEFAULT_EPISODES, metavar="N",
                   help=f"episodes to test, a seeded sample when the dataset has more (default {DEFAULT_EPISODES})")
    p.add_argument("--frac", type=float, default=DEFAULT_FRAC, metavar="F",
                   help=f"share of an episode's steps that make its critical window, in (0, 1] (default {DEFAULT_FRAC})")
    p.add_argument("--seed", type=int, default=0, metavar="S", help="seed of the sample, windows and random actions")
    add_policy_option(p)
    add_metric_options(p, metric=False)
    p.add_argument("--tests", default=",".join(TESTS), metavar="T1,T2",
                   help=f"which tests to run (default all: {','.join(TESTS)})")
    p.add_argument("--controls", type=int, default=DEFAULT_CONTROLS, metavar="K",
                   help=f"random control windows per episode (default {DEFAULT_CONTROLS})")
    p.add_argument("--reference", default="rollout", choices=REFERENCES,
                   help="the faithful reference scored beside the metrics to measure the test's power: the"
                        " counterfactual ΔQ (rollout, default), or none (no power line)")
    p.add_argument("--reference-horizon", type=int, default=DEFAULT_REFERENCE_HORIZON, metavar="H",
                   help=f"the reference's rollout horizon in steps, then gamma^H V (default {DEFAULT_REFERENCE_HORIZON};"
                        " 0: to the episode's end)")
    p.add_argument("--reference-episodes", type=int, default=DEFAULT_REFERENCE_EPISODES, metavar="N",
                   help=f"how many of the tested episodes (a seeded sample) the calibration scores (default"
                        f" {DEFAULT_REFERENCE_EPISODES}; its reference plays every action at every step)")
    p.add_argument("--top-k", type=int, default=5, metavar="K", help="top-k trajectories for the worse-rate and ranking")
    p.add_argument("--top-m", type=int, default=5, metavar="M", help="critical steps per trajectory for the worse-rate")
    p.add_argument("--workers", type=int, metavar="N", help="worker processes (default: up to 2 cores)")
    add_backend_options(p)
    path_role(p.add_argument("--out", metavar="F.parquet",
                             help="write every perturbed rollout (replayable) to this Parquet file"), "out", FILE)
    add_json_option(p)
    add_yes_option(p)
    p.set_defaults(func=cmd_fidelity)


def _config(args):
    tests = tuple(t.strip() for t in args.tests.split(",") if t.strip())
    if args.workers is not None and args.workers < 1:
        raise InvalidParameterError(f"--workers must be at least 1; got {args.workers}")
    if args.workers is not None:
        check_range("--workers", args.workers, 1, MAX_WORKERS)
    # Counts bounded by what they can mean, before any work: episodes by what a dataset holds, steps by the
    # env's time limit (a horizon past it is the same as 0, to the end).
    for flag, value, least in (("--episodes", args.episodes, 1), ("--top-k", args.top_k, 1),
                               ("--reference-episodes", args.reference_episodes, 2)):
        check_episode_count(flag, value, least)
    check_step_count("--top-m", args.top_m, args.env)
    check_step_count("--reference-horizon", args.reference_horizon, args.env, least=0)
    return FidelityConfig(frac=args.frac, episodes=args.episodes, seed=args.seed, top_k=args.top_k,
                          top_m=args.top_m, tests=tests, controls=args.controls, reference=args.reference,
                          reference_horizon=args.reference_horizon,
                          reference_episodes=args.reference_episodes).validate()


def cmd_fidelity(args) -> int:
    # Every input a user can get wrong fails here, with one line, before an agent is loaded or a rollout played.
    config = _config(args)
    Q_ESTIMATORS[args.q_estimator]
    q_params = parse_assignments(args.q_param, "--q-param")
    if args.out:
        if not args.out.endswith(".parquet"):
            raise UnsupportedFormatError(f"--out {args.out}: the records are written as Parquet; name it *.parquet")
        check_writable(args.out)
    dataset = load_dataset_arg(args)
    specs, episodes, short = check_inputs(dataset, args.metrics, config)
    agent = load_agent_arg(args)
    policy = policy_source_arg(args, agent, dataset)
    for traj in episodes:
        policy.check(traj)

    reference = None
    if config.reference == "rollout" and "window" in config.tests:
        calibrated = calibration_episodes(episodes, config)
        print(f"calibration: the faithful reference (counterfactual ΔQ, horizon {config.reference_horizon}) plays"
              f" every action at every step of {len(calibrated)} of the {len(episodes)} episodes first, at most"
              f" {reference_cost(calibrated, agent.spec.n_actions, config):,}"
              " env steps (cached for the next run; --reference none skips it)", file=sys.stderr)
        reference = rollout_estimate(agent, dataset, {"horizon": int(config.reference_horizon)}, calibrated, policy,
                                     what="the calibration's reference ΔQ")
    # the metrics' own Q where it branches (lookahead, rollout): the tested episodes at least
    confirm_job(args, combine([reference, q_estimate(args.q_estimator, q_params, agent, dataset, episodes)]))
    with executor_arg(args) as executor, \
            progress_bar(None, "fidelity: reference ΔQ branches", unit="branch") as ref_update, \
            progress_bar(None, "fidelity: perturbed rollouts", unit="rollout") as update:
        result = run_fidelity(agent, dataset, specs, config, policy=policy, workers=args.workers, progress=update,
                              q_estimator=args.q_estimator, q_params=q_params, executor=executor,
                              reference_progress=ref_update)
    if args.out:
        result.write_records(args.out)
        # A record per test, metric and condition; metrics that perturb the same steps share one rollout.
        print(f"wrote {len(result.records)} records to {args.out} (one per test, metric and condition; they share"
              f" {result.branches} distinct perturbed rollouts)", file=sys.stderr)
    if args.json:
        d = result.to_dict()
        d["records_file"] = args.out
        print_json(d)
        return 0
    _print(result, short)
    return 0


def _iv(d: dict, digits: int = 2) -> str:
    if d.get("mean") is None:
        return "n/a"
    return f"{d['mean']:.{digits}f} [{d['low']:.{digits}f}, {d['high']:.{digits}f}]"


def _print(result, short: int) -> None:
    cfg = result.config
    print(f"{result.env_id}: fidelity of {len(result.metrics)} metric(s) over {len(result.episodes)} episodes"
          f" (frac {cfg['frac']:g}, {cfg['controls']} random control windows each, seed {cfg['seed']}; {short}"
          f" {'episode' if short == 1 else 'episodes'} of the dataset too short or without a seed, left out);"
          f" {result.branches} distinct perturbed rollouts in {result.elapsed_s:.1f} s")
    print(result.policy["description"])
    cal = result.calibration or {}
    if cal.get("line"):
        print(f"\npower: {cal['line']}")
    rows = result.table_rows()
    w = max([16, *(len(r["metric"]) for r in rows)])  # v_goal:final=last_nonterminal is 29 characters
    if any("share_random" in r for r in rows):
        print("\nwindow test: share of comparisons where the critical window changes the return more than a random"
              " window of the same length (ties half; 0.5 is chance), mean [95% interval]; StateMask's score"
              " (median, lower is better) and the share of critical windows that changed nothing")
        print(f"{'metric':<{w}} {'vs random windows':>22} {'vs least-important':>22} {'StateMask':>10}"
              f" {'no change':>10}")
        for r in rows:
            if "share_random" in r:
                sm = r["statemask_median_metric"]
                print(f"{r['metric']:<{w}} {_iv(r['share_random']):>22} {_iv(r['share_least']):>22}"
                      f" {'n/a' if sm is None else f'{sm:.2f}':>10} {format_share(r['zero_change_metric']):>10}")
    if any("deletion_area" in r for r in rows):
        print("\ndeletion curve: area between the metric-order return drop and the controls' (x return range);"
              " read the position-matched one")
        print(f"{'metric':<{w}} {'vs position-matched':>26} {'vs random steps':>26}")
        for r in rows:
            if "deletion_area" in r:
                print(f"{r['metric']:<{w}} {_iv(r['deletion_area_position'], 3):>26} {_iv(r['deletion_area'], 3):>26}")
    if any("worse_top_steps" in r for r in rows):
        print("\ncounterfactual worse-rate: share of single-step alternatives that end worse")
        print(f"{'metric':<{w}} {'top-M of top-k':>22} {'random steps':>22} {'random trajectories':>22}")
        for r in rows:
            if "worse_top_steps" in r:
                print(f"{r['metric']:<{w}} {_iv(r['worse_top_steps']):>22} {_iv(r['worse_random_steps']):>22}"
                      f" {_iv(r['worse_random_trajectories']):>22}")

    print("\nranking: successes among the top-k; chance: k x success rate, the 5-95% band of k random episodes and"
          " P(k random episodes do at least as well), Holm-adjusted over the metrics; oracle")
    for r in rows:
        b = r.get("ranking")
        if b:
            versus = (b.get("against_chance") or {}).get("success_count")
            band = band_text(versus.get("band"), "success_count") if versus else "n/a"
            print(f"{r['metric']:<{w}} {b['top_k_successes']}/{b['k']}   chance {b['chance_successes']:.2f}"
                  f" (band {band}, P {p_text(versus)})   oracle {b['oracle_successes']}/{b['k']}"
                  f" (top {b['k']} by {b['oracle_by']})")
    print()
    for label, m in result.metrics.items():
        print(f"[{label}] {m['verdict']}")
    sentence = overall_sentence(result.metrics, cal)
    if sentence:
        print(sentence)
