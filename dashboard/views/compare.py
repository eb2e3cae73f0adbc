"""Metric comparison: the paper's tables for the chosen dataset, and which trajectories each metric picks."""

from __future__ import annotations

import streamlit as st

from dashboard import baselines_view, context, glossary, loaders, messages
from xrl_core.explain import charts
from xrl_core.metrics.baselines import band_text
from xrl_core.metrics.intervals import bootstrap_intervals

st.title("Metric comparison")
ctx = context.load_context()
sel = ctx.selection
st.caption(f"Every radical term over the {len(ctx.dataset)} episodes of this dataset, with the "
           f"**{ctx.choice.q_estimator}** Q-estimator and top-k = {sel.top_k}. The paper's Tables 1 and 2 report "
           "the top-5 mean length and return; the paper's own figures are shown beside ours where it has them.")
with messages.user_errors():
    comparison = loaders.cached_comparison(ctx.scorer, ctx.agent_key, ctx.dataset_key, ctx.choice.q_estimator,
                                         ctx.q_params_json, sel.top_k, ctx.choice.aggregate)
k = sel.top_k
for label, warning in comparison.warnings.items():
    baselines_view.v_final_warning(label, {"warning": warning})


def _intervals(draws: int, seed: int, progress):
    with messages.user_errors():
        return bootstrap_intervals(ctx.scorer, [r["metric"] for r in comparison.rows], k, draws, seed,
                                   aggregate=ctx.choice.aggregate, progress=progress)


table_slot = st.empty()
iv_key = f"{ctx.agent_key}:{ctx.dataset_key}:{ctx.choice.q_estimator}:{ctx.q_params_json}:{k}:{ctx.choice.aggregate}"
intervals = baselines_view.intervals_controls("compare", iv_key, _intervals)
rows = [dict(r) for r in (*comparison.baseline_rows(), *comparison.rows)]
have_ranges = intervals is not None
band = comparison.baselines.get("chance_band") or {}
if have_ranges:  # chance's row: the band of k random episodes; the others: bootstrap intervals ("*": widened)
    names = {r["metric"]: n for r, n in zip(comparison.baseline_rows(), ("chance", "oracle"))}
    for row in rows:
        label = names.get(row["metric"], row["metric"])
        for figure, column in (("mean_return", "return_range"), ("mean_length", "length_range"),
                               ("success_count", "success_range")):
            r = band.get(figure) if label == "chance" else intervals.range_of(label, figure)
            widened = label != "chance" and intervals.widened(label, figure)
            row[column] = None if r is None else f"{r[0]:.1f} – {r[1]:.1f}" + ("*" if widened else "")
# Each P beside its figure, the successes before the length: at the end they were off the grid's right edge.
COLUMNS = (
    "metric", "top_k_mean_return", *(("return_range",) if have_ranges else ()), "p_return", "paper_top5_mean_return",
    "top_k_success_count", *(("success_range",) if have_ranges else ()), "p_successes", "top_k_success_rate",
    "top_k_mean_length", *(("length_range",) if have_ranges else ()), "paper_top5_mean_length",
    "spearman_importance_return", "spearman_inverse_v_final", "top_k_in_lowest_v_final", "chosen_episode",
    "chosen_return")
# Figures that can be missing (the paper has none for this metric, a baseline explains no episode) are
# shown as text, "—" when missing: a number column would read "None".
MAYBE_MISSING = {"paper_top5_mean_return": "{:.2f}", "paper_top5_mean_length": "{:.1f}",
                 "spearman_importance_return": "{:.2f}", "spearman_inverse_v_final": "{:.2f}",
                 "top_k_in_lowest_v_final": "{:.0f}", "chosen_episode": "{:.0f}", "chosen_return": "{:.1f}",
                 "return_range": "{}", "length_range": "{}", "success_range": "{}", "p_successes": "{}",
                 "p_return": "{}"}


def _shown(value, fmt: str) -> str:
    return "—" if value is None or (isinstance(value, float) and value != value) else fmt.format(value)


table = [{**r, **{c: _shown(r.get(c), f) for c, f in MAYBE_MISSING.items() if c in COLUMNS}} for r in rows]
table_slot.dataframe(table, hide_index=True, height=35 * (len(table) + 1) + 3, column_order=COLUMNS,
    column_config={
        "metric": st.column_config.TextColumn("metric", width="medium", pinned=True),
        "top_k_mean_return": st.column_config.NumberColumn(f"top-{k} mean return", format="%.1f"),
        "top_k_mean_length": st.column_config.NumberColumn(f"top-{k} mean length", format="%.1f"),
        "top_k_success_count": st.column_config.NumberColumn(f"top-{k} successes", format="%.2f",
                                                             help="chance gives an expected count: k x the success rate"),
        "top_k_success_rate": st.column_config.ProgressColumn(f"top-{k} success", min_value=0.0, max_value=1.0,
                                                              format="percent"),
        "return_range": st.column_config.TextColumn("return, 5-95%"),
        "length_range": st.column_config.TextColumn("length, 5-95%"),
        "success_range": st.column_config.TextColumn("successes, 5-95%"),
        "p_successes": st.column_config.TextColumn(
            "P(random ≥ successes)", help=f"The probability that {k} episodes drawn at random have at"
            f" least as many successes as the top {k} (exact hypergeometric); Holm-adjusted over the metrics in brackets"),
        "p_return": st.column_config.TextColumn(
            "P(random ≥ return)", help=f"The probability that {k} episodes drawn at random have at"
            f" least as high a mean return as the top {k}; Holm-adjusted over the metrics in brackets"),
        "spearman_importance_return": st.column_config.TextColumn(
            "ρ(I_tau, return)", help="Spearman(I_tau, return) over the whole dataset. " + glossary.I_TAU),
        "spearman_inverse_v_final": st.column_config.TextColumn(
            "ρ(I_tau, 1/|V_T|)", help="Spearman(I_tau, 1/|V(s_final)|): how much the ranking follows the"
                                      " inverse of the last observation's value"),
        "top_k_in_lowest_v_final": st.column_config.TextColumn(
            f"top-{k} in lowest 5% |V_T|", help="how many of the top k have |V(s_final)| in the dataset's lowest 5%"),
        "chosen_episode": st.column_config.TextColumn("explained", help="the episode explained: best outcome among the top-k"),
        "chosen_return": st.column_config.TextColumn("its return"),
        "paper_top5_mean_return": st.column_config.TextColumn("paper: return", help="the paper's top-5 mean return"),
        "paper_top5_mean_length": st.column_config.TextColumn("paper: length", help="the paper's top-5 mean length"),
    })
st.caption("The first two rows are baselines for every top-k figure: **chance**, k episodes drawn at random"
           " (k x the success rate, the dataset's mean return and length), and the **oracle**, the k best"
           f" episodes by {comparison.baselines.get('oracle_by', 'return')}."
           + (f" At least 90% of draws of {k} random episodes have {band_text(band['success_count'], 'success_count')} successes and a"
              f" mean return of {band_text(band['mean_return'], 'mean_return')} (chance band, 5-95%; with intervals"
              " it fills chance's 5-95% cells, the others hold bootstrap intervals, * where widened to reach the"
              " figure)." if band.get("success_count") else ""))
if comparison.paper_table:
    st.caption(f"Paper columns: its {comparison.paper_table} results (top-5, its own training run); ours are what "
               "this dataset gives. A difference is reported, not tuned away (docs/RESULTS.md).")
elif sel.top_k != 5:
    st.caption("The paper's columns are shown for top-k = 5 only.")
trend = comparison.diagnostics.get("value_along_successes", {})
if trend.get("episodes"):
    rho = trend["mean_spearman_v_t"]
    st.markdown(f"**Is V a goal proximity here?** Along the {trend['episodes']} successful episodes V "
                f"**{trend['direction'] or 'n/a'}**: mean V(o_0) {trend['mean_v_start']:.1f}, at the last non-terminal"
                f" step {trend['mean_v_last_nonterminal']:.1f}, V(o_T) {trend['mean_v_final']:.1f}; mean"
                f" Spearman(V(o_t), t) {'n/a' if rho is None else f'{rho:.2f}'}.")
else:
    st.markdown("**Is V a goal proximity here?** No successful episode to measure it on.")
ref = comparison.diagnostics.get("v_final_reference", {})
if ref:
    st.caption(f"`v_goal:final=median_success` divides by {ref['success_median']:.3g}, the median |V(o_T)| over "
               f"{ref['source']}; any constant denominator ranks like mean(ΔQ·|V|).")

picks = comparison.picks()
st.subheader("Which trajectories each metric picks")
st.caption(f"Every episode's return, one row per metric: blue are its top {k}, orange the one it explains.")
st.altair_chart(charts.metric_picks(picks, k), width="stretch")
st.subheader("Trajectory importance against return", help=glossary.I_TAU)
st.caption("One panel per metric (each with its own I_tau scale).")
st.altair_chart(charts.importance_vs_return(picks, columns=3), width="content")  # 4 were wider than the page
