"""``xrl render``: a frame, or the original and its counterfactual branches side by side as video."""

from __future__ import annotations

import sys
from pathlib import Path

from xrl_core.cli.common import (
    add_env_options,
    add_policy_option,
    check_range,
    check_step_count,
    load_agent_arg,
    load_dataset_arg,
    policy_source_arg,
    progress_bar,
)
from xrl_core.cli.paths import FILE, path_role
from xrl_core.counterfactuals.records import CounterfactualConfig, cached_counterfactuals
from xrl_core.envs.replay import check_step
from xrl_core.envs.spec import get_env_spec
from xrl_core.foundations.errors import InvalidParameterError, UnsupportedFormatError
from xrl_core.foundations.io import check_writable
from xrl_core.render import counterfactual_paths, counterfactual_video, frame_png
from xrl_core.render.video import require_ffmpeg

OUTPUT_SUFFIXES = (".mp4", ".gif", ".png")
MIN_FPS, MAX_FPS = 1.0, 60.0
MAX_LEAD_IN = 10_000


def register(sub) -> None:
    p = sub.add_parser(
        "render",
        help="render a frame (.png) or the original and its branches side by side (.mp4, .gif)",
        description="For .png: the frame at step T of the episode. For .mp4/.gif: the original episode, its null"
        " branch (the agent's own action at T, then the same policy playing on: what the verdict compares with)"
        " and one counterfactual branch per chosen action forced at step T (the agent plays on until the episode"
        " ends or reaches the env's time limit), side by side, starting a few steps before T; with sampled"
        " continuations each panel shows the first of them.",
    )
    add_env_options(p)
    add_policy_option(p)
    p.add_argument("--trajectory", required=True, type=int, metavar="EPISODE_ID", help="episode id in the dataset")
    p.add_argument("--step", required=True, type=int, metavar="T", help="the branch step (or the frame for .png)")
    p.add_argument("--actions", default="all", metavar="all|A1,A2",
                   help="actions to force at T: all (every action but the one taken) or indices/names, comma-separated")
    p.add_argument("--fps", type=float, default=30.0, metavar="F",
                   help=f"video frames per second, {MIN_FPS:g}..{MAX_FPS:g} (default 30; GIF caps at 10)")
    p.add_argument("--hold", type=int, default=1, metavar="N", help="hold the forced action for N steps (default 1)")
    p.add_argument("--scale", type=float, default=None, metavar="S",
                   help="panel size relative to the env's frame, 0.05..2 (default 0.5; 1 for .png)")
    p.add_argument("--lead-in", type=int, default=10, metavar="N",
                   help=f"start the video N steps before T, 0..{MAX_LEAD_IN} (default 10)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    path_role(p.add_argument("--out", required=True, metavar="FILE.mp4|FILE.gif|FILE.png"), "out", FILE)
    p.set_defaults(func=cmd_render)


def output_kind(out: str) -> str:
    suffix = Path(out).suffix.lower()
    if suffix not in OUTPUT_SUFFIXES:
        raise UnsupportedFormatError(
            f"cannot write {out}: {suffix or 'no suffix'} is not a supported output; use .mp4 (H.264 video),"
            " .gif (animated) or .png (the frame at --step)"
        )
    return suffix[1:]


def _action_index(piece: str, spec) -> int | None:
    if piece.isdigit():
        k = int(piece)
        return k if k < spec.n_actions else None
    for k, name in enumerate(spec.action_names):
        if name.lower() == piece.lower():
            return k
    return None


def parse_actions(text: str, spec) -> str | tuple[int, ...]:
    """``all``, or action indices/names separated by commas (names may contain commas themselves)."""
    text = text.strip()
    if text.lower() == "all":
        return "all"
    tokens = text.split(",")
    chosen: list[int] = []
    i = 0
    while i < len(tokens):
        # Longest match first, so "main engine full, left booster [+1,-1]" stays one name.
        match = next(((k, j) for j in range(len(tokens), i, -1)
                      if (k := _action_index(",".join(tokens[i:j]).strip(), spec)) is not None), None)
        if match is None:
            valid = "; ".join(f"{k}: {name}" for k, name in enumerate(spec.action_names))
            raise InvalidParameterError(
                f"--actions {text!r}: {tokens[i].strip()!r} is not an action of {spec.id}; use all, or indices"
                f" or names from: {valid}"
            )
        chosen.append(match[0])
        i = match[1]
    return tuple(dict.fromkeys(chosen))


def cmd_render(args) -> int:
    kind = output_kind(args.out)
    # Checked before any work, under the option's own name (the renderer would say panel_scale, or
    # write a degenerate 1-pixel PNG for a negative scale, or take 0 as the default).
    if args.scale is not None and not 0.05 <= args.scale <= 2.0:
        raise InvalidParameterError(f"--scale must lie in 0.05..2, got {args.scale}")
    if args.lead_in < 0:
        raise InvalidParameterError(f"--lead-in must be 0 or more, got {args.lead_in}")
    check_range("--lead-in", args.lead_in, 0, MAX_LEAD_IN)
    if args.hold < 1:
        raise InvalidParameterError(f"--hold must be at least 1, got {args.hold}")
    check_step_count("--hold", args.hold, args.env)
    if not args.fps > 0:
        raise InvalidParameterError(f"--fps must be positive, got {args.fps}")
    if not MIN_FPS <= args.fps <= MAX_FPS:
        raise InvalidParameterError(f"--fps must lie in {MIN_FPS:g}..{MAX_FPS:g}, got {args.fps:g}")
    check_writable(args.out)
    spec = get_env_spec(args.env)
    dataset = load_dataset_arg(args)
    traj = dataset.by_id(args.trajectory)

    if kind == "png":
        step = check_step(traj, args.step, allow_final=True)
        out = frame_png(args.env, traj, step, args.out, scale=1.0 if args.scale is None else args.scale)
        print(f"wrote {out}: episode {traj.episode_id}, step {step} of {traj.length}", file=sys.stderr)
        return 0

    step = check_step(traj, args.step)
    alternatives = parse_actions(args.actions, spec)
    if kind == "mp4":
        require_ffmpeg()  # before the branches are played, not after
    agent = load_agent_arg(args)
    policies = policy_source_arg(args, agent, dataset).for_trajectory(traj)
    config = CounterfactualConfig(branch_steps=(step,), alternatives=alternatives, hold=args.hold)
    n_alt = spec.n_actions - 1 if alternatives == "all" else len(alternatives)
    with progress_bar(n_alt, "branches", unit="branch", quiet=args.quiet) as update:
        result = cached_counterfactuals(agent, traj, config, progress=update, policies=policies)

    n_panels = len(counterfactual_paths(result, traj, step))
    # The video's frame count is known once it is planned; the callback sets it.
    with progress_bar(None, "rendering", unit="frame", quiet=args.quiet) as update:
        out = counterfactual_video(result, traj, step, args.out, fps=args.fps, panel_scale=args.scale,
                                   lead_in=args.lead_in, progress=update)
    shown = n_panels - 2  # the original and the null branch (the agent's own action, played on) come first
    print(f"wrote {out}: {n_panels} panels (original, own action played on + {shown} branch{'' if shown == 1 else 'es'}"
          f" from step {step}). {result.verdict}", file=sys.stderr)
    return 0
