"""Metric comparison: the paper's tables for the chosen dataset, and which trajectories each metric picks."""

from __future__ import annotations

import streamlit as st

from dashboard import charts, state

st.title("Metric comparison")
ctx = state.load_context()
sel = ctx.selection
st.caption(f"Every radical term over the {len(ctx.dataset)} episodes of this dataset, with the "
           f"**{ctx.choice.q_estimator}** Q-estimator and top-k = {sel.top_k}. The paper's Tables 1 and 2 report "
           "the top-5 mean length and return; the paper's own figures are shown beside ours where it has them.")
with state.user_errors():
    comparison = state.cached_comparison(ctx.scorer, ctx.agent_key, ctx.dataset_key, ctx.choice.q_estimator,
                                         ctx.q_params_json, sel.top_k, ctx.choice.aggregate)
k = sel.top_k
st.dataframe(comparison.rows, hide_index=True, height=36 * (len(comparison.rows) + 1) + 4, column_order=(
    "metric", "top_k_mean_return", "paper_top5_mean_return", "top_k_mean_length", "paper_top5_mean_length",
    "top_k_success_rate", "spearman_importance_return", "chosen_episode", "chosen_return"),
    column_config={
        "top_k_mean_return": st.column_config.NumberColumn(f"top-{k} mean return", format="%.1f"),
        "top_k_mean_length": st.column_config.NumberColumn(f"top-{k} mean length", format="%.1f"),
        "top_k_success_rate": st.column_config.ProgressColumn(f"top-{k} success", min_value=0.0, max_value=1.0,
                                                              format="percent"),
        "spearman_importance_return": st.column_config.NumberColumn("Spearman", format="%.2f",
                                                                    help="Spearman(I_tau, return) over the whole dataset"),
        "chosen_episode": st.column_config.NumberColumn("explained", help="the episode explained: best outcome among the top-k"),
        "chosen_return": st.column_config.NumberColumn("its return", format="%.1f"),
        "paper_top5_mean_return": st.column_config.NumberColumn("paper: return", format="%.2f", help="the paper's top-5 mean return"),
        "paper_top5_mean_length": st.column_config.NumberColumn("paper: length", format="%.1f", help="the paper's top-5 mean length"),
    })
if comparison.paper_table:
    st.caption(f"Paper columns: its {comparison.paper_table} results (top-5, its own training run); ours are what "
               "this dataset gives. A difference is reported, not tuned away (docs/RESULTS.md).")
elif sel.top_k != 5:
    st.caption("The paper's columns are shown for top-k = 5 only.")

picks = comparison.picks()
st.subheader("Which trajectories each metric picks")
st.caption(f"Every episode's return, one row per metric: blue are its top {k}, orange the one it explains.")
st.altair_chart(charts.metric_picks(picks, k), width="stretch")
st.subheader("Trajectory importance against return")
st.caption("One panel per metric (each with its own I_tau scale).")
st.altair_chart(charts.importance_vs_return(picks), width="content")
