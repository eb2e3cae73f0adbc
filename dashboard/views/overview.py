"""The default page: what is loaded, the paper's pick, and one click to the guided demo."""

from __future__ import annotations

import streamlit as st

from dashboard import baselines_view, context, glossary, loaders, messages, pages, selection
from xrl_core.data.summary import dataset_summary
from xrl_core.explain import ui_records
from xrl_core.metrics.intervals import bootstrap_intervals

st.title("Know your trajectory")
st.markdown(
    "Which of an agent's episodes best shows what it learned, which moment in it mattered most, and what "
    "would have happened had it acted otherwise? Scores every state by **I(s,a) = ΔQ(s) × R(s,a)**, ranks whole "
    "trajectories by their mean, and replays the alternatives.",
    help=f"{glossary.DELTA_Q}\n\n{glossary.R}\n\n{glossary.I}\n\n{glossary.I_TAU}",
)

with st.container(border=True):
    left, right = st.columns([3, 1], vertical_alignment="center")
    left.markdown("**New here?** The guided demo shows the best trajectory, its most critical moment, and what "
                  "would have happened otherwise, in plain words and on video.")
    if right.button("Start the guided demo", type="primary", icon=":material/play_circle:", key="start_guided",
                    width="stretch"):
        st.switch_page(pages.PAGES["guided"])

ctx = context.load_ranking()
summary = dataset_summary(ctx.dataset)
sel = ctx.selection

st.subheader(f"{ctx.spec.id} · {selection.SOURCE_LABELS[sel.source].lower()}")
cols = st.columns(5)
cols[0].metric("Episodes", summary["episodes"])
cols[1].metric("Steps", f"{summary['steps']:,}")
cols[2].metric("Mean return", f"{summary['return']['mean']:.1f}")
cols[3].metric("Success rate", f"{summary['success_rate']:.0%}")
src = summary["sources"]
cols[4].metric("Recorded", "training" if src["during_training"] else "final agent",
               help=(f"training timesteps {src['training_timesteps'][0]:,}..{src['training_timesteps'][1]:,}"
                     if src["training_timesteps"] else "all episodes from the final agent, its weights frozen after training"))

pick = ctx.pick
st.subheader("The paper's pick")
st.markdown(
    f"Metric **{ctx.choice.label}** with the **{ctx.choice.q_estimator}** Q-estimator. Among the top "
    f"{sel.top_k} trajectories by importance, the best outcome is **episode {pick['episode_id']}** "
    f"(rank {pick['rank']}): return **{pick['return']:.1f}** in **{pick['length']}** steps, "
    f"{pick['outcome']}{' (success)' if pick['success'] else ''}, from {pick['source']}."
)
links = st.columns(3)
to_pick = selection.link_params(episode=pick["episode_id"])  # this episode, whichever was chosen before
to_pick.pop("step", None)
links[0].page_link(pages.PAGES["trajectory"], label="See its importance timeline", icon=":material/timeline:",
                   query_params=to_pick)
links[1].page_link(pages.PAGES["counterfactuals"], label="Generate its counterfactuals", icon=":material/call_split:",
                   query_params=to_pick)
links[2].page_link(pages.PAGES["compare"], label="Compare every metric", icon=":material/table_chart:")

st.markdown(f"**Top {sel.top_k} by importance**", help=glossary.I_TAU)
top = [{"rank": r["rank"], "episode": r["episode_id"], "I_tau": ui_records.fmt_score(r["importance"]),
                     "return": f"{r['return']:.1f}", "length": r["length"], "outcome": r["outcome"],
                     "|V(s_final)|": f"{r['v_final']:.3g} ({r['v_final_percentile']:.1f}%)" if "v_final" in r else "—",
                     "recorded at": r["source"], "paper's pick": "✔" if r["episode_id"] == pick["episode_id"] else ""}
                    for r in ctx.rows[: sel.top_k]]
if len({row["recorded at"] for row in top}) == 1:  # one value for every row (the final agent, say): said once
    st.caption(f"All from {top[0]['recorded at']}.")
    top = [{k: v for k, v in row.items() if k != "recorded at"} for row in top]
st.markdown(ui_records.markdown_table(top))

st.markdown(f"**The top {sel.top_k} against chance and the oracle**")
report = ui_records.top_k_report(ctx.spec, ctx.rows, sel.top_k)
base = report["baselines"]
baselines_view.v_final_warning(ctx.choice.label, report["v_final"])
baselines_view.coverage_warning(ctx.choice.label, ctx.q_coverage)


def _intervals(draws: int, seed: int, progress):
    full = context.load_context()
    with messages.user_errors():
        return bootstrap_intervals(full.scorer, [full.choice.metric], sel.top_k, draws, seed,
                                   aggregate=full.choice.aggregate, progress=progress)


iv_key = f"{ctx.content_key}:{loaders.choice_to_json(ctx.choice)}:{sel.top_k}:{sel.env_id}:{sel.source}"
table_slot = st.empty()
intervals = baselines_view.intervals_controls("overview", iv_key, _intervals)
figures = ui_records.top_k_table(report, intervals, ctx.choice.label)
# Markdown tables, not data grids: this page is the first a relaunched app shows, and a grid costs it
# pandas (0.35 s) and the grid's element code (0.3 s) for three rows (docs/DASHBOARD.md, measured speed).
headers = {"figure": "figure", "top_k": f"top {base['k']} by importance", "chance": "chance",
           "chance_band": "chance band, 5-95%", "p_chance": f"P({base['k']} random do at least as well)",
           "oracle": "oracle", "top_k_range": f"top {base['k']}, bootstrap 5-95%",
           "oracle_range": "oracle, bootstrap 5-95%"}
# Counts of successes are whole for the top k and the oracle; chance's expected count has two decimals.
# Returns and lengths: one decimal in every column.
formats = {"successes": {"top_k": "{:.0f}", "chance": "{:.2f}", "oracle": "{:.0f}"}}
plain = {"top_k": "{:.1f}", "chance": "{:.1f}", "oracle": "{:.1f}"}
with table_slot.container():
    st.markdown(ui_records.markdown_table([
        {headers[k]: formats.get(row["figure"], plain)[k].format(v) if k in plain else v for k, v in row.items()}
        for row in figures]))
    st.caption(f"Chance: {base['k']} episodes drawn at random ({base['k']} x the success rate, the dataset's mean"
               f" return and length), with the band that at least 90% of such draws fall in and the probability that they do"
               f" at least as well as the top {base['k']} (P for the successes and the return only)."
               f" Oracle: the {base['k']} best episodes by {base['oracle_by']}.")
vf = report["v_final"]
if vf is not None:
    rho = vf["spearman_inverse"]
    st.caption(f"|V(s_final)| of the top {base['k']}: percentiles "
               f"{', '.join(f'{p:.1f}%' for p in vf['top_k_percentiles'])} in this dataset;"
               f" Spearman(I_tau, 1/|V(s_final)|) = {'n/a' if rho is None else f'{rho:.2f}'}.")

with st.expander("How the scores are made"):
    st.markdown(
        "- **ΔQ(s)** = max over actions of Q(s,a) minus the min: how much the choice at s matters.\n"
        "- **R(s,a)**, the radical term, weighs it; `v_goal` uses |V(s) / V(s_final)|, the agent's own value of "
        "the state relative to where the episode ended (by default s_final = o_T; its `final` parameter offers "
        "o_T-1, the last state the critic learned, or a constant: the dataset's median |V(o_T)| over successes, "
        "which ranks like mean ΔQ·|V|).\n"
        "- **I_tau** is the mean of ΔQ × R over the trajectory's steps; trajectories are ranked by it.\n"
        "- **Regret** (on the Counterfactuals page): the original's return minus the mean return of the"
        " alternatives forced at a step; positive when the agent's own choice did better.\n"
        "- The paper explains the best-outcome trajectory among the top-k (highest return, then shortest)."
    )
    st.markdown("**What these scores were computed from**")
    st.markdown(ui_records.markdown_table(ui_records.record_rows(ctx.record)))

# The ranking may have come from the disk cache without the agent; load it now for the next page.
context.warm_up(sel)
