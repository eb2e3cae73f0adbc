"""No command writes over any of its inputs (issue 30: `fidelity --dataset d.parquet --out d.parquet`
replaced its own input with fidelity records, exit 0).

The cases are generated from the argparse definitions: every output option of every command against
every input option of that command (and the bundled files it reads by default), with the output
given as the same path, a symlink to the input, a hard link of it, a path inside an input folder
(directly and through a symlinked folder), or a folder that holds the input. Each must be refused
with one ``error:`` line naming the output option, before any work, the input left byte for byte.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from _cli_paths import ENV, FILE, FOLDER, PATHISH, argv_for, commands, label, path_options, suffix

from xrl_core.cli.main import main

INPUT_BYTES = b"an input the command must not overwrite\n"


def _cases():
    out = []
    for name, parser, _ in {(n, id(p)): (n, p, None) for n, p, _ in path_options()}.values():
        actions = [a for a in parser._actions if getattr(a, "xrl_path", None)]
        outs = [a for a in actions if a.xrl_path.direction == "out"]
        ins = [a for a in actions if a.xrl_path.direction == "in"]
        for o in outs:
            for i in ins:
                relations = []
                if i.xrl_path.kind != FOLDER:
                    relations += ["same path", "symlink to it", "hard link of it"]
                    if o.xrl_path.kind == FOLDER:
                        relations.append("folder holding it")
                if i.xrl_path.kind != FILE:
                    relations += ["same folder", "inside the folder", "inside via a symlinked folder"]
                for rel in relations:
                    out.append(pytest.param(name, o.dest, i.dest, rel, id=f"{name} {label(o)} vs {label(i)}: {rel}"))
            for default in ("agent", "dataset"):
                if any(a.dest == default for a in ins) and any(a.dest == "dataset_kind" for a in parser._actions):
                    out.append(pytest.param(name, o.dest, default, "bundled default",
                                            id=f"{name} {label(o)} vs the bundled {default}"))
    return out


CASES = _cases()


def test_the_generator_covers_every_command_that_writes():
    writers = {n for n, p in commands().items()
               if any(getattr(a, "xrl_path", None) and a.xrl_path.direction == "out" for a in p._actions)}
    assert writers >= {"collect", "train", "reproduce", "render", "report", "fidelity", "export-minari", "import-minari"}
    assert {c.values[0] for c in CASES} == writers - {"train"}  # train reads no path: nothing to write over
    assert len(CASES) >= 60


def test_every_path_option_is_marked_as_input_or_output():
    # A path option without a mark would escape the checks (and these tests): refuse to let one in.
    for name, parser in commands().items():
        for a in parser._actions:
            looks_like_path = a.dest == "out" or bool(PATHISH.search(str(a.metavar or "")))
            if looks_like_path and a.dest not in ("dataset_id",):
                assert getattr(a, "xrl_path", None) is not None, f"{name} {label(a)} takes a path but is not marked"


def _layout(tmp_path: Path, out_action, in_dest: str, relation: str, assets: Path):
    """(values for argv, the input path whose bytes must survive)."""
    out_dest, out_kind, ext = out_action.dest, out_action.xrl_path.kind, suffix(out_action)  # not refused for its suffix
    src = tmp_path / f"src{ext}"
    folder = tmp_path / "src_folder"
    folder.mkdir()
    (folder / f"inside{ext}").write_bytes(INPUT_BYTES)
    src.write_bytes(INPUT_BYTES)
    if relation == "same path":
        return {in_dest: str(src), out_dest: str(src)}, src
    if relation == "symlink to it":
        (tmp_path / f"link{ext}").symlink_to(src)
        return {in_dest: str(src), out_dest: str(tmp_path / f"link{ext}")}, src
    if relation == "hard link of it":
        os.link(src, tmp_path / f"hard{ext}")
        return {in_dest: str(src), out_dest: str(tmp_path / f"hard{ext}")}, src
    inside = folder / f"inside{ext}"
    if relation == "folder holding it":
        return {in_dest: str(inside), out_dest: str(folder)}, inside
    if relation == "same folder":
        return {in_dest: str(folder), out_dest: str(folder)}, inside
    new = "new_folder" if out_kind == FOLDER else f"new{ext}"
    if relation == "inside the folder":
        return {in_dest: str(folder), out_dest: str(folder / new)}, inside
    if relation == "inside via a symlinked folder":
        (tmp_path / "folder_link").symlink_to(folder, target_is_directory=True)
        return {in_dest: str(folder), out_dest: str(tmp_path / "folder_link" / new)}, inside
    assert relation == "bundled default"
    name = "agent.zip" if in_dest == "agent" else "training.parquet"
    return {out_dest: str(assets / ENV / name)}, assets / ENV / name


@pytest.fixture
def fake_assets(tmp_path, monkeypatch):
    """XRL_ASSETS pointed at stand-ins, so a regression overwrites these, never the real bundled files."""
    root = tmp_path / "assets"
    (root / ENV).mkdir(parents=True)
    for name in ("agent.zip", "training.parquet", "frozen.parquet"):
        (root / ENV / name).write_bytes(INPUT_BYTES)
    monkeypatch.setenv("XRL_ASSETS", str(root))
    return root


@pytest.mark.parametrize("command, out_dest, in_dest, relation", CASES)
def test_no_command_writes_over_its_input(command, out_dest, in_dest, relation, tmp_path, fake_assets, capsys):
    parser = commands()[command]
    out_action = next(a for a in parser._actions if a.dest == out_dest)
    work = tmp_path / "work"
    work.mkdir()
    values, keep = _layout(work, out_action, in_dest, relation, fake_assets)
    before = sorted(p.name for p in keep.parent.iterdir())
    code = main(argv_for(command, parser, values, str(work / "outputs")))
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2, err
    assert len(err) == 1 and err[0].startswith("error:") and label(out_action) in err[0] and "its input" in err[0], err
    assert keep.read_bytes() == INPUT_BYTES
    assert sorted(p.name for p in keep.parent.iterdir()) == before  # nothing written beside it either
