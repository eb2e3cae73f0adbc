"""`xrl train --overwrite` killed mid-run kept nothing of the old run (issue 30: it deleted the old run's files
before training). The new run is written beside the old one and swapped in at the end.

Generated over where the run stops (in the first rollout, after the periodic files of the new run
are written, just before the swap) x how (an exception in this process, SIGKILL of a training
process): the old run must be intact, byte for byte, with the user's other files; after a kill the
next run cleans the leftover and replaces the old run whole, keeping the other files.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from xrl_core.foundations import staged_dir
from xrl_core.training import presets as training

OLD = {name: f"the old run's {name}\n".encode() for name in training.RUN_FILES}
TINY = {"hyperparams": {"n_steps": 32, "n_epochs": 1, "batch_size": 32}, "frozen_episodes": 1, "eval_episodes": 1}
STOPS = ("first rollout", "after the periodic files", "before the swap")


def _old_run(folder: Path) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    for name, data in OLD.items():
        (folder / name).write_bytes(data)
    (folder / "train.log").write_text("the log of the run being made\n")  # assets/build.py writes this one


def _intact(folder: Path) -> None:
    assert {name: (folder / name).read_bytes() for name in OLD} == OLD
    assert (folder / "train.log").read_text() == "the log of the run being made\n"


class Stop(Exception):
    pass


def _stopper(stop: str, kill):
    """(progress callback, swap replacement) that stop the run at ``stop`` by calling ``kill``."""
    calls = []

    def progress(done, total):
        calls.append(done)
        if stop == "first rollout" or (stop == "after the periodic files" and done >= 64):
            kill()

    def swap(*_):
        kill()

    return progress, (swap if stop == "before the swap" else None)


@pytest.mark.parametrize("stop", STOPS)
def test_an_exception_mid_run_leaves_the_old_run(stop, tmp_path, monkeypatch):
    out = tmp_path / "run"
    _old_run(out)

    def kill():
        raise Stop(stop)

    progress, swap = _stopper(stop, kill)
    if swap:
        monkeypatch.setattr(staged_dir, "_exchange", swap)
    with pytest.raises(Stop):
        training.train("CartPole-v1", 96, 0, out, overwrite=True, progress=progress, checkpoint_every=64, **TINY)
    _intact(out)
    assert sorted(os.listdir(tmp_path)) == ["run"]  # no half-written run left beside it


_KILLED = textwrap.dedent("""
    import os, signal, sys
    from xrl_core.foundations import staged_dir
    from xrl_core.training import presets as training
    stop, out = sys.argv[1], sys.argv[2]
    kill = lambda *_: os.kill(os.getpid(), signal.SIGKILL)
    def progress(done, total):
        if stop == "first rollout" or (stop == "after the periodic files" and done >= 64):
            kill()
    if stop == "before the swap":
        staged_dir._exchange = kill
    training.train("CartPole-v1", 96, 0, out, overwrite=True, progress=progress, checkpoint_every=64,
                   hyperparams={"n_steps": 32, "n_epochs": 1, "batch_size": 32}, frozen_episodes=1, eval_episodes=1)
""")


@pytest.mark.slow
@pytest.mark.parametrize("stop", STOPS)
def test_sigkill_mid_run_leaves_the_old_run_and_the_next_run_replaces_it(stop, tmp_path):
    out = tmp_path / "run"
    _old_run(out)
    proc = subprocess.run([sys.executable, "-c", _KILLED, stop, str(out)], capture_output=True, text=True,
                          timeout=300, cwd=Path(__file__).resolve().parent.parent)
    assert proc.returncode == -signal.SIGKILL, proc.stderr[-2000:]
    _intact(out)
    leftovers = [p for p in tmp_path.iterdir() if p.name != "run"]
    assert len(leftovers) == 1 and leftovers[0].name.endswith(".xrl-new")  # the killed run's new folder
    result = training.train("CartPole-v1", 64, 0, out, overwrite=True, checkpoint_every=0, **TINY)
    assert sorted(os.listdir(tmp_path)) == ["run"]  # the leftover is gone
    assert result.agent_path == out / "agent.zip" and result.agent_path.read_bytes() != OLD["agent.zip"]
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["timesteps_done"] == 64 and (out / "train.log").read_text() == "the log of the run being made\n"


def test_a_completed_overwrite_replaces_the_run_keeps_other_files_and_the_folder_mode(tmp_path):
    out = tmp_path / "run"
    _old_run(out)
    os.chmod(out, 0o755)
    result = training.train("CartPole-v1", 64, 0, out, overwrite=True, checkpoint_every=0,
                            **{**TINY, "frozen_episodes": 0})
    assert sorted(os.listdir(tmp_path)) == ["run"] and (out / "train.log").exists()
    assert not (out / "frozen.parquet").exists()  # the old run's, not asked for this time
    assert result.out_dir == out and result.training_dataset == out / "training.parquet"
    assert (out / "agent.zip").read_bytes() != OLD["agent.zip"] and os.stat(out).st_mode & 0o777 == 0o755


def test_a_kill_between_the_two_renames_is_undone_by_the_next_run(tmp_path):
    # Where renameat2 is missing the swap is two renames: killed between them, the old run is under its
    # hidden name and --out is missing; the next run puts it back before anything else.
    out = tmp_path / "run"
    _old_run(tmp_path / f".run.{2**22 + 12345}.abcdefgh.xrl-old")  # a pid no process has
    assert staged_dir.remove_orphans(out) and not any(p.name.startswith(".") for p in tmp_path.iterdir())
    _intact(out)
