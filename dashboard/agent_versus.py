"""Counterfactuals page: another agent from the same state, side by side (xrl_core.explain.drift.compare_agents).

The other agent is a training checkpoint of the run that recorded the dataset, or the agent the user
brought on the Bring your own page. Both play on from the exact state of the chosen step, each by its
own choice; the verdict is the null-branch rule (an interval over sampled continuations, else the
near-tie rule for one rollout each).
"""

from __future__ import annotations

import streamlit as st

from dashboard import cf_view, messages
from dashboard.loaders import cached_agent, file_sha256
from dashboard.session import agent_trusted, own_data
from xrl_core.counterfactuals.policies import checkpoint_agent, dataset_checkpoints, resolve_policy_source
from xrl_core.explain.drift import compare_agents, comparison_sentence, comparison_video

THIS = "this agent"


def _candidates(ctx) -> dict[str, tuple]:
    """Label -> (kind, id or path) of the agents this page can set beside the loaded one."""
    out: dict[str, tuple] = {}
    own = own_data(ctx.spec.id)
    if own is not None and ctx.selection.source != "own":
        out[f"your agent ({own['label']})"] = ("own", own["agent_path"])
    if ctx.dataset.has_checkpoints:
        out["a training checkpoint of this run"] = ("checkpoint", None)
    return out


def _other_agent(ctx, kind: str, ref):
    if kind == "own":
        sha = file_sha256(ref)
        return cached_agent(ref, ctx.spec.id, sha, agent_trusted(sha)), sha

    store = resolve_policy_source(ctx.agent, ctx.dataset, "episode").store
    return checkpoint_agent(ctx.agent, store, int(ref)), f"checkpoint:{int(ref)}"


def show(ctx, traj, step: int, samples: int, seed: int) -> None:
    """The expander: choose the other agent, play both from ``step``, show the verdict and the video."""
    with st.expander("Compare with another agent", icon=":material/compare_arrows:"):
        options = _candidates(ctx)
        if not options:
            st.caption("No other agent to set beside this one: bring your own agent on the Bring your own page, or"
                       " choose a dataset recorded during training (its checkpoints are other agents).")
            return
        label = st.selectbox("The other agent", list(options), key="cf_other")
        kind, ref = options[label]
        name = label
        if kind == "checkpoint":
            with messages.user_errors(where=st):
                # Listed without the agent (a page drawn from stored inputs has none yet); the checkpoint is
                # checked against the agent before it plays (_other_agent).
                store = dataset_checkpoints(ctx.dataset)
            ids = list(store.ids)
            ref = st.selectbox("Checkpoint", ids, index=0, key="cf_other_checkpoint",
                               format_func=lambda i: f"checkpoint {i} (training step {store.timestep(i):,})")
            name = f"checkpoint {ref}"
        how = f"{samples} sampled continuations each" if samples > 1 else "its mode, one rollout each"
        st.caption(f"From the exact state of step {step}, {THIS} and {name} each take their own action and play on to"
                   f" the end ({how}); the verdict compares their mean returns by the null-branch rule.")
        key = ("versus", ctx.agent_key, ctx.dataset_key, int(traj.episode_id), int(step), kind, str(ref), int(samples),
               int(seed))
        result = st.session_state.get("cf_versus", {}).get(key)
        if st.button(f"Play both from step {step}", key="cf_versus_run", icon=":material/play_arrow:") and result is None:
            with st.status(f"{THIS} and {name} play on from step {step}…", expanded=True) as status:
                on_rollout, on_frame = cf_view.rollout_and_video_bars()
                with messages.user_errors(where=st):
                    other, _ = _other_agent(ctx, kind, ref)
                    row = compare_agents(ctx.agent, other, traj, [int(step)], samples=int(samples), seed=int(seed),
                                         names=(THIS, name), keep_rollouts=True, progress=on_rollout)[0]
                    video = comparison_video(ctx.spec.id, row, traj, (THIS, name), progress=on_frame)
                status.update(label=f"{THIS} and {name} played on from step {step}", state="complete", expanded=False)
            result = (row, str(video), name)
            st.session_state["cf_versus"] = {key: result}
        if result is not None:
            _show_result(*result)


def _show_result(row: dict, video: str, name: str) -> None:
    sentence = comparison_sentence(row, (THIS, name))
    (st.info if row["compared"] == "equal" else st.success)(sentence)
    cf_view.play_video(video, "WEBVTT\n\n")
    cf_view.autoplay_fallback()
    st.caption(f"First panel: the original episode; then {THIS} and {name}, each playing on from step {row['step']}"
               " by its own choice (the first continuation of each where sampled).")
    st.dataframe([{"agent": who, "chooses": row[who]["action"], "mean return": round(row[who]["return"], 1),
                   "continuations": len(row[who]["returns"])} for who in (THIS, name)], hide_index=True)
