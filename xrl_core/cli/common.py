"""Helpers shared by the subcommands: option groups, loading, output, progress."""

from __future__ import annotations

import argparse
import math
import sys
from contextlib import contextmanager

from tqdm import tqdm

from xrl_core.agents.agent import load_agent
from xrl_core.agents.kinds import ALGORITHMS
from xrl_core.cli.paths import FILE, FILE_OR_FOLDER, path_role
from xrl_core.counterfactuals.policies import POLICY_HELP, resolve_policy_source
from xrl_core.data.assets import DATASET_KINDS, resolve_agent, resolve_dataset
from xrl_core.data.dataset import load_dataset
from xrl_core.data.episode_filter import FILTER_HELP, parse_filters
from xrl_core.engines.executors import BACKENDS, make_executor
from xrl_core.envs.spec import get_env_spec
from xrl_core.foundations.errors import InvalidParameterError
from xrl_core.foundations.io import to_json_bytes
from xrl_core.foundations.params import parse_assignments
from xrl_core.metrics.importance import AGGREGATES
from xrl_core.metrics.importance import MetricSpec
from xrl_core.metrics.q_estimators import Q_ESTIMATORS
from xrl_core.metrics.radical import RADICALS

# Seeds are stored as int64 in datasets; numpy and gymnasium take any non-negative int.
SEED_MAX = 2**63 - 1


def check_range(flag: str, value, least=None, most=None, why: str = "") -> None:
    """Refuse ``value`` outside least..most (NaN too) under the option's own name, before any work."""
    if isinstance(value, float) and not math.isfinite(value):
        raise InvalidParameterError(f"{flag} must be a finite number, got {value}")
    if least is not None and not value >= least:
        raise InvalidParameterError(f"{flag} must be at least {least}, got {value}")
    if most is not None and not value <= most:
        raise InvalidParameterError(f"{flag} must be at most {most}, got {value}" + (f" ({why})" if why else ""))


# Counts are bounded by what they can mean, and refused in one line before any work (issue 30: --hold
# 1000000000 allocated until memory ran out). Episodes: as many as a dataset xrl writes can hold (collect's
# --episodes, the Minari reader's total_episodes); steps: the env's time limit, which no episode passes.
MAX_EPISODES = 1_000_000
MAX_WORKERS = 64


def episode_limit(env_id: str) -> int:
    """The env's time limit: the most steps an episode of it has."""
    return int(get_env_spec(env_id).max_episode_steps)


def check_step_count(flag: str, value, env_id: str, least: int = 1) -> None:
    """A count of steps (``--hold``, ``--top-m``, a horizon): at most the env's time limit."""
    if value is None:
        return
    limit = episode_limit(env_id)
    check_range(flag, value, least, limit, why=f"{env_id}'s episodes end by step {limit}, its time limit")


def check_episode_count(flag: str, value, least: int = 1) -> None:
    """A count of episodes (``--top``, ``--episodes``): at most what a dataset can hold."""
    if value is None:
        return
    check_range(flag, value, least, MAX_EPISODES, why="no dataset xrl reads holds more episodes")


ENV_HELP = ("environment id: a registered one or any id the installed Gymnasium knows (see `xrl envs`, "
            "`xrl envs --all`)")


def add_env_module_option(p: argparse.ArgumentParser) -> None:
    p.add_argument("--env-module", action="append", metavar="MODULE",
                   help="import MODULE first (repeatable): your module that registers its env with gymnasium.register"
                        " (or xrl's register_env). Importing runs the module's code: naming it is the opt-in")


def add_env_options(p: argparse.ArgumentParser, agent: bool = True, dataset: bool = True, env_required: bool = True) -> None:
    p.add_argument("--env", required=env_required, metavar="ID", help=ENV_HELP)
    add_env_module_option(p)
    if agent:
        path_role(p.add_argument("--agent", metavar="ZIP|DIR", help=agent_help()), "in", FILE_OR_FOLDER)
        p.add_argument("--algo", choices=algorithm_names(), help="algorithm of --agent (default: read from the file)")
        add_trust_option(p)
    if dataset:
        path_role(p.add_argument("--dataset", metavar="FILE",
                                 help="dataset .parquet (default: the bundled during-training dataset)"), "in", FILE)
        p.add_argument("--dataset-kind", choices=list(DATASET_KINDS), default="training",
                       help="which bundled dataset to use when --dataset is not given (default: training)")


def metric_help() -> str:
    """The --metric help, read off the radical terms' parameter declarations (no per-metric text)."""
    parts = []
    for name, term in RADICALS.items():
        params = [p.name + ("=" + "|".join(p.choices) if p.choices else "") for p in term.params]
        parts.append(name + (f" [{', '.join(params)}]" if params else ""))
    return ("radical term (default: v_goal): " + "; ".join(parts) + ". Parameters follow a colon, e.g. kl:gaussian"
            " (the primary one), v_goal:eps=0.01 or v_goal:final=median_success")


def agent_help() -> str:
    return ("SB3 agent zip (" + ", ".join(algorithm_names()) + ") or RL Zoo run folder (logs/ALGO/ENV_N/; its"
            " vecnormalize.pkl and config.yml are applied); default: the bundled agent for --env")


def algorithm_names() -> list[str]:
    return ALGORITHMS.names()


def q_estimator_help() -> str:
    """``--q-estimator``'s help, from the registry: a plugin's estimator is listed with its summary."""
    parts = []
    for name, cls in Q_ESTIMATORS.items():
        doc = (cls.__doc__ or "").strip().splitlines()
        parts.append(f"{name}" + (f" ({doc[0].rstrip('.')})" if doc else ""))
    return "the Q-estimator (default: tabular): " + "; ".join(parts)


def add_trust_option(p: argparse.ArgumentParser) -> None:
    p.add_argument("--trust-agent", action="store_true",
                   help="load --agent with stable-baselines3's own loader, which runs any code pickled in the file;"
                        " without it xrl reads only spaces, arrays and weights and refuses anything else")


def add_metric_options(p, metric: bool = True) -> None:
    if metric:
        p.add_argument("--metric", default="v_goal", metavar="M", help=metric_help())
        p.add_argument("--param", action="append", metavar="NAME=VALUE", help="a metric parameter (repeatable)")
        p.add_argument("--aggregate", choices=list(AGGREGATES), default="mean",
                       help="how step importances add up to I_tau (default: mean)")
    p.add_argument("--q-estimator", default="tabular", metavar="Q", help=q_estimator_help())
    p.add_argument("--q-param", action="append", metavar="NAME=VALUE",
                   help="a Q-estimator parameter (repeatable), e.g. bins=8 or gamma=0.99")


def add_policy_option(p: argparse.ArgumentParser) -> None:
    path_role(p.add_argument("--policy", metavar="episode|final|ZIP", help=POLICY_HELP), "in", FILE_OR_FOLDER)
    path_role(p.add_argument("--checkpoints", metavar="FILE",
                             help="the training run's checkpoints.npz (default: the one the dataset names, beside it)"), "in", FILE)


def add_pick_options(p: argparse.ArgumentParser, verb: str) -> None:
    """``--trajectory`` (default: the paper's pick) and ``--top`` (its top-k), for commands that pick an episode."""
    p.add_argument("--trajectory", type=int, metavar="EPISODE_ID", help=f"episode to {verb} (default: the paper's pick)")
    p.add_argument("--top", type=int, default=5, metavar="K", help="top-k for the paper's selection rule (default 5)")


def policy_source_arg(args, agent, dataset):
    """The checked ``--policy`` choice for ``dataset`` (fails before any work)."""
    return resolve_policy_source(agent, dataset, getattr(args, "policy", None), getattr(args, "checkpoints", None),
                                 trust=bool(getattr(args, "trust_agent", False)))


def add_sample_options(p: argparse.ArgumentParser) -> None:
    """--filter (which episodes) and --draws/--seed (bootstrap intervals), shared by rank and reproduce."""
    p.add_argument("--filter", action="append", metavar="NAME=VALUE",
                   help=f"use only the episodes that match (repeatable, all must hold): {FILTER_HELP}."
                        " The Q-estimator is fitted on the episodes kept")
    p.add_argument("--policy-filter", choices=["stochastic", "deterministic"],
                   help="shorthand for --filter policy=VALUE")
    p.add_argument("--draws", type=int, default=0, metavar="N",
                   help="bootstrap intervals: N resamples of the episodes with replacement, Q-estimator refitted"
                        " on each; 5-95%% intervals of the top-k figures, each containing its figure (default 0: none)")
    p.add_argument("--seed", type=int, default=0, metavar="S",
                   help="seed of the draws and of chance's Monte-Carlo draws (default 0)")


def sample_filters(args) -> dict:
    items = list(getattr(args, "filter", None) or [])
    if getattr(args, "policy_filter", None):
        items.append(f"policy={args.policy_filter}")
    return parse_filters(items)


def parse_metric(text: str, param_items=None):
    """``--metric NAME[:params]`` plus ``--param NAME=VALUE``; a parameter set in both is refused, not overridden."""
    params = parse_assignments(param_items, "--param")
    name, _, rest = str(text).partition(":")
    term = RADICALS[name.strip()]  # an unknown name: the registry's "did you mean" error
    in_text: dict[str, str] = {}
    for part in filter(None, (p.strip() for p in rest.split(","))):
        key, sep, value = part.partition("=")
        key = key.strip() if sep else (term.primary or key)
        if key in in_text:
            raise InvalidParameterError(f"--metric {text!r} sets {key} twice; set it once")
        in_text[key] = value.strip() if sep else part
    both = sorted(set(in_text) & set(params))
    if both:
        raise InvalidParameterError(f"--metric {text!r} and --param both set {', '.join(both)}; set each parameter"
                                    " in one place")
    return MetricSpec.parse(text, params)


def add_json_option(p: argparse.ArgumentParser) -> None:
    p.add_argument("--json", action="store_true", help="print machine-readable JSON on stdout")


def load_agent_arg(args):
    return load_agent(resolve_agent(args.env, getattr(args, "agent", None)), args.env, getattr(args, "algo", None),
                      trust=bool(getattr(args, "trust_agent", False)))


def load_dataset_arg(args):
    path = resolve_dataset(args.env, getattr(args, "dataset", None), getattr(args, "dataset_kind", "training"))
    return load_dataset(path, env_id=args.env)


def print_json(obj) -> None:
    data = to_json_bytes(obj) + b"\n"
    out = getattr(sys.stdout, "buffer", None)
    if out is None:  # a text-only stream (a caller's StringIO): the same characters
        sys.stdout.write(data.decode())
        return
    sys.stdout.flush()
    out.write(data)
    sys.stdout.flush()


NON_TTY_INTERVAL_S = 30.0


def _is_terminal(stream) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):  # closed or replaced by a test's capture
        return False


@contextmanager
def progress_bar(total: int | None, desc: str, unit: str = "it", quiet: bool = False):
    """A tqdm bar on stderr; yields a ``(done, total)`` callback."""
    # No monitor thread: the CLI stays single-threaded, so its worker processes may fork (xrl_core.engines.executors).
    tqdm.monitor_interval = 0
    # tqdm writes the count and the unit together ("0branch" before the total is known): a space between.
    unit = unit if unit == "it" or unit.startswith(" ") else f" {unit}"
    # Into a log file or a pipe every redraw is a line: hundreds of them for one run (issue 28). There, a
    # line at most every NON_TTY_INTERVAL_S seconds, and the last one when the bar closes.
    interval = 0.1 if _is_terminal(sys.stderr) else NON_TTY_INTERVAL_S
    bar = tqdm(total=total, desc=desc, unit=unit, file=sys.stderr, disable=quiet, dynamic_ncols=True,
               mininterval=interval, maxinterval=max(interval, 10.0))
    last = [0]

    def update(done: int, total_now: int | None = None) -> None:
        if total_now is not None and total_now != bar.total:
            bar.total = total_now
        bar.update(done - last[0])
        last[0] = done

    try:
        yield update
    finally:
        bar.close()


def add_backend_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--backend", choices=BACKENDS, default="local",
                   help="where the parallel work runs: local (this machine's cores, default) or ray (a Ray cluster;"
                        " pip install 'xrl[ray]'); the results are the same")
    p.add_argument("--ray-address", metavar="HOST:PORT",
                   help="with --backend ray: join the cluster whose head listens there (`ray start --head` prints it;"
                        " its token in RAY_AUTH_TOKEN or RAY_AUTH_TOKEN_PATH); default: start a local cluster")


@contextmanager
def executor_arg(args):
    """The executor of ``--backend``/``--ray-address`` (and ``--workers``), closed when the command ends."""
    executor = make_executor(args.backend, getattr(args, "workers", None), args.ray_address)
    try:
        yield executor
    finally:
        executor.close()
