"""Empty paths, the cache variables and warnings before the error line (issue 30).

- An empty value for any path option of any command (``train --out ""`` trained into the working
  directory) is one ``error:`` line; so is ``XRL_CACHE_DIR=""`` (the cache went into the working
  directory), for every command.
- ``XRL_NO_CACHE=1`` (and its spellings) writes nothing into the cache folder, through every entry point
  of the cache and the commands that use it.
- A command that fails says one ``error:`` line and nothing else: a Python warning raised on the way
  (here by an ``--env-module`` that warns, in every category) is not printed before it; a command that
  succeeds still shows its warnings.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from _cli_paths import ENV, argv_for, commands, label, path_options, run_cases

from xrl_core.cli.main import main


@pytest.mark.parametrize("command, dest", [pytest.param(n, a.dest, id=f"{n} {label(a)}") for n, _, a in path_options()])
@pytest.mark.parametrize("empty", ["", " "])
def test_an_empty_path_is_one_line(command, dest, empty, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    before = sorted(os.listdir(tmp_path))
    code = main(argv_for(command, commands()[command], {dest: empty}, str(tmp_path / "outputs")))
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "is empty" in err[0], err
    assert sorted(os.listdir(tmp_path)) == before  # nothing written into the working directory


@pytest.mark.parametrize("command", sorted(commands()))
@pytest.mark.parametrize("value", ["", "  "])
def test_an_empty_cache_dir_is_one_line_for_every_command(command, value, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("XRL_CACHE_DIR", value)
    (tmp_path / "outputs").mkdir()
    code = main(argv_for(command, commands()[command], {}, str(tmp_path / "outputs")))
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "XRL_CACHE_DIR is set but empty" in err[0], err
    assert sorted(os.listdir(tmp_path)) == ["outputs"] and not os.listdir(tmp_path / "outputs")


def test_an_unknown_no_cache_value_is_refused_and_turns_the_cache_off(monkeypatch, capsys):
    from xrl_core.foundations.cache import cache_enabled

    monkeypatch.setenv("XRL_NO_CACHE", "maybe")
    assert not cache_enabled()  # a typo must not write cache files
    assert main(["envs", ENV]) == 2 and "XRL_NO_CACHE='maybe'" in capsys.readouterr().err


def _entry_points(tmp_path: Path):
    """Everything that reads or writes the cache, each called once."""
    import numpy as np

    from xrl_core.foundations import cache

    def json_entry():
        assert cache.cached_json("probe", "k1", lambda: {"a": 1}) == {"a": 1}

    def file_entry():
        path = cache.cached_file("probe", "k2", ".npz", lambda tmp: np.savez(tmp, x=np.arange(3)))
        assert np.load(path)["x"].tolist() == [0, 1, 2]

    def render_png():
        assert main(["render", "--env", ENV, "--dataset-kind", "frozen", "--trajectory", "0", "--step", "1",
                     "--out", str(tmp_path / "f.png")]) == 0

    def inspect():
        assert main(["inspect", "--env", ENV, "--dataset-kind", "frozen", "--trajectory", "0", "--json"]) == 0

    def rank():
        assert main(["rank", "--env", ENV, "--dataset-kind", "frozen", "--top", "1", "--json"]) == 0

    return {"cached_json": json_entry, "cached_file": file_entry, "xrl render .png": render_png,
            "xrl inspect": inspect, "xrl rank": rank}


@pytest.mark.parametrize("value", ["1", "true", "yes", "on", "TRUE", " 1 "])
@pytest.mark.parametrize("entry", ["cached_json", "cached_file", "xrl render .png", "xrl inspect", "xrl rank"])
def test_no_cache_writes_nothing_into_the_cache(entry, value, tmp_path, monkeypatch, capsys):
    cache_root = tmp_path / "cache"
    monkeypatch.setenv("XRL_CACHE_DIR", str(cache_root))
    monkeypatch.setenv("XRL_NO_CACHE", value)
    _entry_points(tmp_path)[entry]()
    capsys.readouterr()
    written = [p for p in cache_root.rglob("*") if p.is_file()] if cache_root.exists() else []
    assert written == [], written


WARNINGS = ("UserWarning", "DeprecationWarning", "RuntimeWarning", "FutureWarning", "gymnasium")


def _warning_module(root: Path, kind: str, suffix: str = "") -> str:
    name = f"xrl_warns_{kind.lower()}{suffix and '_' + suffix}"
    body = ("from gymnasium import logger\nlogger.warn('a gymnasium warning')\n" if kind == "gymnasium" else
            f"import warnings\nwarnings.warn('a {kind}', {kind})\n")
    (root / f"{name}.py").write_text(body)
    return name


def _failing_values(name: str, parser) -> dict:
    """Values that make the command fail in its own work, after the --env-module is imported."""
    dests = {a.dest for a in parser._actions}
    if "env" in dests:
        return {"env": "NoSuchEnv-v0"}
    if "env_id" in dests:
        return {"env_id": "NoSuchEnv-v0"}
    if "ids" in dests:
        return {"ids": "NoSuchEnv-v0"}
    if name == "export-minari":
        return {"dataset": "absent.parquet"}
    return {}  # import-minari: its source is an id the local store does not hold


@pytest.fixture(scope="module")
def warned(tmp_path_factory):
    root = tmp_path_factory.mktemp("warnings")
    (root / "outputs").mkdir()
    cases = []
    for kind in WARNINGS:
        module = _warning_module(root, kind)
        # First: the module warns when it is first imported (the child runs every case in one process, so
        # each command gets its own copy of the module below).
        cases.append((f"success: {kind}", ["envs", ENV, "--env-module", module]))
        for name, parser in commands().items():
            argv = argv_for(name, parser, _failing_values(name, parser), str(root / "outputs"))
            copy = _warning_module(root, kind, suffix=name.replace("-", "_"))
            cases.append((f"{name}: {kind}", [*argv, "--env-module", copy]))
    os.environ["PYTHONPATH"] = os.pathsep.join([str(root), os.environ.get("PYTHONPATH", "")])
    try:
        return run_cases(cases, root, 60)
    finally:
        os.environ["PYTHONPATH"] = os.environ["PYTHONPATH"].split(os.pathsep, 1)[1]


@pytest.mark.parametrize("command", sorted(commands()))
@pytest.mark.parametrize("kind", WARNINGS)
def test_a_failing_command_prints_only_its_error_line(warned, command, kind):
    r = warned[f"{command}: {kind}"]
    lines = r["stderr"].strip().splitlines()
    assert r["code"] == 2 and len(lines) == 1 and lines[0].startswith("error:"), lines


@pytest.mark.parametrize("kind", WARNINGS)
def test_a_command_that_succeeds_still_shows_its_warnings(warned, kind):
    r = warned[f"success: {kind}"]
    assert r["code"] == 0 and ("a gymnasium warning" if kind == "gymnasium" else f"a {kind}") in r["stderr"]
