"""Every path a command takes, checked once, before any work (issue 30).

Each path option is marked where it is defined (:func:`path_role`): an input or an output, a file
or a folder. :func:`check_paths` then refuses, with one line:

- an empty path (``--out ""`` would write into the working directory);
- an input that exists but is not what it should be: a FIFO, a character or block device, a socket
  (reading one blocks forever or never ends), a folder where a file is expected, or a file where a
  folder is;
- an output that exists and is such a special file, or of the wrong kind;
- an output that is one of the command's inputs (the same path, a symlink to it, a hard link of
  it), lies inside an input folder, or is a folder that holds an input: writing it would destroy or
  change what the command reads.

A missing input is left to the loaders, which name what to do. ``xrl_core`` functions called
directly do not pass through here; the CLI is where paths come from a user.
"""

from __future__ import annotations

import argparse
import os
import stat
from dataclasses import dataclass

from xrl_core.data.assets import assets_root
from xrl_core.data.minari_io import minari_root
from xrl_core.envs.spec import ENVS
from xrl_core.foundations.errors import InvalidParameterError, OutputPathError

FILE, FOLDER, FILE_OR_FOLDER = "file", "folder", "file or folder"
# Values of a path option that are words, not paths (--policy episode|final).
KEYWORDS = {"policy": ("episode", "final")}


@dataclass(frozen=True)
class PathRole:
    direction: str  # "in" or "out"
    kind: str  # FILE, FOLDER or FILE_OR_FOLDER
    # An input that may also be a name instead of a path (import-minari's dataset id): not checked when absent.
    keywords: tuple[str, ...] = ()


def path_role(action: argparse.Action, direction: str, kind: str = FILE) -> argparse.Action:
    """Mark ``action`` (what ``add_argument`` returned) as a path input or output of ``kind``."""
    if direction not in ("in", "out") or kind not in (FILE, FOLDER, FILE_OR_FOLDER):
        raise ValueError(f"bad path role {direction!r}, {kind!r}")
    action.xrl_path = PathRole(direction, kind, KEYWORDS.get(action.dest, ()))
    return action


def path_actions(parser: argparse.ArgumentParser) -> list[argparse.Action]:
    """The path options of one subcommand's parser."""
    return [a for a in parser._actions if getattr(a, "xrl_path", None) is not None]


_KIND_NAMES = (
    (stat.S_ISFIFO, "a named pipe (FIFO)"),
    (stat.S_ISCHR, "a character device"),
    (stat.S_ISBLK, "a block device"),
    (stat.S_ISSOCK, "a socket"),
    (stat.S_ISDIR, "a folder"),
    (stat.S_ISREG, "a regular file"),
)


def _what(mode: int) -> str:
    return next((name for test, name in _KIND_NAMES if test(mode)), "a special file")


def _fits(mode: int, kind: str) -> bool:
    if kind == FILE:
        return stat.S_ISREG(mode)
    if kind == FOLDER:
        return stat.S_ISDIR(mode)
    return stat.S_ISREG(mode) or stat.S_ISDIR(mode)


def _stat(path: str):
    try:
        return os.stat(path)  # follows symlinks: what the command would open
    except (OSError, ValueError):  # missing, no permission, a name too long, a NUL byte: the loaders say
        return None


def check_not_empty(flag: str, value: str, role: PathRole) -> None:
    if not str(value).strip():
        what = "a folder" if role.kind == FOLDER else "a file"
        raise (OutputPathError if role.direction == "out" else InvalidParameterError)(
            f"{flag} is empty; give the path of {what} (an empty path would mean the working directory)")


def check_kind(flag: str, value: str, role: PathRole, st) -> None:
    """An existing path of the kind the option takes: a special file (FIFO, device, socket) never is."""
    if st is None or _fits(st.st_mode, role.kind):
        return
    want = {FILE: "a regular file", FOLDER: "a folder", FILE_OR_FOLDER: "a regular file or a folder"}[role.kind]
    if role.direction == "in":
        raise InvalidParameterError(f"{flag} {value} is {_what(st.st_mode)}, not {want}; give the path of {want}")
    raise OutputPathError(f"{flag} {value} exists and is {_what(st.st_mode)}, not {want}; choose another path")


def _real(path: str) -> str:
    return os.path.normcase(os.path.realpath(os.path.abspath(path)))


def _same(a: str, a_st, b: str, b_st) -> bool:
    if a_st is not None and b_st is not None:
        return (a_st.st_dev, a_st.st_ino) == (b_st.st_dev, b_st.st_ino)
    return _real(a) == _real(b)


def _inside(inner: str, folder: str, folder_st) -> bool:
    """Whether ``inner`` lies below ``folder``: by resolved path, or an existing ancestor that is the folder itself."""
    if folder_st is None or not stat.S_ISDIR(folder_st.st_mode):
        return False  # a path below a file, or below nothing yet, holds no input
    real_inner, real_folder = _real(inner), _real(folder)
    if real_inner != real_folder and real_inner.startswith(real_folder.rstrip(os.sep) + os.sep):
        return True
    here = os.path.dirname(os.path.abspath(inner))
    while True:
        st = _stat(here)
        if st is not None and (st.st_dev, st.st_ino) == (folder_st.st_dev, folder_st.st_ino):
            return True
        parent = os.path.dirname(here)
        if parent == here:
            return False
        here = parent


def check_overlap(command: str, outputs: list[tuple[str, str, object]], inputs: list[tuple[str, str, object]]) -> None:
    """Refuse an output that is, or lies inside, or holds, one of the inputs. Items: (flag, path, stat or None)."""
    for out_flag, out, out_st in outputs:
        for in_flag, src, in_st in inputs:
            if _same(out, out_st, src, in_st):
                how = "folder" if in_st is not None and stat.S_ISDIR(in_st.st_mode) else "file"
                raise OutputPathError(f"{command} {out_flag} {out} is the same {how} as its input {in_flag} {src};"
                                      f" writing it would destroy that input: give {out_flag} another path")
            if _inside(out, src, in_st):
                raise OutputPathError(f"{command} {out_flag} {out} lies inside its input folder {in_flag} {src};"
                                      f" writing there would change that input: give {out_flag} a path outside it")
            if _inside(src, out, out_st):
                raise OutputPathError(f"{command} {out_flag} {out} holds its input {in_flag} {src}; writing the"
                                      f" folder would destroy that input: give {out_flag} another path")


def _default_inputs(args) -> list[tuple[str, str]]:
    """The bundled files a command reads when --agent / --dataset are not given: its env's, or every
    registered env's for a command that runs over all of them without --env (reproduce)."""
    if not hasattr(args, "dataset_kind"):
        return []
    try:
        env = getattr(args, "env", None)
        envs = [env] if env else list(ENVS.names())
        folders = [assets_root() / e for e in envs if e in ENVS]
    except Exception:  # noqa: BLE001 - a default that cannot be resolved is the command's own error, later
        return []
    kinds = [args.dataset_kind] if getattr(args, "env", None) else ["training", "frozen"]
    found = []
    for folder in folders:
        if hasattr(args, "agent") and not args.agent:
            found.append(("--agent (default)", str(folder / "agent.zip")))
        if hasattr(args, "dataset") and not args.dataset:
            found += [("--dataset (default)", str(folder / f"{kind}.parquet")) for kind in kinds]
    return found


def check_paths(parser: argparse.ArgumentParser, args) -> None:
    """Every path option of the command ``args`` came from: the checks in this module's docstring."""
    sub = _subparser(parser, args)
    if sub is None:
        return
    given = []  # (flag, value, role, stat or None)
    for action in path_actions(sub):
        value = getattr(args, action.dest, None)
        if value is None:
            continue
        flag, value, role = _flag(args, action), str(value), action.xrl_path
        check_not_empty(flag, value, role)
        if value in role.keywords:
            continue
        st = _stat(value)
        if st is None and role.direction == "in" and action.dest == "source":  # import-minari: a dataset id
            store = _minari_store_folder(value)
            st = _stat(store) if store else None
            value = store if st is not None else value
        given.append((flag, value, role, st))
    outputs = [(f, v, st) for f, v, r, st in given if r.direction == "out"]
    if outputs:  # first: an output that is an input is refused as that, whatever else is wrong with it
        inputs = [(f, v, st) for f, v, r, st in given if r.direction == "in" and st is not None]
        inputs += [(f, v, st) for f, v in _default_inputs(args) if (st := _stat(v)) is not None]
        check_overlap(f"xrl {args.command}", outputs, inputs)
    for flag, value, role, st in given:
        check_kind(flag, value, role, st)


def _flag(args, action: argparse.Action) -> str:
    if action.option_strings:
        return action.option_strings[-1]
    return action.metavar or action.dest.upper()


def _minari_store_folder(dataset_id: str) -> str | None:
    if not dataset_id.strip() or dataset_id.startswith(("/", ".")) or ".." in dataset_id.split("/"):
        return None
    return str(minari_root() / dataset_id)


def _subparser(parser: argparse.ArgumentParser, args):
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return action.choices.get(getattr(args, "command", None))
    return None
