"""Ranked trajectories: every episode of the dataset, most important first; sortable by any column."""

from __future__ import annotations

import streamlit as st

from dashboard import context, glossary, pages, selection
from xrl_core.explain import ui_records

st.title("Ranked trajectories")
ctx = context.load_ranking()
sel = ctx.selection
st.caption(f"{len(ctx.rows)} episodes of {ctx.spec.id}, ranked by I_tau under **{ctx.choice.label}** "
           f"({ctx.choice.q_estimator} Q). Click a column header to sort; select a row to open it.", help=glossary.I_TAU)

show_top = st.toggle(f"Only the top {sel.top_k}", value=False, key="ranking_top_only")
rows = ctx.rows[: sel.top_k] if show_top else ctx.rows
table = [{**r, "training timestep": ui_records.frozen_label(r["collected_at_timestep"]),
          "paper's pick": r["episode_id"] == ctx.pick["episode_id"]} for r in rows]
event = st.dataframe(
    table, hide_index=True, key="ranking_table", on_select="rerun", selection_mode="single-row",
    # A column that holds one value for every row (all from the final agent, say) says nothing.
    column_order=[c for c in ("rank", "episode_id", "importance", "return", "length", "success", "outcome",
                              "training timestep", "paper's pick")
                  if c not in ("training timestep", "success") or len({r[c] for r in table}) > 1],
    column_config={
        "rank": st.column_config.NumberColumn("rank", help="1 = most important"),
        "episode_id": st.column_config.NumberColumn("episode"),
        "importance": st.column_config.NumberColumn("importance I_tau", format="%.4g", help=glossary.I_TAU),
        "return": st.column_config.NumberColumn(format="%.1f"),
        "success": st.column_config.CheckboxColumn(),
        "training timestep": st.column_config.TextColumn(help="training timestep at which the episode started"),
    },
)
selected = event.selection.rows if event is not None else []
if selected:
    row = rows[selected[0]]
    selection.set_chosen_episode(row["episode_id"])
    st.success(f"Episode {row['episode_id']} selected (rank {row['rank']}, return {row['return']:.1f}).")
    cols = st.columns(2)
    cols[0].page_link(pages.PAGES["trajectory"], label="Open it in One trajectory", icon=":material/timeline:")
    cols[1].page_link(pages.PAGES["counterfactuals"], label="Generate its counterfactuals", icon=":material/call_split:")
else:
    # A grid's row selection cannot be set from the session, so the episode chosen earlier (here, on another
    # page or by a link) is not ticked on a return: say which one the other pages show.
    chosen = st.session_state.get("chosen_episode")
    row = next((r for r in ctx.rows if r["episode_id"] == chosen), None)
    if row is not None and chosen != ctx.pick["episode_id"]:
        st.caption(f"The other pages show episode {chosen} (rank {row['rank']}, return {row['return']:.1f}), chosen"
                   f" earlier; select a row to change it. The paper's pick is episode {ctx.pick['episode_id']}"
                   f" (rank {ctx.pick['rank']}).")
    else:
        st.caption(f"The paper's pick is episode {ctx.pick['episode_id']} (rank {ctx.pick['rank']}).")
