"""Entry point of ``xrl``: one parser, subcommands contributed by the modules below."""

from __future__ import annotations

import argparse
import difflib
import importlib
import os
import re
import sys
import warnings

from xrl_core import __version__
from xrl_core.cli.paths import check_paths
from xrl_core.envs.spec import ENV_MODULES_VAR, load_env_modules
from xrl_core.foundations.cache import check_cache_settings
from xrl_core.foundations.errors import XRLError
from xrl_core.foundations.plugins import load_plugins

# Each module defines register(subparsers); each subcommand sets func=callable(args) -> int.
COMMAND_MODULES = [
    "xrl_core.cli.foundation",
    "xrl_core.cli.analysis",
    "xrl_core.cli.explain_cmd",
    "xrl_core.cli.render_cmd",
    "xrl_core.cli.report_cmd",
    "xrl_core.cli.fidelity_cmd",
    "xrl_core.cli.minari_cmd",
    "xrl_core.cli.warm_cmd",
    "xrl_core.cli.drift_cmd",
    "xrl_core.cli.agreement_cmd",
]


class OneLineParser(argparse.ArgumentParser):
    """argparse, with its errors as one ``error: ...`` line (not the usage block) and exit code 2."""

    def error(self, message: str):
        hint = _did_you_mean(message)
        tail = f". Did you mean {hint!r}? See {self.prog} --help" if hint else f"; see {self.prog} --help"
        self.exit(2, f"error: {_one_line(f'{self.prog}: {message}')}{tail}\n")


def build_parser() -> argparse.ArgumentParser:
    load_plugins()  # before the options: the choices and help texts come from the registries
    parser = OneLineParser(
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
    try:
        parser = build_parser()
    except XRLError as exc:  # a plugin that cannot be loaded
        print(f"error: {_one_line(str(exc))}", file=sys.stderr)
        return 2
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # --help, --version, or a usage error already printed as one line
        return exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 2)
    held = _HeldWarnings()
    try:
        with held:
            # Before any work: no path that is empty, a FIFO or device, or an output over an input; no
            # cache variable that would write where the user did not mean.
            check_paths(parser, args)
            check_cache_settings()
            if getattr(args, "env_module", None) or os.environ.get(ENV_MODULES_VAR, "").strip():
                # Every command, before any work: a bad module in the variable is one line whatever the command
                # (and whether or not an env spec it would register was derived earlier in this process).
                load_env_modules(getattr(args, "env_module", None) or ())
            code = int(args.func(args) or 0)
        held.replay()
        return code
    except XRLError as exc:
        print(f"error: {_one_line(str(exc))}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        # The reader went away (`xrl rank ... | head`): not an error of ours, and nothing to say.

        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 141
    except OSError as exc:
        # The machine, not xrl: a full disk, a file removed mid-run, no permission.
        where = f" ({exc.filename})" if getattr(exc, "filename", None) else ""
        print(f"error: {_one_line(f'{exc.strerror or type(exc).__name__}{where}')}", file=sys.stderr)
        return 2


class _HeldWarnings:
    """Python warnings raised while a command runs, held back: shown after a command that succeeds (or
    fails with a traceback), dropped when it fails with its one ``error:`` line, which is then all stderr
    says (a library's DeprecationWarning before the error read as part of it)."""

    def __init__(self) -> None:
        self._catcher = warnings.catch_warnings(record=True)
        self.caught: list = []

    def __enter__(self):
        self.caught = self._catcher.__enter__()
        return self

    def __exit__(self, kind, exc, tb):
        self._catcher.__exit__(kind, exc, tb)
        handled = kind is not None and issubclass(kind, (XRLError, KeyboardInterrupt, BrokenPipeError, OSError))
        if kind is not None and not handled:
            self.replay()  # a traceback follows: the warnings may explain it
        return False

    def replay(self) -> None:
        caught, self.caught = self.caught, []
        for w in caught:
            warnings.warn_explicit(w.message, w.category, w.filename, w.lineno, source=w.source)


def _did_you_mean(message: str) -> str:
    """The choice closest to argparse's "invalid choice: 'rnak' (choose from ...)" ('rank'), as xrl's registries offer."""
    m = re.search(r"invalid choice: '([^']*)' \(choose from (.*)\)", message)
    close = difflib.get_close_matches(m.group(1), re.findall(r"'([^']*)'", m.group(2)), 1) if m else []
    return close[0] if close else ""


def _one_line(text: str) -> str:
    # Every line break str.splitlines knows (\r, \x1c-\x1e, \x85, \u2028, ...): a name echoed from the
    # command line or a file may hold any of them, and the error must stay one line.
    return " ".join(text.splitlines()).strip()


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
