"""The CLI's commands and their path options, read off the argparse definitions (tests of issue 30).

A new command or a new path option is covered by the tests that use this module without editing
them; a new *required* option needs a value in :data:`REQUIRED_VALUES` (the tests fail loudly until
it has one).
"""

from __future__ import annotations

import argparse
import re

from xrl_core.cli.main import build_parser
from xrl_core.cli.paths import FILE, FILE_OR_FOLDER, FOLDER, path_actions

ENV = "Acrobot-v1"
# Values for the required options and positionals that are not paths: enough to reach the path checks.
REQUIRED_VALUES = {"env": ENV, "env_id": ENV, "timesteps": "64", "metrics": "v_goal", "trajectory": "0", "step": "1",
                   "dataset": f"assets/{ENV}/frozen.parquet", "source": "xrl/absent-v0"}
# What a path option looks like in its help: a test checks that every such option is marked.
PATHISH = re.compile(r"FILE|DIR|ZIP|PATH|DATASET|\.parquet|\.md|\.html|\.mp4", re.I)


def commands() -> dict[str, argparse.ArgumentParser]:
    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return dict(sub.choices)


def flag(action: argparse.Action) -> str | None:
    return action.option_strings[-1] if action.option_strings else None


def suffix(action: argparse.Action) -> str:
    """The suffix an output option asks for (FILE.parquet, FILE.mp4|FILE.gif|FILE.png, ...)."""
    m = re.search(r"\.(\w+)", str(action.metavar or ""))
    return f".{m.group(1)}" if m else ""


def _required(a: argparse.Action, out_root: str) -> str:
    role = getattr(a, "xrl_path", None)
    if role is not None and role.direction == "out":  # a new path of the right kind and suffix
        return f"{out_root}/new_{a.dest}" + ("_folder" if role.kind == FOLDER else suffix(a))
    return REQUIRED_VALUES[a.dest]  # KeyError: give the new required option or positional a value above


def argv_for(name: str, parser: argparse.ArgumentParser, values: dict[str, str], out_root: str = "/nonexistent") -> list[str]:
    """``xrl NAME ...`` with ``values`` (dest -> value) and every other required option or positional filled
    (a required output with a new path below ``out_root``)."""
    argv = [name]
    positionals = [a for a in parser._actions if not a.option_strings]
    for a in positionals:
        if a.dest in values:
            argv.append(values[a.dest])
        elif a.nargs not in ("?", "*"):
            argv.append(_required(a, out_root))
    for a in parser._actions:
        if not a.option_strings or isinstance(a, argparse._HelpAction):
            continue
        if a.dest in values:
            argv += [flag(a), values[a.dest]]
        elif a.required:
            argv += [flag(a), _required(a, out_root)]
    # info takes FILE or --env: give it the env only when its FILE is not the option under test
    if name == "info" and "file" not in values and "env" not in values:
        argv += ["--env", ENV]
    return argv


def path_options() -> list[tuple[str, argparse.ArgumentParser, argparse.Action]]:
    """(command, its parser, the action) for every marked path option of every command."""
    return [(name, p, a) for name, p in commands().items() for a in path_actions(p)]


def label(action: argparse.Action) -> str:
    return flag(action) or action.metavar or action.dest


__all__ = ["ENV", "FILE", "FILE_OR_FOLDER", "FOLDER", "PATHISH", "argv_for", "commands", "flag", "label", "suffix",
           "path_options"]
