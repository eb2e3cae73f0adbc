"""The CLI's commands and their path options, read off the argparse definitions (tests of issue 30).

A new command or a new path option is covered by the tests that use this module without editing
them; a new *required* option needs a value in :data:`REQUIRED_VALUES` (the tests fail loudly until
it has one).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import textwrap
from pathlib import Path

from xrl_core.cli.main import build_parser
from xrl_core.cli.paths import FILE, FILE_OR_FOLDER, FOLDER, path_actions

ENV = "Acrobot-v1"
# Values for the required options and positionals that are not paths: enough to reach the path checks.
REQUIRED_VALUES = {"env": ENV, "env_id": ENV, "timesteps": "64", "metrics": "v_goal", "trajectory": "0", "step": "1",
                   "dataset": f"assets/{ENV}/frozen.parquet", "source": "xrl/absent-v0"}
# Whatever a regression lets a command do, it must not write into the checkout: reproduce without --env
# writes docs/RESULTS.md unless told not to.
SAFE_FLAGS = {"reproduce": ["--no-write"]}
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


def argv_for(name: str, parser: argparse.ArgumentParser, values: dict[str, str], out_root: str) -> list[str]:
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
    argv += SAFE_FLAGS.get(name, [])
    # info takes FILE or --env: give it the env only when its FILE is not the option under test
    if name == "info" and "file" not in values and "env" not in values:
        argv += ["--env", ENV]
    return argv


def path_options() -> list[tuple[str, argparse.ArgumentParser, argparse.Action]]:
    """(command, its parser, the action) for every marked path option of every command."""
    return [(name, p, a) for name, p in commands().items() for a in path_actions(p)]


def label(action: argparse.Action) -> str:
    return flag(action) or action.metavar or action.dest


_CHILD = textwrap.dedent("""
    import contextlib, io, json, resource, signal, sys, traceback
    resource.setrlimit(resource.RLIMIT_AS, (3 * 2**30, 3 * 2**30))  # /dev/zero read whole: MemoryError, not the OOM killer
    from xrl_core.cli.main import main

    class Hung(BaseException):
        pass

    def alarm(*_):
        raise Hung()

    signal.signal(signal.SIGALRM, alarm)
    cases, timeout = json.load(open(sys.argv[1])), int(sys.argv[2])
    for case_id, argv in cases:
        err = io.StringIO()
        signal.alarm(timeout)  # a hang in Python code; one in C (open() of a FIFO) the parent sees
        try:
            with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
                code = main(argv)
        except Hung:
            code = "hung"
        except BaseException as exc:  # noqa: BLE001 - recorded, the test fails on it
            code = "raised " + "".join(traceback.format_exception_only(type(exc), exc)).strip()
        finally:
            signal.alarm(0)
        print(json.dumps([case_id, {"code": code, "stderr": err.getvalue()}]), file=sys.__stdout__, flush=True)
""")


def run_cases(cases: list, root: Path, timeout: float) -> dict:
    """Every case's exit code and stderr, run in a child process (restarted past a case that hangs in C code,
    where no alarm reaches: such a case is recorded as hung)."""
    import selectors

    results: dict = {}
    # A warning printed would show in stderr; the cache in the test's folder, whatever a regression writes.
    env = {**os.environ, "PYTHONWARNINGS": "default", "XRL_CACHE_DIR": str(root / "cache")}
    todo = list(cases)
    while todo:
        (root / "cases.json").write_text(json.dumps(todo))
        proc = subprocess.Popen([sys.executable, "-c", _CHILD, str(root / "cases.json"), str(int(timeout))],
                                stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, env=env,
                                cwd=Path(__file__).resolve().parent.parent)
        sel = selectors.DefaultSelector()
        sel.register(proc.stdout, selectors.EVENT_READ)
        while True:
            if not sel.select(timeout * 1.5 + 10):  # no case finished in time: the next one hangs
                proc.kill()
                proc.wait()
                results[todo[0][0]] = {"code": "hung", "stderr": ""}
                todo = todo[1:]
                break
            line = proc.stdout.readline()
            if not line:  # the child ended (every case done, or it died on one)
                proc.wait()
                if todo:
                    results[todo[0][0]] = {"code": f"child died ({proc.returncode})", "stderr": ""}
                    todo = todo[1:]
                break
            case_id, result = json.loads(line)
            results[case_id] = result
            todo = [c for c in todo if c[0] != case_id]
        proc.stdout.close()
    return results


__all__ = ["ENV", "FILE", "FILE_OR_FOLDER", "FOLDER", "PATHISH", "argv_for", "commands", "flag", "label",
           "run_cases", "suffix"]
