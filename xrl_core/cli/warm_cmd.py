"""``xrl warm``: precompute what the dashboard's first pages need for an agent and a dataset.

It stores, in the verified cache (``XRL_CACHE_DIR``), the ranking the Overview shows and the guided
demo's bundle (xrl_core.explain.demo: the pick, its critical step, the branches against the null branch, the
video), keyed by the agent, dataset and checkpoints files and the settings, so a dashboard started on
the same cache shows them at once.
"""

from __future__ import annotations

import sys

from xrl_core.agents.agent import load_agent
from xrl_core.cli.common import add_env_options, add_metric_options, check_range, parse_metric, progress_bar
from xrl_core.data.assets import resolve_agent, resolve_dataset
from xrl_core.data.dataset import load_dataset
from xrl_core.explain import demo, ranking_store, ui_records
from xrl_core.explain.fidelity import default_policy_choice
from xrl_core.explain.metric_choice import MetricChoice, make_scorer, score_choice
from xrl_core.foundations.cache import cache_enabled
from xrl_core.foundations.errors import InvalidParameterError
from xrl_core.foundations.io import content_sha256
from xrl_core.foundations.params import parse_assignments


def register(sub) -> None:
    p = sub.add_parser(
        "warm",
        help="precompute the dashboard's Overview ranking and guided demo for an agent and dataset (into the cache)",
        description="Scores the dataset, stores its ranking, plays the guided demo's branches and renders its video,"
        " all into the verified cache (XRL_CACHE_DIR), under the settings the dashboard would use.",
    )
    add_env_options(p)
    add_metric_options(p)
    p.add_argument("--policy", choices=("episode", "final"), default=None,
                   help="who plays the branches (default: the policy that played the episode, where the dataset"
                        " names its training checkpoints; else the final agent)")
    p.add_argument("--top", type=int, default=5, metavar="K", help="top-k of the paper's selection rule (default 5)")
    p.set_defaults(func=cmd_warm)


def require_cache() -> None:
    if not cache_enabled():
        raise InvalidParameterError("xrl warm stores into the cache, which XRL_NO_CACHE turns off; unset XRL_NO_CACHE")


def warm(agent_path, dataset_path, env_id: str, choice, policy: str | None, top_k: int, algo=None,
         trust: bool = False, progress=None, render_progress=None, moment_progress=None) -> dict:
    """Store the ranking and the demo bundle of one selection; returns what was stored."""
    require_cache()
    agent = load_agent(agent_path, env_id, algo, trust=trust)
    dataset = load_dataset(dataset_path, env_id=env_id)
    policy = policy or default_policy_choice(dataset)
    scorer = make_scorer(agent, dataset, choice)
    scores = score_choice(scorer, choice)
    agent_sha, dataset_sha = content_sha256(agent_path), content_sha256(dataset_path)
    rows = ui_records.ranking_records(dataset, scores)
    key = ranking_store.ranking_cache_key(agent_sha, dataset.content_key(), choice)
    ranking_store.cached_ranking(key, lambda: ranking_store.ranking_payload(dataset, scores, rows))
    payload, video = demo.build_demo(agent, dataset, choice, policy, top_k, scorer=scorer, scores=scores,
                                     progress=progress, render_progress=render_progress,
                                     moment_progress=moment_progress)
    dkey = demo.demo_key(agent_sha, dataset_sha, demo.checkpoints_sha256(dataset_path, dataset.metadata),
                         choice.to_dict(), policy, top_k)
    entry = demo.write_demo(dkey, payload, video)
    return {"ranking_key": key, "demo_key": dkey, "demo": str(entry), "episode_id": payload["episode_id"],
            "critical_step": payload["critical_step"], "policy": policy}


def cmd_warm(args) -> int:
    check_range("--top", args.top, 1, 10_000)
    require_cache()  # before any work or progress bar
    metric = parse_metric(args.metric, args.param)
    choice = MetricChoice.make(metric=metric.name, metric_params=metric.param_dict, q_estimator=args.q_estimator,
                               q_params=parse_assignments(args.q_param, "--q-param"), aggregate=args.aggregate)
    agent_path = resolve_agent(args.env, args.agent)
    dataset_path = resolve_dataset(args.env, args.dataset, args.dataset_kind)
    for flag, path in (("--agent", agent_path), ("--dataset", dataset_path)):
        if not path.exists():  # one line, before the progress bars are drawn

            raise InvalidParameterError(f"{flag} {path} does not exist; give the path of the file")
    with progress_bar(0, "counterfactual Q (the decisive moment)", unit="branch") as moment_update, \
            progress_bar(0, "branching", unit="branch") as update, \
            progress_bar(None, "rendering", unit="frame") as render_update:
        out = warm(agent_path, dataset_path, args.env, choice, args.policy, args.top, args.algo, args.trust_agent,
                   progress=update, render_progress=render_update, moment_progress=moment_update)
    print(f"warm: ranking and guided demo stored (episode {out['episode_id']}, step {out['critical_step']},"
          f" branches played by {out['policy']}): {out['demo']}", file=sys.stderr)
    return 0
