"""The commands the docs show run as written: every episode and step they name on the bundled data exists."""

from __future__ import annotations

import shlex
from pathlib import Path

import pytest

from xrl_core.data.assets import bundled
from xrl_core.cli.main import build_parser
from xrl_core.data.dataset import load_dataset
from xrl_core.envs.spec import ENVS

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


# -- README.md's section "What the runs give": its figures are what their commands give today ----------
def _readme_figures():
    import importlib.util
    import sys

    name = "xrl_docs_readme_figures"
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(name, ROOT / "docs" / "readme_figures.py")
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module
        spec.loader.exec_module(module)
    return sys.modules[name]


def test_readme_figures_read_from_files_are_current(capsys):
    # The figures the README reads from files (manifests, docs/RESULTS.md's seed tables, assets/fidelity/,
    # the timing docs): a regenerated fidelity result or a changed doc without a rerun of the script fails here.
    code = _readme_figures().main(["--check", "--only", "stored"])
    assert code == 0, capsys.readouterr().err


@pytest.mark.slow
def test_readme_figures_are_current():
    # Every figure of the block, from the commands themselves (evaluate.py, xrl reproduce, xrl explain
    # twice: minutes on 2 cores without a cache). The README once said 287 of 393 branches worse where
    # `xrl explain` gave 286, and 231.7 beside a manifest's 237.2 without saying which evaluation it was.
    import subprocess
    import sys

    done = subprocess.run([sys.executable, str(ROOT / "docs" / "readme_figures.py"), "--check"], cwd=ROOT,
                          capture_output=True, text=True)
    assert done.returncode == 0, done.stderr[-3000:]


def test_readme_figures_check_names_the_first_figure_that_differs():
    rf = _readme_figures()
    data = {name: rf.SOURCES[name]() for name in rf.STORED}
    units = rf.build_units(data)
    page = "# xrl\n\n## What the runs give\n\nOld numbers.\n\n## Layout\n\nkept\n"
    text = rf.with_block(page, rf.render(units))
    assert "Old numbers" not in text and text.endswith("## Layout\n\nkept\n") and rf.START in text
    assert rf.with_block(text, rf.render(units)) == text  # rewriting changes nothing
    assert rf.differences(rf.read_block(text), units, whole=True) is None
    steps = format(data["manifests"]["Acrobot-v1"]["timesteps_done"], ",")
    stale = text.replace(f"{steps} steps", "317,000 steps")
    problem = rf.differences(rf.read_block(stale), units, whole=True)
    assert "'317,000'" in problem and "Acrobot-v1 training steps" in problem and repr(steps) in problem
    # rewrapped lines are the same text
    assert rf.differences(rf.read_block(text.replace(" (SB3 PPO", "\n  (SB3 PPO")), units, whole=True) is None
    # words changed next to a figure, around the figures, or added outside any: named too
    assert "Acrobot-v1 training steps" in rf.differences(
        rf.read_block(text.replace(f"{steps} steps", f"{steps} env steps")), units, whole=True)
    assert "sentence on the bundled agents' training (assets/<env>/manifest.json) reads otherwise at its start" in (
        rf.differences(rf.read_block(text.replace("Trained with PPO", "Trained by PPO")), units, whole=True))
    assert "reads otherwise just after its figure 'Acrobot-v1 training steps'" in rf.differences(
        rf.read_block(text.replace(f"{steps} steps; LunarLander-v3", f"{steps} steps; and LunarLander-v3")), units,
        whole=True)
    added = text.replace(rf.END, "One more claim.\n" + rf.END)
    assert "words outside the figures" in rf.differences(rf.read_block(added), units, whole=True)
    assert rf.differences(None, units, whole=True).startswith("README.md has no figure block")
