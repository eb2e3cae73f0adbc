"""The default page: what is loaded, the paper's pick, and one click to the guided demo."""

from __future__ import annotations

import pandas as pd
import streamlit as st

from dashboard import state
from xrl_core.summary import dataset_summary

st.title("Know your trajectory")
st.markdown(
    "Which of an agent's episodes best shows what it learned, which moment in it mattered most, and what "
    "would have happened had it acted otherwise? Scores every state by **I(s,a) = ΔQ(s) × R(s,a)**, ranks whole "
    "trajectories by their mean, and replays the alternatives."
)

with st.container(border=True):
    left, right = st.columns([3, 1], vertical_alignment="center")
    left.markdown("**New here?** The guided demo shows the best trajectory, its most critical moment, and what "
                  "would have happened otherwise, in plain words and on video.")
    if right.button("Start the guided demo", type="primary", icon=":material/play_circle:", key="start_guided",
                    width="stretch"):
        st.switch_page(state.PAGES["guided"])

ctx = state.load_ranking()
summary = dataset_summary(ctx.dataset)
sel = ctx.selection

st.subheader(f"{ctx.spec.id} · {state.SOURCE_LABELS[sel.source].lower()}")
cols = st.columns(5)
cols[0].metric("Episodes", summary["episodes"])
cols[1].metric("Steps", f"{summary['steps']:,}")
cols[2].metric("Mean return", f"{summary['return']['mean']:.1f}")
cols[3].metric("Success rate", f"{summary['success_rate']:.0%}")
src = summary["sources"]
cols[4].metric("Recorded", "training" if src["during_training"] else "final agent",
               help=(f"training timesteps {src['training_timesteps'][0]:,}..{src['training_timesteps'][1]:,}"
                     if src["training_timesteps"] else "all episodes from the frozen, final policy"))

pick = ctx.pick
st.subheader("The paper's pick")
st.markdown(
    f"Metric **{ctx.choice.label}** with the **{ctx.choice.q_estimator}** Q-estimator. Among the top "
    f"{sel.top_k} trajectories by importance, the best outcome is **episode {pick['episode_id']}** "
    f"(rank {pick['rank']}): return **{pick['return']:.1f}** in **{pick['length']}** steps, "
    f"{pick['outcome']}{' (success)' if pick['success'] else ''}, from {pick['source']}."
)
links = st.columns(3)
links[0].page_link(state.PAGES["trajectory"], label="See its importance timeline", icon=":material/timeline:")
links[1].page_link(state.PAGES["counterfactuals"], label="Generate its counterfactuals", icon=":material/call_split:")
links[2].page_link(state.PAGES["compare"], label="Compare every metric", icon=":material/table_chart:")

st.markdown(f"**Top {sel.top_k} by importance**")
top = pd.DataFrame([{"rank": r["rank"], "episode": r["episode_id"], "I_tau": f"{r['importance']:.4g}",
                     "return": f"{r['return']:.1f}", "length": r["length"], "outcome": r["outcome"],
                     "recorded at": r["source"], "paper's pick": "✔" if r["episode_id"] == pick["episode_id"] else ""}
                    for r in ctx.rows[: sel.top_k]])
st.table(top, hide_index=True)

with st.expander("How the scores are made"):
    st.markdown(
        "- **ΔQ(s)** = max over actions of Q(s,a) minus the min: how much the choice at s matters.\n"
        "- **R(s,a)**, the radical term, weighs it; `v_goal` uses |V(s) / V(s_final)|, the agent's own value of "
        "the state relative to where the episode ended.\n"
        "- **I_tau** is the mean of ΔQ × R over the trajectory's steps; trajectories are ranked by it.\n"
        "- The paper explains the best-outcome trajectory among the top-k (highest return, then shortest)."
    )
    st.json(ctx.record, expanded=False)

# The ranking may have come from the disk cache without the agent; load it now for the next page.
state.warm_up(sel)
