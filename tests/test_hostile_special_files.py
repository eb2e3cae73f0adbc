"""Special files as paths (issue 30: a FIFO as --dataset blocked forever, /dev/zero as --agent read until
memory ran out, and a FIFO was said not to exist).

Generated from the argparse definitions: every path option of every command x {a FIFO, a character
device (/dev/zero), the wrong kind (a folder where a file is read, a file where a folder is), a missing
path (inputs)}. The cases run in one child process, each under an alarm and the child under a memory
limit, so a regression shows as a failed case, not a hung suite. Each must end with one ``error:``
line (no traceback, no warnings before it) that says what the path is.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from _cli_paths import FILE, FOLDER, argv_for, label, path_options, run_cases

CASE_TIMEOUT_S = 60
KINDS = ("fifo", "char device", "wrong kind", "missing")
EXPECTED_WORDS = {"fifo": "named pipe (FIFO)", "char device": "character device"}

def _value(kind: str, role, root: Path) -> str | None:
    if kind == "fifo":
        return str(root / "fifo")
    if kind == "char device":
        return "/dev/zero"
    if kind == "wrong kind":
        if role.kind == FILE:
            return str(root / "a_folder")
        if role.kind == FOLDER:
            return str(root / "a_file.parquet")
        return None  # a file or a folder: both are right
    assert kind == "missing"
    return str(root / "missing" / "nothing.parquet") if role.direction == "in" else None  # a new output is fine


def _cases(root: Path) -> list[tuple[str, list[str]]]:
    out = []
    for name, parser, action in path_options():
        for kind in KINDS:
            value = _value(kind, action.xrl_path, root)
            if value is not None:
                out.append((f"{name} {label(action)}: {kind}", argv_for(name, parser, {action.dest: value},
                                                                                  str(root / "outputs"))))
    return out


CASE_IDS = [case_id for case_id, _ in _cases(Path("/x"))]


@pytest.fixture(scope="module")
def results(tmp_path_factory):
    root = tmp_path_factory.mktemp("special")
    os.mkfifo(root / "fifo")
    (root / "a_folder").mkdir()
    (root / "a_file.parquet").write_bytes(b"not a folder")
    (root / "outputs").mkdir()
    return run_cases(_cases(root), root, CASE_TIMEOUT_S)


def test_the_generator_covers_every_path_option():
    options = {(n, label(a)) for n, _, a in path_options()}
    assert {("info", "FILE"), ("rank", "--dataset"), ("explain", "--agent"), ("explain", "--policy"),
            ("explain", "--checkpoints"), ("render", "--out"), ("train", "--out"), ("import-minari", "PATH_OR_ID"),
            ("export-minari", "DATASET"), ("reproduce", "--runs")} <= options
    assert len(CASE_IDS) >= 3 * len(options)


@pytest.mark.parametrize("case_id", CASE_IDS)
def test_a_special_file_is_one_line_never_a_hang(results, case_id):
    r = results[case_id]
    lines = r["stderr"].strip().splitlines()
    assert r["code"] == 2, (r["code"], lines[-5:])
    assert len(lines) == 1 and lines[0].startswith("error:"), lines
    kind = case_id.rsplit(": ", 1)[1]
    if kind in EXPECTED_WORDS:
        assert EXPECTED_WORDS[kind] in lines[0], lines[0]
    if kind != "missing":
        assert "does not exist" not in lines[0] and "no such" not in lines[0].lower(), lines[0]

