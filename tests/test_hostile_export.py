"""``export-minari`` against a full disk, a kill -9 and a strict umask (issue 30).

A disk that fills up mid-export is simulated in process: Minari's writers raise OSError(ENOSPC) (and
its kin) at every stage of the export, after 0 or more episodes, on both storages. Each failure is one
OutputPathError line, leaves no temp folder or lock behind and no partial --out; the disk's free space
is checked before anything is written (HDF5 itself does not raise on a full disk: it prints errors from
its destructors, then may crash); temp folders of killed exports are removed by the next export, live
ones are not; a finished export has the permissions the umask gives an ordinary folder.
"""

from __future__ import annotations

import errno
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("minari")

from xrl_core.data import minari_io  # noqa: E402
from xrl_core.data.dataset import Dataset, save_dataset  # noqa: E402
from xrl_core.foundations.errors import OutputPathError  # noqa: E402
from xrl_core.data.minari_io import export_minari, export_size_bound, import_minari  # noqa: E402
from xrl_core.data.trajectory import Trajectory  # noqa: E402


@pytest.fixture(autouse=True)
def _local_minari_store(tmp_path, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari_store"))


def _dataset(n: int = 4) -> Dataset:
    rng = np.random.default_rng(0)
    return Dataset("Acrobot-v1", [Trajectory(
        episode_id=i, seed=i, observations=rng.uniform(-1, 1, (6, 6)).astype(np.float32),
        actions=rng.integers(0, 3, 5), rewards=np.full(5, -1.0), terminated=False, truncated=True) for i in range(n)])


def _leftovers(parent: Path, keep=()) -> list[str]:
    return sorted(p.name for p in parent.iterdir() if p.name not in keep)


# -- a disk that fills up at each stage of the export ---------------------------------------------------
def _storage_class(fmt: str):
    from minari.dataset._storages.arrow_storage import ArrowStorage
    from minari.dataset._storages.hdf5_storage import HDF5Storage

    return {"hdf5": HDF5Storage, "arrow": ArrowStorage}[fmt]


def _fail_at(monkeypatch, fmt: str, stage: str, err: int) -> None:
    """Make the export's writer raise OSError(err) at ``stage``, having written what comes before it."""
    from minari.dataset.minari_storage import MinariStorage

    def fail(*_):
        raise OSError(err, os.strerror(err))

    cls = _storage_class(fmt)
    if stage == "metadata":
        monkeypatch.setattr(MinariStorage, "update_metadata", lambda self, meta: fail())
    elif stage.startswith("episodes-after-"):
        k = int(stage.rsplit("-", 1)[1])
        original = cls.update_episodes

        def partial(self, episodes):
            episodes = iter(episodes)
            original(self, [next(episodes) for _ in range(k)])  # some episodes reach the disk, then it is full
            fail()

        monkeypatch.setattr(cls, "update_episodes", partial)
    elif stage == "episode-metadata":
        monkeypatch.setattr(cls, "update_episode_metadata", lambda self, *a, **k: fail())
    elif stage == "rename":
        monkeypatch.setattr(minari_io.os, "replace", lambda *a: fail())
    else:
        raise AssertionError(stage)


STAGES = ["metadata", "episodes-after-0", "episodes-after-1", "episodes-after-3", "episode-metadata", "rename"]
ERRNOS = {"ENOSPC": errno.ENOSPC, "EDQUOT": errno.EDQUOT, "EIO": errno.EIO}


@pytest.mark.parametrize("err", sorted(ERRNOS))
@pytest.mark.parametrize("stage", STAGES)
@pytest.mark.parametrize("fmt", ["hdf5", "arrow"])
def test_a_write_failure_at_any_stage_is_one_line_and_leaves_nothing(tmp_path, monkeypatch, fmt, stage, err):
    parent = tmp_path / "exports"
    parent.mkdir()
    _fail_at(monkeypatch, fmt, stage, ERRNOS[err])
    with pytest.raises(OutputPathError) as exc:
        export_minari(_dataset(), parent / "m", data_format=fmt)
    message = str(exc.value)
    assert "\n" not in message and "--out" in message and "nothing was kept" in message
    if err in ("ENOSPC", "EDQUOT"):
        assert "disk filled up" in message and "free some space" in message
    assert _leftovers(parent) == []  # no temp folder, no lock file, no partial export
    monkeypatch.undo()
    export_minari(_dataset(), parent / "m", data_format=fmt)  # the next try writes it whole
    assert _leftovers(parent) == ["m"]
    assert len(import_minari(parent / "m")) == 4


@pytest.mark.parametrize("fmt", ["hdf5", "arrow"])
def test_the_cli_says_one_line_when_the_disk_fills_up(tmp_path, monkeypatch, capsys, fmt):
    from xrl_core.cli.main import main

    src = save_dataset(_dataset(), tmp_path / "d.parquet")
    _fail_at(monkeypatch, fmt, "episodes-after-1", errno.ENOSPC)
    assert main(["export-minari", str(src), "--out", str(tmp_path / "m"), "--format", fmt]) == 2
    err = capsys.readouterr().err
    errors = [line for line in err.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and "disk filled up" in errors[0] and "Traceback" not in err, err
    assert _leftovers(tmp_path) == ["d.parquet"]


@pytest.mark.parametrize("short", [1, 1000, 10**9])
def test_a_disk_without_room_is_refused_before_anything_is_written(tmp_path, monkeypatch, capsys, short):
    import shutil
    from collections import namedtuple

    ds = _dataset()
    needed = export_size_bound(ds)
    usage = namedtuple("usage", "total used free")
    monkeypatch.setattr(shutil, "disk_usage", lambda p: usage(10**12, 0, max(needed - short, 0)))
    with pytest.raises(OutputPathError, match="MB free and the export needs up to"):
        export_minari(ds, tmp_path / "m")
    assert _leftovers(tmp_path) == []
    src = save_dataset(ds, tmp_path / "d.parquet")
    from xrl_core.cli.main import main

    assert main(["export-minari", str(src), "--out", str(tmp_path / "m")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and "MB free" in err[0], err  # before the progress bar
    monkeypatch.setattr(shutil, "disk_usage", lambda p: usage(10**12, 0, needed))
    export_minari(ds, tmp_path / "m")  # exactly enough: written


@pytest.mark.parametrize("fmt", ["hdf5", "arrow"])
def test_the_size_bound_holds_what_an_export_writes(tmp_path, fmt):
    for n in (1, 4, 30):
        ds = _dataset(n)
        out = export_minari(ds, tmp_path / f"m{n}", data_format=fmt)
        written = sum(f.stat().st_size for f in out.rglob("*") if f.is_file())
        assert written <= export_size_bound(ds)


# -- temp folders of killed exports ---------------------------------------------------------------------
def _dead_pid() -> int:
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def _leftover(parent: Path, kind: str, held: list) -> tuple[str, bool]:
    """A leftover of ``kind`` in ``parent``: (its name, whether the next export must remove it)."""
    import fcntl

    dead, live = _dead_pid(), os.getpid()
    name, removed = {
        "killed-with-lock": (f".m.{live}.aaaa0001.tmp", True),  # a free lock: its writer is gone, whatever the pid
        "running-with-lock": (f".m.{dead}.aaaa0002.tmp", False),  # a held lock: running, whatever the pid says
        "killed-other-name-with-lock": (f".other.{live}.aaaa0003.tmp", True),
        "legacy-dead-pid": (f".m.{dead}.k3j_9xq2.tmp", True),  # before lock files: judged by the pid
        "legacy-live-pid": (f".m.{live}.k3j_9xq3.tmp", False),
        "legacy-other-name": (f".other.{dead}.k3j_9xq4.tmp", False),  # not this export's: left to its own
        "not-ours": (f".m.{dead}.tmp", False),
        "a-file": (f".m.{dead}.aaaa0004.tmp", False),
        "a-symlink": (f".m.{dead}.aaaa0005.tmp", False),
    }[kind]
    path = parent / name
    if kind == "a-file":
        path.write_text("x")
    elif kind == "a-symlink":
        (parent / "target").mkdir()
        path.symlink_to(parent / "target")
    else:
        (path / "data").mkdir(parents=True)
        (path / "data" / "main_data.hdf5").write_bytes(b"partial")
    if "with-lock" in kind:
        lock = parent / f"{name.removesuffix('.tmp')}.xrl-export-lock"
        lock.touch()
        if kind.startswith("running"):
            f = open(lock, "rb")  # noqa: SIM115 - held for the test, as a running export holds it
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
            held.append(f)
    return name, removed


LEFTOVERS = ["killed-with-lock", "running-with-lock", "killed-other-name-with-lock", "legacy-dead-pid",
             "legacy-live-pid", "legacy-other-name", "not-ours", "a-file", "a-symlink"]


@pytest.mark.parametrize("kind", LEFTOVERS)
def test_the_next_export_removes_only_the_temp_folders_of_killed_exports(tmp_path, kind):
    parent = tmp_path / "exports"
    parent.mkdir()
    held: list = []
    try:
        name, removed = _leftover(parent, kind, held)
        export_minari(_dataset(), parent / "m")
        assert (parent / name).exists() is not removed or (parent / name).is_symlink()
        locks = [p.name for p in parent.glob("*.xrl-export-lock")]
        assert locks == ([f"{name.removesuffix('.tmp')}.xrl-export-lock"] if kind == "running-with-lock" else [])
        if kind == "a-symlink":
            assert (parent / "target").is_dir()  # never followed
    finally:
        for f in held:
            f.close()


@pytest.mark.slow
def test_a_real_kill_9_mid_export_is_cleaned_by_the_next_export(tmp_path):
    parent = tmp_path / "exports"
    parent.mkdir()
    src = save_dataset(_dataset(), tmp_path / "d.parquet")
    code = (
        "import time, sys\n"
        "from minari.dataset._storages.hdf5_storage import HDF5Storage\n"
        "orig = HDF5Storage.update_episodes\n"
        "def slow(self, eps):\n"
        "    orig(self, list(eps)[:1]); print('writing', flush=True); time.sleep(60)\n"
        "HDF5Storage.update_episodes = slow\n"
        "from xrl_core.cli.main import main\n"
        f"sys.exit(main(['export-minari', {str(src)!r}, '--out', {str(parent / 'm')!r}]))\n"
    )
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
                            env={**os.environ, "MINARI_DATASETS_PATH": str(tmp_path / "store")})
    try:
        assert proc.stdout.readline().strip() == "writing"
        left = [p.name for p in parent.iterdir()]
        assert any(n.endswith(".tmp") for n in left) and any(n.endswith(".xrl-export-lock") for n in left)
        export_minari(_dataset(), parent / "other")  # a running export's temp folder is left alone
        assert any(p.name.endswith(".tmp") for p in parent.iterdir())
    finally:
        proc.kill()
        proc.wait()
    time.sleep(0.1)
    export_minari(_dataset(), parent / "m")
    assert _leftovers(parent) == ["m", "other"]


# -- permissions --------------------------------------------------------------------------------------
@pytest.mark.parametrize("umask", [0o022, 0o077, 0o002, 0o027])
@pytest.mark.parametrize("fmt", ["hdf5", "arrow"])
def test_a_finished_export_has_the_permissions_the_umask_gives(tmp_path, fmt, umask):
    old = os.umask(umask)
    try:
        out = export_minari(_dataset(), tmp_path / "m", data_format=fmt)
    finally:
        os.umask(old)
    for path in [out, *out.rglob("*")]:
        mode = path.stat().st_mode & 0o777
        expected = (0o777 if path.is_dir() else 0o666) & ~umask
        assert mode == expected, (path, oct(mode), oct(expected))
