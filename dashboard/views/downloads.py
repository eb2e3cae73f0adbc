"""Downloads: the ranking, the counterfactual results (CSV and JSON) and the video (MP4)."""

from __future__ import annotations

from pathlib import Path

import streamlit as st

from dashboard import cf_view, context, pages
from xrl_core.explain import exports, ui_records
from xrl_core.foundations import io as xrl_io

st.title("Downloads")
ctx = context.load_context()
sel = ctx.selection
stem = f"{ctx.spec.id}-{sel.source}-{ctx.choice.label.replace(':', '-')}"

st.subheader("Ranking")
st.caption(f"{len(ctx.rows)} trajectories ranked by {ctx.choice.label} ({ctx.choice.q_estimator} Q), "
           f"with the paper's pick among the top {sel.top_k}.")
cols = st.columns(2)
cols[0].download_button("Rankings (CSV)", exports.records_csv(ctx.rows, ui_records.RANKING_COLUMNS),
                        file_name=f"{stem}-ranking.csv", mime="text/csv", key="dl_ranking_csv",
                        icon=":material/table_view:")
# The same bytes as `xrl rank --top 0 --pick-from K --json` for this selection (made on click).
cols[1].download_button("Rankings (JSON)", lambda: xrl_io.to_json_bytes(exports.ranking_export(
                            ctx.scorer, ctx.scores, sel.top_k, aggregate=ctx.choice.aggregate)),
                        file_name=f"{stem}-ranking.json", mime="application/json", key="dl_ranking_json",
                        icon=":material/data_object:", on_click="ignore")

st.subheader("Counterfactuals")
entry = cf_view.last_entry()
if entry is None:
    st.info("No counterfactuals yet in this session. Generate some first.")
    st.page_link(pages.PAGES["counterfactuals"], label="Go to Counterfactuals", icon=":material/call_split:")
else:
    result = entry.result
    st.caption(f"Episode {result.episode_id} of {result.env_id}: {len(result.branches)} branches and {len(result.nulls)} null branches from "
               f"step{'s' if len(result.branch_steps) > 1 else ''} {', '.join(map(str, result.branch_steps))}. "
               f"{result.verdict}")
    cf_stem = f"{result.env_id}-episode{result.episode_id}-counterfactuals"
    cols = st.columns(3)
    branches_csv = exports.records_csv(ui_records.branch_records(result), ui_records.BRANCH_COLUMNS)
    cols[0].download_button("Counterfactual results (CSV)", branches_csv, file_name=f"{cf_stem}.csv", mime="text/csv",
                            key="dl_cf_csv", icon=":material/table_view:")
    cols[1].download_button("Counterfactual results (JSON)", xrl_io.to_json_bytes(result.to_dict(with_actions=True)),
                            file_name=f"{cf_stem}.json", mime="application/json", key="dl_cf_json",
                            icon=":material/data_object:")
    videos = {step: path for step, path in entry.videos.items() if Path(path).exists()}
    if videos:
        step = entry.focus_step if entry.focus_step in videos else next(iter(videos))
        cols[2].download_button("Video (MP4)", Path(videos[step]).read_bytes(), file_name=f"{cf_stem}-step{step}.mp4",
                                mime="video/mp4", key="dl_cf_video", icon=":material/movie:")
    else:
        cols[2].caption("No video rendered for this run.")
