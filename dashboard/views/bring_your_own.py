"""Bring your own: upload an SB3 agent and collect a dataset with it, or upload a Parquet dataset."""

from __future__ import annotations

import hashlib

import streamlit as st

from dashboard import state
from xrl_core import explain
from xrl_core.errors import DatasetError

sel = state.selection()
env_id = sel.env_id

st.title("Bring your own")
message = st.session_state.pop("byo_message", None)
if message:
    st.success(message)
st.warning(
    "**Loading an agent runs code from the file.** A stable-baselines3 .zip holds pickled Python objects, and "
    "unpickling them can execute anything. Upload only agents you made yourself or got from someone you trust. "
    "Datasets are different: they are accepted as Parquet only and never unpickled.",
    icon=":material/warning:",
)
st.markdown(f"Everything here is for **{env_id}**; change the environment in the sidebar. Files stay in a "
            "temporary folder of this browser session.")


def _save(name: str, data: bytes, suffix: str) -> str:
    digest = hashlib.sha256(data).hexdigest()[:16]
    path = state.session_dir() / f"{digest}{suffix}"
    if not path.exists():
        path.write_bytes(data)
    return str(path)


tab_agent, tab_dataset = st.tabs(["Upload an agent, collect a dataset", "Upload a dataset"])

with tab_agent:
    upload = st.file_uploader(f"SB3 agent for {env_id} (.zip, at most {state.AGENT_UPLOAD_LIMIT_MB} MB)", type=["zip"],
                              key="byo_agent", max_upload_size=state.AGENT_UPLOAD_LIMIT_MB,
                              help="The file written by model.save() of PPO, A2C or DQN.")
    agent = None
    if upload is not None:
        with state.user_errors(stop=False):
            data = upload.getvalue()
            explain.check_upload_size(upload.name, len(data), state.AGENT_UPLOAD_LIMIT_MB)
            path = _save(upload.name, data, ".zip")
            agent = state.cached_agent(path, env_id, hashlib.sha256(data).hexdigest())
            st.session_state.setdefault("byo_agents", {})[env_id] = {"path": path, "name": upload.name}
            st.success(f"Loaded {upload.name}: a {agent.algorithm} agent for {env_id}.")
    if agent is not None:
        st.markdown("**Collect a dataset with it**")
        c1, c2, c3 = st.columns(3)
        episodes = int(c1.number_input("Episodes", min_value=1, max_value=500, value=20, step=1, key="byo_episodes"))
        seed = int(c2.number_input("First seed", min_value=0, value=0, step=1, key="byo_seed",
                                   help="Episode i is reset with seed + i."))
        stochastic = c3.checkbox("Stochastic policy", value=False, key="byo_stochastic")
        if st.button("Collect dataset", type="primary", key="byo_collect", icon=":material/play_arrow:"):
            from xrl_core.collect import collect
            from xrl_core.dataset import save_dataset

            bar = st.progress(0.0, text="Playing episodes…")

            def on_episode(done: int, total: int) -> None:
                bar.progress(done / total, text=f"Episodes played: {done} / {total}")

            with state.user_errors():
                dataset = collect(agent, episodes, seed=seed, stochastic=stochastic, progress=on_episode)
                out = state.session_dir() / f"collected-{agent.sha256[:12]}-{episodes}-{seed}-{int(stochastic)}.parquet"
                save_dataset(dataset, out)
            state.set_own_data(env_id, str(agent.path), str(out), f"{episodes} episodes collected with {upload.name}")
            st.session_state["byo_message"] = (f"Collected {len(dataset)} episodes with {upload.name}; the sidebar now "
                                               "uses your own dataset.")
            st.session_state["switch_to_own"] = True
            st.rerun()

with tab_dataset:
    d_upload = st.file_uploader(f"Dataset for {env_id} (.parquet, at most {state.DATASET_UPLOAD_LIMIT_MB} MB)",
                                type=["parquet"], key="byo_dataset", max_upload_size=state.DATASET_UPLOAD_LIMIT_MB,
                                help="An xrl dataset: one row per episode, written by `xrl collect` or by this page.")
    own_agent = st.session_state.get("byo_agents", {}).get(env_id)
    agent_choices = ["bundled"] + (["uploaded"] if own_agent else [])
    which = st.radio("Explain it with", agent_choices, horizontal=True, key="byo_dataset_agent",
                     format_func={"bundled": f"the bundled {env_id} agent",
                                  "uploaded": f"your agent ({own_agent['name'] if own_agent else ''})"}.get)
    if d_upload is not None:
        with state.user_errors(stop=False):
            data = d_upload.getvalue()
            explain.check_upload_size(d_upload.name, len(data), state.DATASET_UPLOAD_LIMIT_MB)
            explain.check_parquet_bytes(d_upload.name, data)
            path = _save(d_upload.name, data, ".parquet")
            from xrl_core.dataset import read_metadata

            file_env = read_metadata(path).get("env_id")
            if file_env != env_id:
                raise DatasetError(f"{d_upload.name} holds episodes of {file_env}, not {env_id};"
                                   f" choose {file_env} in the sidebar and upload it again")
            dataset = state.cached_dataset(path, env_id, *state._stat(path))
            if which == "uploaded" and own_agent:
                agent_path = own_agent["path"]
            else:
                from xrl_core.assets import bundled

                agent_path = str(bundled(env_id).agent)
            agent_sha = state.file_sha256(agent_path, *state._stat(agent_path))
            if dataset.agent_sha256 and dataset.agent_sha256 != agent_sha:
                st.info("This dataset was collected by another agent than the one explaining it; the scores use the "
                        "explaining agent's critic and policy.")
            if st.button(f"Use {d_upload.name} ({len(dataset)} episodes)", type="primary", key="byo_use_dataset"):
                state.set_own_data(env_id, agent_path, path, f"{d_upload.name} ({len(dataset)} episodes)")
                st.session_state["byo_message"] = f"Using {d_upload.name}; the sidebar now uses your own dataset."
                st.session_state["switch_to_own"] = True
                st.rerun()

own = state.own_data(env_id)
st.divider()
if own:
    st.markdown(f"**Your dataset for {env_id}:** {own['label']}.")
    if sel.source == "own":
        st.page_link(state.PAGES["overview"], label="See its ranking on the Overview", icon=":material/home:")
else:
    st.caption(f"No dataset of your own for {env_id} yet.")
