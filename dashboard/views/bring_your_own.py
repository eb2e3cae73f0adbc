"""Bring your own: any env the installed Gymnasium knows, an SB3 agent (a file or a zipped RL Zoo folder) to
collect a dataset with, or a dataset (Parquet, or a zipped Minari dataset) to explain."""

from __future__ import annotations

import hashlib
from contextlib import contextmanager
from pathlib import Path

import streamlit as st

from dashboard import loaders, messages, pages, selection, session
from xrl_core.data.dataset import save_dataset
from xrl_core.data.minari_io import find_minari_dataset, import_minari, read_minari_facts
from xrl_core.envs.catalog import pickable_env_ids
from xrl_core.explain import uploads
from xrl_core.foundations.errors import DatasetError
from xrl_core.foundations.io import atomic_write_bytes

sel = selection.selection()

st.title("Bring your own")
message = st.session_state.pop("byo_message", None)
if message:
    st.success(message)
st.warning(
    "**A stable-baselines3 .zip holds pickled Python objects, and unpickling them can run any code.** This page "
    "reads an agent without running anything from it: only spaces, arrays and weights are read, and a file that "
    "needs more is refused with the name of what it needs. Tick **I trust this file** only for an agent you made "
    "yourself or got from someone you trust: stable-baselines3's own loader then reads it, and that runs code from "
    "the file. Datasets are accepted as Parquet or as a zipped Minari dataset, and never unpickled.",
    icon=":material/warning:",
)


@st.cache_data(show_spinner="Listing the installed environments…")
def _env_ids() -> list[str]:
    return pickable_env_ids()


env_ids = _env_ids()
if st.session_state.get("byo_env") not in env_ids:
    st.session_state["byo_env"] = sel.env_id if sel.env_id in env_ids else env_ids[0]
env_id = st.selectbox(
    "Environment of your agent and data", env_ids, key="byo_env",
    help="Every environment the installed Gymnasium knows whose observations are a flat Box and whose actions are"
         " Discrete or Box; type to search. The bundled ones come first.")
bundled_env = selection.has_bundled(env_id)
with messages.user_errors():
    from xrl_core.envs.spec import get_env_spec

    spec = get_env_spec(env_id)
st.caption(f"{env_id}: {spec.description or spec.action_kind + ' actions'}"
           + ("" if bundled_env else " No bundled agent: upload yours below.")
           + " Files stay in a temporary folder of this browser session.")


def _save(name: str, data: bytes, suffix: str) -> str:
    """The upload in this session's folder, named by its content hash; errors name it as uploaded."""
    digest = hashlib.sha256(data).hexdigest()[:16]
    path = session.session_dir() / f"{digest}{suffix}"
    if not path.exists() or hashlib.sha256(path.read_bytes()).hexdigest()[:16] != digest:
        atomic_write_bytes(path, data)
    session.remember_upload(str(path), name)
    return str(path)


def _unpacked(name: str, zip_path: str, what: str) -> str:
    """The zip's folder, unpacked once per content into this session's folder (untrusted: see uploads.extract_zip)."""
    folder = Path(zip_path).with_suffix(".d")
    # Unpacked on an earlier run when the folder exists: the same content, the same folder.
    root = uploads.archive_root(folder) if folder.exists() else uploads.extract_zip(zip_path, folder,
                                                                                    what=f"{name!r} ({what})")
    session.remember_upload(str(root), name)
    return str(root)


def _read(upload, name: str, limit_mb: int) -> bytes:
    # Streamlit refuses a body over server.maxUploadSize before it reaches the app; this is the tighter
    # per-kind limit, checked on the size Streamlit reports before the bytes are read.
    uploads.check_upload_size(name, int(getattr(upload, "size", 0) or 0), limit_mb)
    data = upload.getvalue()
    uploads.check_upload_size(name, len(data), limit_mb)
    return data


def _agent_path(name: str, data: bytes) -> str:
    """An SB3 model zip as it is; any other zip is an RL Zoo run folder, unpacked for the core's loader."""
    path = _save(name, data, ".zip")
    if not uploads.is_sb3_model_zip(path):
        return _unpacked(name, path, "an RL Zoo folder")
    # Read in place, but no more acceptable as an agent for that: names that climb out, links, bombs.
    uploads.check_model_zip(path, what=repr(name))
    return path


def _dataset_path(name: str, data: bytes) -> str:
    """A Parquet dataset as it is; a zipped Minari dataset imported (and checked) into a Parquet beside it."""
    if not name.lower().endswith(".zip"):
        uploads.check_parquet_bytes(name, data)
        return _save(name, data, ".parquet")

    zip_path = _save(name, data, ".zip")
    out = Path(zip_path).with_suffix(".parquet")
    if not out.exists():
        with _named(name):
            _import_minari(name, zip_path, out)
    session.remember_upload(str(out), name)
    return str(out)


@contextmanager
def _named(name: str):
    """An error about a file inside the upload (``data/main_data.hdf5 is not ...``) says which upload it is in."""
    try:
        yield
    except DatasetError as exc:
        text = messages.public_message(str(exc))
        if name in text:
            raise
        raise DatasetError(f"{name}: {text}") from None


def _import_minari(name: str, zip_path: str, out) -> None:
    """The zipped Minari dataset unpacked, checked for this env and imported into the Parquet ``out``."""
    source = find_minari_dataset(_unpacked(name, zip_path, "a Minari dataset"))
    facts = read_minari_facts(source)
    if facts.env_id != env_id:
        raise DatasetError(f"{name} holds episodes of {facts.env_id}, not {env_id}; choose {facts.env_id} above"
                           " and upload it again")
    bar = st.progress(0.0, text="Reading the Minari dataset…")
    dataset = import_minari(source, progress=lambda done, total: bar.progress(done / max(total, 1),
                                                                             text=f"Episodes read: {done} / {total}"))
    save_dataset(dataset, out)
    bar.empty()


tab_agent, tab_dataset = st.tabs(["Upload an agent, collect a dataset", "Upload a dataset"])

with tab_agent:
    upload = st.file_uploader(f"SB3 agent for {env_id}, or a zipped RL Zoo folder (.zip, at most"
                              f" {session.AGENT_UPLOAD_LIMIT_MB} MB)", type=["zip"],
                              key="byo_agent", max_upload_size=session.AGENT_UPLOAD_LIMIT_MB,
                              help="The file written by model.save() (PPO, A2C, DQN, SAC or TD3), or an RL Baselines3 Zoo"
                                   " run folder (its model, vecnormalize.pkl and config.yml) zipped whole.")
    trust = st.checkbox("I trust this file", value=False, key="byo_trust",
                        help="Off: the agent is read without running anything from it, and a file that needs more is "
                             "refused. On: stable-baselines3's own loader reads it, which runs any code pickled in it.")
    agent = None
    if upload is not None:
        name = uploads.display_name(upload.name)
        with messages.user_errors(stop=False, hints=messages.BYO_HINTS), session.kept_if_accepted():
            data = _read(upload, name, session.AGENT_UPLOAD_LIMIT_MB)
            path = _agent_path(name, data)
            sha = loaders.file_sha256(path)  # what every page keys this agent (and its trust) by
            if trust:
                session.trust_agent(sha)
            agent = loaders.cached_agent(path, env_id, sha, bool(trust))
            st.session_state.setdefault("byo_agents", {})[env_id] = {"path": path, "name": name}
            st.success(f"Loaded {uploads.md_escape(name)}: a {agent.algorithm} agent for {env_id}"
                       + (" (trusted: read by stable-baselines3's own loader)." if trust else "."))
    if agent is not None:
        st.markdown("**Collect a dataset with it**")
        c1, c2, c3 = st.columns(3)
        episodes = int(c1.number_input("Episodes", min_value=1, max_value=500, value=20, step=1, key="byo_episodes"))
        seed = int(c2.number_input("First seed", min_value=0, value=0, step=1, key="byo_seed",
                                   help="Episode i is reset with seed + i."))
        stochastic = c3.checkbox("Stochastic policy", value=False, key="byo_stochastic")
        if st.button("Collect dataset", type="primary", key="byo_collect", icon=":material/play_arrow:"):
            from xrl_core.training.collect import collect
            from xrl_core.data.dataset import save_dataset

            bar = st.progress(0.0, text="Playing episodes…")

            def on_episode(done: int, total: int) -> None:
                bar.progress(done / total, text=f"Episodes played: {done} / {total}")

            with messages.user_errors():
                dataset = collect(agent, episodes, seed=seed, stochastic=stochastic, progress=on_episode)
                out = session.session_dir() / f"collected-{agent.sha256[:12]}-{episodes}-{seed}-{int(stochastic)}.parquet"
                save_dataset(dataset, out)
            session.set_own_data(env_id, str(path), str(out), f"{episodes} episodes collected with {name}")
            st.session_state["byo_message"] = (f"Collected {len(dataset)} episodes of {env_id} with"
                                               f" {uploads.md_escape(name)}; the sidebar now uses your own dataset.")
            st.session_state["switch_to_own"] = True
            st.session_state["switch_to_env"] = env_id
            st.rerun()

with tab_dataset:
    d_upload = st.file_uploader(f"Dataset for {env_id}: an xrl .parquet, or a Minari dataset folder zipped (.zip), at most"
                                f" {session.DATASET_UPLOAD_LIMIT_MB} MB", type=["parquet", "zip"], key="byo_dataset",
                                max_upload_size=session.DATASET_UPLOAD_LIMIT_MB,
                                help="An xrl dataset (one row per episode, written by xrl or collected on this page), or"
                                     " a Minari dataset's folder (the one holding data/) zipped whole. Minari episodes"
                                     " replay exactly where they carry their reset seed.")
    own_agent = st.session_state.get("byo_agents", {}).get(env_id)
    agent_choices = (["bundled"] if bundled_env else []) + (["uploaded"] if own_agent else [])
    which = None
    if agent_choices:
        which = st.radio("Explain it with", agent_choices, horizontal=True, key="byo_dataset_agent",
                         format_func={"bundled": f"the bundled {env_id} agent",
                                      "uploaded": f"your agent ({uploads.md_escape(own_agent['name']) if own_agent else ''})"
                                      }.get)
    else:
        st.info(f"There is no bundled agent for {env_id}: upload yours on the first tab, then the dataset here.")
    if d_upload is not None:
        d_name = uploads.display_name(d_upload.name)
        with messages.user_errors(stop=False, hints=messages.BYO_HINTS), session.kept_if_accepted():
            data = _read(d_upload, d_name, session.DATASET_UPLOAD_LIMIT_MB)
            path = _dataset_path(d_name, data)
            from xrl_core.data.dataset import read_metadata

            file_env = read_metadata(path).get("env_id")
            if file_env != env_id:
                raise DatasetError(f"{d_name} holds episodes of {file_env}, not {env_id};"
                                   f" choose {file_env} above and upload it again")
            dataset = loaders.cached_dataset(path, env_id, loaders.file_sha256(path))
            unreplayable = dataset.unreplayable_ids
            if unreplayable:
                one = len(unreplayable) == 1
                st.info(f"{len(unreplayable)} of its {len(dataset)} episodes {'carries' if one else 'carry'} no reset"
                        f" seed: {'it is' if one else 'they are'} ranked, but cannot be replayed, so counterfactuals and"
                        f" videos are refused for {'it' if one else 'them'}.")
            if which is not None:
                if which == "uploaded" and own_agent:
                    agent_path = own_agent["path"]
                else:
                    from xrl_core.data.assets import bundled

                    agent_path = str(bundled(env_id).agent)
                agent_sha = loaders.file_sha256(agent_path)
                if dataset.agent_sha256 and dataset.agent_sha256 != agent_sha:
                    st.info("This dataset was collected by another agent than the one explaining it; the scores use"
                            " the explaining agent's critic and policy.")
                if st.button(f"Use {uploads.md_escape(d_name)} ({len(dataset)} episodes)", type="primary",
                             key="byo_use_dataset"):
                    session.set_own_data(env_id, agent_path, path, f"{d_name} ({len(dataset)} episodes)")
                    st.session_state["byo_message"] = (f"Using {uploads.md_escape(d_name)} for {env_id}; the sidebar"
                                                       " now uses your own dataset.")
                    st.session_state["switch_to_own"] = True
                    st.session_state["switch_to_env"] = env_id
                    st.rerun()

own = session.own_data(env_id)
st.divider()
if own:
    st.markdown(f"**Your dataset for {env_id}:** {uploads.md_escape(own['label'])}.")
    if sel.source == "own" and sel.env_id == env_id:
        st.page_link(pages.PAGES["overview"], label="See its ranking on the Overview", icon=":material/home:")
else:
    st.caption(f"No dataset of your own for {env_id} yet.")
