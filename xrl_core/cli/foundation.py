"""``xrl envs``, ``xrl collect``, ``xrl info``, ``xrl train``."""

from __future__ import annotations

import sys
import warnings

from xrl_core.agents.agent import load_agent
from xrl_core.cli.common import (
    ENV_HELP,
    MAX_EPISODES,
    SEED_MAX,
    add_env_module_option,
    add_json_option,
    add_trust_option,
    agent_help,
    algorithm_names,
    check_range,
    print_json,
    progress_bar,
)
from xrl_core.cli.confirm import add_yes_option, confirm_job
from xrl_core.cli.paths import FILE, FILE_OR_FOLDER, FOLDER, path_role
from xrl_core.counterfactuals.job_cost import train_estimate
from xrl_core.data.assets import bundled, resolve_agent
from xrl_core.data.dataset import load_dataset, save_dataset
from xrl_core.data.summary import dataset_summary, format_summary
from xrl_core.envs.replay import check_replayable, verify_replay
from xrl_core.envs.spec import DOCUMENTED_IDS, ENVS, get_env_spec, known_env_ids
from xrl_core.foundations.errors import (
    InvalidParameterError,
    MissingDependencyError,
    UnsupportedEnvError,
    UnsupportedSpaceError,
)
from xrl_core.foundations.io import check_writable
from xrl_core.training.collect import collect
from xrl_core.training.presets import DEFAULT_PRESET, PRESETS, check_run_dir, get_preset, train

# SB3 seeds numpy's global generator (np.random.seed), which takes 32-bit seeds only.
TRAIN_SEED_MAX = 2**32 - 1
MAX_TIMESTEPS = 10**10


def register(sub) -> None:
    p = sub.add_parser("envs", help="list the supported environments",
                       description="The registered envs and the specs xrl derives from Gymnasium's registry (marked"
                                   " derived): for the ids given, else for the tested ones (docs/ENVS.md), or with"
                                   " --all for every id the installed Gymnasium knows (unsupported ones with the reason).")
    p.add_argument("ids", nargs="*", metavar="ID", help="envs to derive and show (default: the documented ones)")
    p.add_argument("--all", action="store_true", help="every id the installed Gymnasium knows")
    add_env_module_option(p)
    add_json_option(p)
    p.set_defaults(func=cmd_envs)

    p = sub.add_parser("collect", help="record episodes of an agent into a dataset")
    path_role(p.add_argument("--agent", metavar="ZIP|DIR", help=agent_help()), "in", FILE_OR_FOLDER)
    p.add_argument("--algo", choices=algorithm_names(), help="algorithm (default: read from the file)")
    add_trust_option(p)
    p.add_argument("--env", required=True, metavar="ID", help=ENV_HELP)
    add_env_module_option(p)
    p.add_argument("--episodes", type=int, default=100, metavar="N", help="how many episodes (default 100)")
    p.add_argument("--seed", type=int, default=0, metavar="S", help="episode i is reset with seed S+i (default 0)")
    p.add_argument("--stochastic", action="store_true", help="sample actions instead of the policy's mode")
    path_role(p.add_argument("--out", required=True, metavar="FILE.parquet", help="the dataset file to write"),
              "out", FILE)
    p.add_argument("--verify", action="store_true", help="replay every episode after writing and check it")
    p.set_defaults(func=cmd_collect)

    p = sub.add_parser("info", help="summarize a dataset file, or the bundled assets of an env")
    path_role(p.add_argument("file", nargs="?", metavar="FILE", help="a dataset .parquet"), "in", FILE)
    p.add_argument("--env", metavar="ID", help="summarize the bundled agent and datasets of this env")
    add_env_module_option(p)
    add_trust_option(p)
    add_json_option(p)
    p.set_defaults(func=cmd_info)

    p = sub.add_parser("train", help="train PPO and record its episodes throughout training")
    p.add_argument("env_id", metavar="ENV_ID", help=ENV_HELP)
    add_env_module_option(p)
    p.add_argument("--timesteps", type=int, required=True, metavar="N",
                   help="environment steps to train for (PPO rounds up to whole rollouts)")
    p.add_argument("--seed", type=int, default=0, metavar="S", help="seed of training (default 0)")
    path_role(p.add_argument("--out", required=True, metavar="DIR",
                             help="folder for agent.zip, training.parquet, frozen.parquet and manifest.json"), "out", FOLDER)

    p.add_argument("--preset", default=DEFAULT_PRESET, choices=list(PRESETS),
                   help="training recipe (default: paper): " + "; ".join(f"{k}: {v.description}" for k, v in PRESETS.items()))
    p.add_argument("--record-every", type=int, default=1, metavar="K",
                   help="record the episodes that begin in every K-th rollout (default 1: all); the weights of"
                        " those rollouts are saved in checkpoints.npz")
    p.add_argument("--frozen-episodes", type=int, default=100, metavar="N",
                   help="episodes of the final agent for frozen.parquet (0: none)")
    p.add_argument("--eval-episodes", type=int, default=20, metavar="N",
                   help="deterministic episodes on unseen seeds for the final evaluation (default 20)")
    add_yes_option(p)
    p.add_argument("--overwrite", action="store_true",
                   help="replace the training run already in --out (by default such a folder is refused)")
    p.set_defaults(func=cmd_train)


def _check_out_dir(out: str, overwrite: bool = False) -> None:
    """``--out DIR`` of train: a new folder (or one that can be made), checked before training starts."""
    check_writable(check_run_dir(out, overwrite) / "manifest.json")


def cmd_envs(args) -> int:
    if args.all and args.ids:
        raise InvalidParameterError("--all lists every id, so it takes no IDs: drop --all, or drop the IDs")
    if args.all:
        ids = known_env_ids()
    else:
        ids = list(args.ids) or list(ENVS.names()) + [i for i in DOCUMENTED_IDS if i not in ENVS]
    specs = []
    with warnings.catch_warnings():
        # Gymnasium warns once per outdated id it is asked about (Ant-v2, ...): with --all, dozens of lines.
        warnings.simplefilter("ignore", DeprecationWarning)
        for env_id in dict.fromkeys(ids):
            try:
                specs.append(get_env_spec(env_id).to_dict())
            except (UnsupportedSpaceError, UnsupportedEnvError, MissingDependencyError) as exc:
                if args.ids:
                    raise  # an id the user named: its reason is the error
                specs.append({"id": env_id, "unsupported": str(exc)})
    if args.json:
        print_json(specs)
        return 0
    for s in specs:
        if "unsupported" in s:
            print(f"{s['id']:<26} unsupported: {s['unsupported']}")
            continue
        kind = f"{s['action_kind']}, {s['n_actions']} actions" + (" (grid)" if s["action_kind"] == "continuous" else "")
        origin = "derived" if s["derived"] else "registered"
        print(f"{s['id']:<26} {origin:<10} {kind:<28} limit {s['max_episode_steps']:<5} route {s['state_route']:<13}"
              f" {s['description']}")
    return 0


def cmd_collect(args) -> int:
    if args.episodes < 1:
        raise InvalidParameterError("--episodes must be at least 1")
    check_range("--episodes", args.episodes, 1, MAX_EPISODES)
    if args.seed < 0:
        raise InvalidParameterError(f"--seed must be 0 or more (env.reset takes non-negative seeds), got {args.seed}")
    check_range("--seed", args.seed, 0, SEED_MAX - (args.episodes - 1),
                why="episode i is reset with seed S+i, and seeds are stored as 64-bit integers")
    if not str(args.out).endswith(".parquet"):
        raise InvalidParameterError(f"--out {args.out}: datasets are Parquet files; give a name ending in .parquet")
    check_writable(args.out)
    check_replayable(args.env)  # a dataset xrl could not replay is refused before it is recorded
    agent = load_agent(resolve_agent(args.env, args.agent), args.env, args.algo, trust=args.trust_agent)
    with progress_bar(args.episodes, "collecting", unit="episode") as update:
        ds = collect(agent, args.episodes, seed=args.seed, stochastic=args.stochastic, progress=update)
    path = save_dataset(ds, args.out)
    if args.verify:
        with progress_bar(len(ds), "verifying replay", unit="episode") as update:
            for i, traj in enumerate(ds.trajectories):
                verify_replay(traj, ds.env_id)
                update(i + 1)
    r = ds.returns()
    print(f"wrote {path}: {len(ds)} episodes, {ds.total_steps} steps, mean return {r.mean():.1f}", file=sys.stderr)
    return 0


def cmd_info(args) -> int:
    if not args.file and not args.env:
        raise InvalidParameterError("give a dataset FILE, or --env ID for the bundled assets")
    if args.file:
        s = dataset_summary(load_dataset(args.file, env_id=args.env))  # with --env: refuse another env's file
        print_json(s) if args.json else print(format_summary(s))
        return 0

    b = bundled(args.env)
    agent = load_agent(b.agent, args.env, trust=args.trust_agent)
    datasets = []
    for kind in ("training", "frozen"):
        s = dataset_summary(load_dataset(b.dataset(kind), env_id=args.env))
        s["kind"] = kind
        datasets.append(s)
    manifest = b.manifest
    out = {
        "env_id": args.env,
        "agent": {"path": str(b.agent), "algorithm": agent.algorithm, "sha256": agent.sha256,
                  "final_evaluation": manifest.get("final_evaluation"), "timesteps": manifest.get("timesteps_done")},
        "datasets": datasets,
    }
    if args.json:
        print_json(out)
        return 0
    a = out["agent"]
    ev = a["final_evaluation"] or {}
    print(f"{args.env}: agent {a['path']} ({a['algorithm']}, {a['timesteps']} training steps;"
          f" evaluation mean return {ev.get('mean_return', float('nan')):.1f} over {ev.get('episodes', '?')} episodes)")
    for s in datasets:
        print(format_summary(s))
    return 0


def cmd_train(args) -> int:
    get_preset(args.preset)
    # Checked before training starts, so a bad value neither wastes a run nor leaves a half-filled --out.
    # The env too: train records datasets, which xrl explains by replaying them.
    check_replayable(args.env_id)
    for flag, value, least, most in (("--timesteps", args.timesteps, 1, MAX_TIMESTEPS),
                                     ("--seed", args.seed, 0, TRAIN_SEED_MAX),
                                     # a rollout has a step at least: K past --timesteps cannot be meant
                                     ("--record-every", args.record_every, 1, max(1, args.timesteps)),
                                     ("--frozen-episodes", args.frozen_episodes, 0, MAX_EPISODES),
                                     ("--eval-episodes", args.eval_episodes, 1, MAX_EPISODES)):
        if value < least:
            raise InvalidParameterError(f"{flag} must be at least {least}, got {value}")
        check_range(flag, value, least, most,
                    why="stable-baselines3 seeds numpy's global generator, which takes 32-bit seeds" if flag == "--seed" else "")
    _check_out_dir(args.out, args.overwrite)
    confirm_job(args, train_estimate(args.preset, args.timesteps))  # after every check, before any work
    with progress_bar(args.timesteps, f"training PPO on {args.env_id}", unit="step") as update:
        result = train(
            args.env_id, args.timesteps, args.seed, args.out, record_every=args.record_every,
            frozen_episodes=args.frozen_episodes, eval_episodes=args.eval_episodes, progress=update,
            preset=args.preset, overwrite=args.overwrite,
        )
    m = result.manifest
    ev = m.get("final_evaluation") or {}
    state = "interrupted; kept" if m["interrupted"] else "done"
    print(f"{state}: {result.agent_path}, {m['episodes_recorded']} recorded episodes in {result.training_dataset}"
          f" ({m['wall_time_s']} s); evaluation mean return {ev.get('mean_return', float('nan')):.1f}", file=sys.stderr)
    return 130 if m["interrupted"] else 0
