"""Entry point of ``xrl``: one parser, subcommands contributed by the modules below."""

from __future__ import annotations

import argparse
import importlib
import sys

from xrl_core import __version__
from xrl_core.errors import XRLError

# Each module defines register(subparsers); each subcommand sets func=callable(args) -> int.
COMMAND_MODULES = [
    "xrl_core.cli.foundation",
    "xrl_core.cli.analysis",
    "xrl_core.cli.explain_cmd",
    "xrl_core.cli.render_cmd",
    "xrl_core.cli.report_cmd",
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="xrl",
        description="Trajectory explanations for RL agents: rank episodes by importance, branch counterfactuals, render them.",
    )
    parser.add_argument("--version", action="version", version=f"xrl {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except XRLError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        # The reader went away (`xrl rank ... | head`): not an error of ours, and nothing to say.
        import os

        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 141


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
