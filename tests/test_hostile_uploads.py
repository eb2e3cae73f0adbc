"""Two dashboards of one user share the temp dir (issue 30: an upload in one deleted the other's live upload
folders, since Streamlit's runtime, asked about the other server's sessions, says they are not active).

The "other servers" are real processes that make their session folders and keep running; this test
process is the server that sweeps, as the dashboard does when a session starts. Generated over how
many other servers there are, what this server's runtime says of their session ids (unknown, the
same id as one of ours, empty), and how old their folders are; then the others are killed (SIGKILL)
or exit, and their folders, no longer locked by anyone, go.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from xrl_core.explain import uploads

_SERVER = textwrap.dedent("""
    import sys
    from xrl_core.explain.uploads import make_session_dir
    d = make_session_dir(sys.argv[1], sys.argv[2])
    (d / "agent.zip").write_bytes(b"another dashboard's live upload")
    print(d, flush=True)
    sys.stdin.read()  # runs until the test closes its stdin or kills it
""")


def _start_server(root: Path, session_id: str):
    proc = subprocess.Popen([sys.executable, "-c", _SERVER, str(root), session_id], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, text=True, cwd=Path(__file__).resolve().parent.parent)
    return proc, Path(proc.stdout.readline().strip())


def _age(folder: Path, seconds: float) -> None:
    t = time.time() - seconds
    os.utime(folder, (t, t))


@pytest.mark.parametrize("others", [1, 2])
@pytest.mark.parametrize("their_session", ["unknown-to-us", "ours-live", ""])
@pytest.mark.parametrize("age_s", [0, 2 * uploads.ORPHAN_GRACE_S, 2 * 86400])
@pytest.mark.parametrize("end", ["SIGKILL", "exit"])
def test_a_sweep_removes_only_what_nobody_uses(tmp_path, others, their_session, age_s, end):
    servers = [_start_server(tmp_path, their_session) for _ in range(others)]
    try:
        ours_live = uploads.make_session_dir(tmp_path, "ours-live")
        ours_ended = uploads.make_session_dir(tmp_path, "ours-ended")
        for _, folder in servers:
            _age(folder, age_s)
        _age(ours_ended, age_s)
        # This server's runtime knows only its own sessions: it says every other id is not active.
        removed = uploads.sweep_session_dirs(tmp_path, lambda sid: sid == "ours-live", "ours-live")
        assert removed == [str(ours_ended)]
        assert ours_live.is_dir() and not ours_ended.exists()
        for _, folder in servers:
            assert (folder / "agent.zip").read_bytes() == b"another dashboard's live upload"
    finally:
        for proc, _ in servers:
            if end == "SIGKILL":
                proc.send_signal(signal.SIGKILL)
            else:
                proc.stdin.close()  # exits without removing its folders (as a crash after the upload would)
            proc.wait(timeout=30)
    # Their servers are gone: nobody holds the folders' locks, and once past the grace they go.
    for _, folder in servers:
        _age(folder, 2 * uploads.ORPHAN_GRACE_S)
    removed = uploads.sweep_session_dirs(tmp_path, lambda sid: sid == "ours-live", "ours-live")
    assert sorted(removed) == sorted(str(f) for _, f in servers) and ours_live.is_dir()
    uploads.remove_own_session_dirs()
    assert not ours_live.exists()


def test_the_dashboard_sweep_keeps_another_servers_live_folders(tmp_path):
    # Through the dashboard's own entry point, with no runtime to ask (folders then go by age only before).
    pytest.importorskip("streamlit")
    from dashboard.session import remove_ended_session_dirs

    proc, folder = _start_server(tmp_path, "their-session")
    try:
        _age(folder, 2 * 86400)
        assert remove_ended_session_dirs(str(tmp_path)) == []
        assert (folder / "agent.zip").exists()
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    assert remove_ended_session_dirs(str(tmp_path)) == [str(folder)]


def test_a_folder_being_made_is_left_alone(tmp_path):
    # Between mkdtemp and the lock: no lock file yet, or one nobody holds yet, on a fresh folder.
    fresh = tmp_path / f"{uploads.UPLOAD_DIR_PREFIX}fresh"
    fresh.mkdir()
    unlocked = tmp_path / f"{uploads.UPLOAD_DIR_PREFIX}unlocked"
    unlocked.mkdir()
    (unlocked / ".lock").write_bytes(b"")
    assert uploads.sweep_session_dirs(tmp_path) == []
    assert fresh.is_dir() and unlocked.is_dir()
