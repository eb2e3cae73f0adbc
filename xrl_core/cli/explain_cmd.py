"""``xrl explain``: counterfactual branches of a trajectory and their contrastive verdict."""

from __future__ import annotations

import sys
from contextlib import ExitStack, contextmanager
from pathlib import Path

from xrl_core.agents.agent import load_agent
from xrl_core.cli.common import (
    MAX_WORKERS,
    SEED_MAX,
    add_backend_options,
    add_env_options,
    add_json_option,
    add_metric_options,
    add_pick_options,
    add_policy_option,
    check_episode_count,
    check_range,
    check_step_count,
    executor_arg,
    load_agent_arg,
    load_dataset_arg,
    parse_metric,
    policy_source_arg,
    print_json,
    progress_bar,
)
from xrl_core.cli.confirm import add_yes_option, confirm_job
from xrl_core.cli.paths import FILE_OR_FOLDER, path_role
from xrl_core.counterfactuals.job_cost import q_estimate
from xrl_core.counterfactuals.records import (
    CounterfactualConfig,
    alternative_indices,
    branch_points,
    parse_branch_steps,
    resolve_branch_steps,
)
from xrl_core.engines.jobs import ENGINES
from xrl_core.envs.spec import get_env_spec
from xrl_core.explain.drift import compare_agents, comparison_sentence
from xrl_core.explain.pipeline import explain
from xrl_core.foundations.errors import InvalidParameterError
from xrl_core.foundations.params import parse_assignments
from xrl_core.metrics import Scorer

MAX_SAMPLES = 1000


def register(sub) -> None:
    p = sub.add_parser(
        "explain",
        help="branch a trajectory: force every alternative action at chosen steps and compare outcomes",
        description="Without --trajectory, explains the trajectory the paper's rule picks: the best outcome"
        " (highest return, then shortest) among the top-k under --metric.",
    )
    add_env_options(p)
    add_metric_options(p)
    add_policy_option(p)
    add_pick_options(p, "explain")
    p.add_argument("--branch-steps", default="all", metavar="all|top:M|t1,t2,...", help="branch points (default all)")
    p.add_argument("--actions", default="all", metavar="all|a1,a2",
                   help="action (or grid) indices to force (default all: every action but the one taken; an explicit"
                        " list may include the action taken, a control branch that reproduces the original)")
    p.add_argument("--hold", type=int, default=1, metavar="N", help="hold the forced action for N steps (default 1)")
    how = p.add_mutually_exclusive_group()
    how.add_argument("--stochastic", action="store_const", const=True, default=None,
                     help="let the policy sample after the forced action (the default for an episode recorded with"
                          " sampled actions, e.g. the training rollouts)")
    how.add_argument("--deterministic", dest="stochastic", action="store_const", const=False,
                     help="let the policy play its mode after the forced action (the default for other episodes):"
                          " one rollout per alternative and per null branch, compared by the near-tie rule")
    p.add_argument("--samples", type=int, default=None, metavar="N",
                   help="continuations per alternative and per null branch where the policy samples (default 8);"
                        " an alternative is worse or better only where the 95%% interval of its mean return"
                        " difference from the null branch excludes 0")
    p.add_argument("--seed", type=int, default=0, metavar="S", help="seed of the stochastic samples")
    p.add_argument("--equal-tol", type=float, default=1e-6, metavar="X",
                   help="one rollout each (--deterministic): returns within X of the null branch's count as equal"
                        " (default 1e-6; LunarLander returns of a trained agent often differ by a point or two)")
    p.add_argument("--equal-rtol", type=float, default=0.01, metavar="R",
                   help="one rollout each: also count as equal a return within R x |null branch's return| (default"
                        " 0.01: near-ties are ties, e.g. 296 against 295; 0 for the exact comparison)")
    p.add_argument("--compare", metavar="M1,M2", help="explain the pick of each metric side by side (the paper's Figures 2-4)")
    path_role(p.add_argument("--compare-agent", metavar="ZIP|DIR",
                             help="a second agent for the same env: from each branch point both agents take their own"
                                  " action and play on (the same samples as the branches), and the second is judged"
                                  " against the first by the null-branch rule"), "in", FILE_OR_FOLDER)
    p.add_argument("--workers", type=int, metavar="N", help="worker processes (default: up to 2 cores)")
    p.add_argument("--engine", default="auto", metavar="auto|inline|tree",
                   help="how the branches are played, the same branches every way: auto (the default: the tree engine"
                        " where it applies and pays, else inline), inline or tree (docs/COUNTERFACTUALS.md)")
    add_backend_options(p)
    p.add_argument("--no-branch-importance", action="store_true", help="skip scoring every branch under the metric")
    p.add_argument("--with-actions", action="store_true", help="include every branch's full action sequence in --json")
    add_json_option(p)
    add_yes_option(p)
    p.set_defaults(func=cmd_explain)


def _config(args):
    text = args.actions.strip()
    if text == "all":
        alternatives = "all"
    else:
        try:
            alternatives = tuple(int(x) for x in text.split(",") if x.strip())
        except ValueError:
            alternatives = ()
        if not alternatives:
            raise InvalidParameterError(f"--actions {args.actions!r}: use all or a list of action indices like 0,2")
    for flag, value in (("--hold", args.hold), ("--samples", args.samples), ("--top", args.top)):
        if value is not None and value < 1:
            raise InvalidParameterError(f"{flag} must be at least 1, got {value}")
    if args.samples is not None:
        check_range("--samples", args.samples, 1, MAX_SAMPLES)
    if args.stochastic is False and args.samples not in (None, 1):
        raise InvalidParameterError("--samples > 1 needs sampled continuations: drop --deterministic (the mode plays"
                                    " every continuation alike)")
    if args.workers is not None and args.workers < 1:
        raise InvalidParameterError(f"--workers must be at least 1, got {args.workers}")
    if args.workers is not None:
        check_range("--workers", args.workers, 1, MAX_WORKERS)
    check_range("--seed", args.seed, 0, SEED_MAX, why="seeds are 64-bit integers")
    check_range("--equal-tol", args.equal_tol, 0.0)
    if not 0 <= args.equal_rtol < 1:
        raise InvalidParameterError(f"--equal-rtol must lie in [0, 1), got {args.equal_rtol}")
    config = CounterfactualConfig(branch_steps=parse_branch_steps(args.branch_steps), alternatives=alternatives,
                                  hold=args.hold, stochastic=args.stochastic, samples=args.samples, seed=args.seed,
                                  equal_tol=args.equal_tol, equal_rtol=args.equal_rtol)
    config.validate()
    return config


def _check_counts(args, config) -> None:
    """Counts bounded by what they can mean, before any work: steps by the env's time limit, the top-k by
    what a dataset holds. (Listed branch steps are checked against their episode.)"""
    check_step_count("--hold", args.hold, args.env)
    check_episode_count("--top", args.top)
    steps = config.branch_steps
    if isinstance(steps, str) and steps.startswith("top:"):
        check_step_count("--branch-steps top:M", int(steps[4:]), args.env)


def _n(count: int, word: str, plural: str | None = None) -> str:
    return f"{count} {word if count == 1 else plural or word + 's'}"


def _compare_names(text: str) -> list[str]:
    """``--compare M1,M2``: at least one name, none empty, none twice."""
    names = [m.strip() for m in text.split(",")]
    if not text.strip() or any(not m for m in names):
        raise InvalidParameterError(f"--compare {text!r}: give metric names separated by commas, e.g. v_goal,classic")
    if len(set(names)) != len(names):
        raise InvalidParameterError(f"--compare {text!r} names a metric twice; name each once")
    return names


def _counts(d: dict, sampled: bool = False) -> str:
    return f"worse {d['worse']}, {'no clear difference' if sampled else 'equal'} {d['equal']}, better {d['better']}"


def _public(d: dict, with_actions: bool) -> dict:
    keep = ("step", "action", "action_name", "return", "length", "terminated", "truncated", "outcome", "success",
            "importance", "sample", "same_as_taken")
    out = dict(d)
    out["branches"] = [{k: b[k] for k in keep + (("actions", "rewards") if with_actions else ()) if k in b}
                       for b in d["branches"]]
    out.pop("nulls", None)  # each branch point's "null" holds them
    return out


def _interval(low, high) -> str:
    return "" if low is None else f" [95% {low:.1f} .. {high:.1f}]"


def _point_lines(result) -> list[str]:
    """One line per branch point: the null branch's return (its interval where sampled), the alternatives' counts."""
    equal = "no clear difference" if result.summary.get("rule") == "interval" else "equal"
    lines = []
    for p in branch_points(result):
        n, comps = p["null"], p["alternatives"]
        if n is None:
            continue
        over = f" (mean of {n['samples']})" if n["samples"] > 1 else ""
        counts = {k: sum(c["compared"] == k for c in comps) for k in ("worse", "equal", "better")}
        lines.append(f"  step {p['step']}: own action '{n['action_name']}' played on {n['return']:.1f}{over}"
                     f"{_interval(n['low'], n['high'])}; alternatives worse {counts['worse']}, {equal}"
                     f" {counts['equal']}, better {counts['better']}")
        lines += _alternatives_table(comps, equal)
    return lines


def _alternatives_table(comps: list[dict], equal: str) -> list[str]:
    """Per branch point (issue 29): each alternative's mean return, its difference from the null branch,
    the difference's 95% interval where sampled, and the verdict."""
    if not comps:
        return []
    width = max(len("alternative"), *(len(c["action_name"]) for c in comps))
    rows = [f"    {'alternative':<{width}} {'return':>9} {'vs own':>8} {'95% interval':>17}  verdict"]
    for c in sorted(comps, key=lambda c: c["return_change"]):
        iv = f"{c['low']:+.1f} .. {c['high']:+.1f}" if c.get("low") is not None else "one rollout"
        verdict = equal if c["compared"] == "equal" else c["compared"]
        rows.append(f"    {c['action_name']:<{width}} {c['mean_return']:>9.1f} {c['return_change']:>+8.1f}"
                    f" {iv:>17}  {verdict}")
    return rows


def cmd_explain(args) -> int:
    config = _config(args)
    _check_counts(args, config)

    if args.engine not in ENGINES:
        raise InvalidParameterError(f"--engine {args.engine!r}: choose one of {', '.join(ENGINES)}")
    metrics = _compare_names(args.compare) if args.compare is not None else [args.metric]
    if args.compare and args.compare_agent:
        raise InvalidParameterError("--compare-agent compares two agents on one metric's pick; drop --compare (or"
                                    " run once per metric)")
    if args.compare and args.param:
        raise InvalidParameterError("--param applies to one --metric; with --compare write each metric's"
                                    " parameters into its name, e.g. --compare v_goal:eps=0.01,classic")
    # A misspelt name or a bad parameter fails now, not after the dataset is scored.
    specs = [parse_metric(m, args.param) for m in metrics]
    if isinstance(config.alternatives, tuple):
        spec = get_env_spec(args.env)
        alternative_indices(spec, spec.env_action(0), config.alternatives)  # raises on an index out of range
    with executor_arg(args) as executor:
        return _explain(args, config, specs, executor)


def _explain(args, config, specs, executor) -> int:
    agent = load_agent_arg(args)
    dataset = load_dataset_arg(args)
    policy = policy_source_arg(args, agent, dataset)
    other = _other_agent(args) if args.compare_agent else None  # a wrong or foreign file fails before any work

    confirm_job(args, q_estimate(args.q_estimator, parse_assignments(args.q_param, "--q-param"), agent, dataset))
    scorer = Scorer(agent, dataset, args.q_estimator, parse_assignments(args.q_param, "--q-param"), executor=executor)
    if args.trajectory is not None:
        traj = dataset.by_id(args.trajectory)
        policy.check(traj)
        config.resolved(traj)  # --samples on an episode played by the mode fails now, before any scoring
        if isinstance(config.branch_steps, tuple):
            resolve_branch_steps(traj, config.branch_steps)
    explanations = {}
    for metric in specs:
        with progress_bar(len(dataset), f"scoring ({metric.label})", unit="episode") as update:
            scores = scorer.score_dataset(metric, aggregate=args.aggregate, progress=update)
        with _bar_after_start(f"branching ({metric.label})", "branch") as update:
            ex = explain(scorer, metric, episode_id=args.trajectory, config=config, top_k=args.top, scores=scores,
                         branch_importance=False if args.no_branch_importance else None, workers=args.workers,
                         aggregate=args.aggregate, progress=update, policy=policy, executor=executor,
                         engine=args.engine, before_start=lambda estimate: confirm_job(args, estimate))
        explanations[ex.metric.label] = ex
    versus = _compare_agent(args, agent, other, dataset, next(iter(explanations.values())), executor) \
        if other is not None else None
    if args.json:
        payloads = {k: _public(ex.to_dict(with_actions=args.with_actions), args.with_actions) for k, ex in explanations.items()}
        out = {"compare": payloads} if args.compare else next(iter(payloads.values()))
        if versus is not None:
            out["compare_agent"] = versus
        print_json(out)
        return 0
    for label, ex in explanations.items():
        r = ex.result
        o = r.original
        print(f"[{label}] episode {ex.episode_id} (rank {ex.rank}, {ex.to_dict()['selected_by']}): "
              f"return {o['return']:.1f}, length {o['length']}, {o['outcome']}")
        s = r.summary
        how = (f"{s['samples']} sampled continuations each, 95% interval rule" if s["rule"] == "interval"
               else "one rollout each, near-tie rule")
        print(f"  {_n(s['total'], 'alternative')} from {_n(len(r.branch_steps), 'step')} ({how}) against the null"
              f" branch: {_counts(s, s['rule'] == 'interval')}"
              + (f"; by length {_counts(s['by_length'], s['rule'] == 'interval')}" if "by_length" in s else ""))
        for line in _point_lines(r):
            print(line)
        if r.branches:
            print(f"  branch returns {s['worst_return']:.1f} .. {s['best_return']:.1f} (mean {s['mean_return']:.1f})")
        print(f"  {r.verdict}")
    if versus is not None:
        print(f"Against {versus['other']} ({versus['rule_words']}):")
        for row in versus["steps"]:
            print("  " + comparison_sentence(row, ("this agent", "the other agent")))
    print(branching_line([ex.result for ex in explanations.values()]), file=sys.stderr)
    return 0


@contextmanager
def _bar_after_start(desc: str, unit: str):
    """A progress bar opened at the first report, so the branches' estimate (and its question) comes first."""
    with ExitStack() as stack:
        bar = []

        def update(done: int, total: int | None = None) -> None:
            if not bar:
                bar.append(stack.enter_context(progress_bar(0, desc, unit=unit)))
            bar[0](done, total)

        yield update


def _other_agent(args):
    return load_agent(args.compare_agent, args.env, trust=bool(args.trust_agent))


def _compare_agent(args, agent, other, dataset, ex, executor) -> dict:
    """``--compare-agent``: both agents from the explained branch points (xrl_core.explain.drift.compare_agents)."""
    traj = dataset.by_id(ex.episode_id)
    samples = int((ex.result.config or {}).get("samples", 1)) if ex.result.summary.get("rule") == "interval" else 1
    with progress_bar(0, "both agents play on", unit="rollout") as update:
        rows = compare_agents(agent, other, traj, ex.result.branch_steps, samples=samples,
                              seed=int((ex.result.config or {}).get("seed", 0)), names=("this agent", "the other agent"),
                              equal_tol=args.equal_tol, equal_rtol=args.equal_rtol, progress=update, executor=executor)
    rule = (f"{samples} sampled continuations each, 95% interval rule" if samples > 1
            else "one rollout each, near-tie rule")
    return {"other": Path(args.compare_agent).name, "other_sha256": other.sha256, "samples": samples,
            "rule_words": rule, "steps": rows}


def branching_line(results) -> str:
    """``(3.2 s of branching)``; for results read from the cache, that their time was the computing run's."""
    seconds = sum(r.elapsed_s for r in results)
    cached = sum(bool(getattr(r, "from_cache", False)) for r in results)
    if cached == len(results):
        return f"(from the cache: the branches were played earlier, in {seconds:.1f} s; none were played now)"
    if cached:
        return f"({seconds:.1f} s of branching, {cached} of {len(results)} results from the cache with their own timing)"
    return f"({seconds:.1f} s of branching)"
