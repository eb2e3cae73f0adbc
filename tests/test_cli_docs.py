"""The commands the docs show run as written: every episode and step they name on the bundled data exists."""

from __future__ import annotations

import shlex
from pathlib import Path

import pytest

from xrl_core.assets import bundled
from xrl_core.cli.main import build_parser
from xrl_core.dataset import load_dataset
from xrl_core.envs import ENVS

ROOT = Path(__file__).resolve().parent.parent
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]


def _doc_commands():
    """(file, line, argv) of every `xrl ...` command in a code block of the docs (not the synopses, whose
    [OPTIONS] and PLACEHOLDERS are not meant to run; a shell redirection is cut off)."""
    out = []
    for path in DOCS:
        in_code = False
        for n, line in enumerate(path.read_text().splitlines(), 1):
            if line.startswith("```"):
                in_code = not in_code
            elif in_code and line.startswith("xrl ") and "[" not in line:
                argv = shlex.split(line.split(" #")[0].split(" > ")[0])[1:]
                out.append(pytest.param(argv, id=f"{path.name}:{n}"))
    return out


def _option(argv, name, default=None):
    return argv[argv.index(name) + 1] if name in argv else default


@pytest.mark.parametrize("argv", _doc_commands())
def test_doc_commands_parse_and_name_episodes_that_exist(argv):
    # README's `xrl render --env LunarLander-v3 --trajectory 1930 --step 252` failed once the bundled
    # data was rebuilt: episode 1930 was no longer in it.
    build_parser().parse_args(argv)
    env, episode = _option(argv, "--env"), _option(argv, "--trajectory")
    if episode is None or env not in ENVS or "--dataset" in argv:
        return
    ds = load_dataset(bundled(env).dataset(_option(argv, "--dataset-kind", "training")))
    ids = {t.episode_id for t in ds.trajectories}
    assert int(episode) in ids, f"episode {episode} is not in the bundled {env} dataset"
    step = _option(argv, "--step")
    if step is not None:
        assert int(step) < ds.by_id(int(episode)).length


def test_the_docs_have_commands_to_check():
    assert len(_doc_commands()) >= 10
