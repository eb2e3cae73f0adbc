"""What one browser session owns: its uploaded and collected files, the agents it trusts, its own data."""

from __future__ import annotations

import tempfile
from contextlib import contextmanager
from pathlib import Path

import streamlit as st

from xrl_core.explain.uploads import STALE_UPLOAD_DIR_S, UPLOAD_DIR_PREFIX  # noqa: F401 - re-exported
import atexit
import shutil

from streamlit import runtime
from streamlit.runtime.scriptrunner import get_script_run_ctx

from xrl_core.explain.uploads import make_session_dir, remove_own_session_dirs, sweep_session_dirs

AGENT_UPLOAD_LIMIT_MB = 50


DATASET_UPLOAD_LIMIT_MB = 150


def remember_upload(path: str, name: str) -> None:
    names = dict(st.session_state.get("_upload_names", {}))
    names[str(path)] = name
    st.session_state["_upload_names"] = names


@contextmanager
def kept_if_accepted():
    """What an upload adds to this session's folder (the file, its unpacked folder, an imported Parquet)
    stays only if the block finishes: a refused upload leaves nothing behind (issue 30). Streamlit's
    rerun and stop are not errors (BaseException), so an accepted upload's files stay through them."""
    d = session_dir()
    before = set(d.iterdir())
    try:
        yield
    except Exception:
        for p in set(d.iterdir()) - before:
            if p.is_dir() and not p.is_symlink():
                shutil.rmtree(p, ignore_errors=True)
            else:
                p.unlink(missing_ok=True)
        raise  # the upload's names stay remembered: the error shown next names the file by them


def trust_agent(sha256: str) -> None:
    """The user ticked "I trust this file" for the agent of this content: SB3's own loader may read it."""
    st.session_state["_trusted_agents"] = set(st.session_state.get("_trusted_agents", set())) | {sha256}


def agent_trusted(sha256: str) -> bool:
    return sha256 in st.session_state.get("_trusted_agents", set())


def own_data(env_id: str) -> dict | None:
    return st.session_state.get("own_data", {}).get(env_id)


def set_own_data(env_id: str, agent_path: str, dataset_path: str, label: str) -> None:
    own = dict(st.session_state.get("own_data", {}))
    own[env_id] = {"agent_path": agent_path, "dataset_path": dataset_path, "label": label}
    st.session_state["own_data"] = own


def _session_id() -> str | None:
    ctx = get_script_run_ctx(suppress_warning=True)
    return getattr(ctx, "session_id", None)


def remove_ended_session_dirs(root: str | None = None) -> list[str]:
    """Remove the upload folders nobody needs (xrl_core.explain.uploads.sweep_session_dirs): this server's of
    sessions that have ended, and those whose server is gone. Another dashboard's live folders stay.

    Streamlit has no hook for the end of a session, so every new session folder sweeps the others.
    The folders of this process go when it exits.
    """
    active = runtime.get_instance().is_active_session if runtime.exists() else None
    return sweep_session_dirs(root or tempfile.gettempdir(), active, _session_id())


def session_dir() -> Path:
    """A private temp folder per browser session for uploads and collected datasets.

    Removed by :func:`remove_ended_session_dirs` once the session has ended, and at exit.
    """
    d = st.session_state.get("_session_dir")
    if d is None or not Path(d).is_dir():
        remove_ended_session_dirs()
        if not _EXIT_HOOK:
            atexit.register(remove_own_session_dirs)
            _EXIT_HOOK.append(True)
        d = str(make_session_dir(session_id=_session_id()))
        st.session_state["_session_dir"] = d
    return Path(d)


_EXIT_HOOK: list[bool] = []
