"""Altair charts of the dashboard and the offline report. Pure presentation: each takes records from xrl_core.explain."""

from __future__ import annotations

import altair as alt
import pandas as pd

ORIGINAL_RED = "#d62728"
PICK_COLOR = "#ff7f0e"
TOP_COLOR = "#1f77b4"
OTHER_COLOR = "#c7c7c7"
TIMELINE_WIDTH = 780  # px; concatenated charts cannot follow the container's width


def metric_picks(picks: list[dict], top_k: int) -> alt.Chart:
    """Which trajectories each metric picks: every trajectory's return, per metric, top-k in colour."""
    df = pd.DataFrame(picks)
    df["picked"] = df.apply(lambda r: "explained (paper's pick)" if r["chosen"] else
                            (f"top {top_k}" if r["in_top_k"] else "other"), axis=1)
    color = alt.Color("picked:N", title=None, legend=alt.Legend(orient="bottom"), scale=alt.Scale(
        domain=["explained (paper's pick)", f"top {top_k}", "other"], range=[PICK_COLOR, TOP_COLOR, OTHER_COLOR]))
    order = list(dict.fromkeys(df["metric"]))
    base = alt.Chart(df).encode(
        x=alt.X("return:Q", title="episode return"),
        y=alt.Y("metric:N", title=None, sort=order),
        tooltip=["metric", "episode_id", "rank", alt.Tooltip("importance:Q", format=".4g"),
                 alt.Tooltip("return:Q", format=".1f"), "length"],
    )
    others = base.transform_filter("datum.picked == 'other'").mark_tick(opacity=0.35, thickness=1).encode(color=color)
    top = base.transform_filter("datum.picked != 'other'").mark_point(size=90, filled=True).encode(
        color=color, shape=alt.Shape("picked:N", legend=None))
    return (others + top).properties(height=max(160, 28 * len(order)))


def importance_vs_return(picks: list[dict], columns: int = 4) -> alt.Chart:
    """I_tau against return, one panel per metric (independent y scales), top-k and pick marked."""
    df = pd.DataFrame(picks)
    df["picked"] = df.apply(lambda r: "explained (paper's pick)" if r["chosen"] else
                            ("top-k" if r["in_top_k"] else "other"), axis=1)
    color = alt.Color("picked:N", title=None, legend=alt.Legend(orient="bottom"), scale=alt.Scale(
        domain=["explained (paper's pick)", "top-k", "other"], range=[PICK_COLOR, TOP_COLOR, OTHER_COLOR]))
    chart = alt.Chart(df).mark_circle(opacity=0.8).encode(
        x=alt.X("return:Q", title="return"),
        y=alt.Y("importance:Q", title="I_tau"),
        color=color,
        size=alt.condition("datum.picked != 'other'", alt.value(70), alt.value(14)),
        tooltip=["metric", "episode_id", "rank", alt.Tooltip("importance:Q", format=".4g"),
                 alt.Tooltip("return:Q", format=".1f"), "length"],
    ).properties(width=150, height=120)
    return chart.facet(facet=alt.Facet("metric:N", title=None, sort=list(dict.fromkeys(df["metric"]))),
                       columns=columns).resolve_scale(y="independent")


def importance_timeline(steps: list[dict], critical: list[int], selected: int | None) -> alt.VConcatChart:
    """dQ, R and I per step (one row each, shared x), critical states as orange rules, the chosen step
    as a dashed black rule. Clicking a point selects its step (selection ``step_pick``)."""
    df = pd.DataFrame(steps)
    pick = alt.selection_point(name="step_pick", fields=["step"], on="click", nearest=True, empty=False)
    crit = pd.DataFrame({"step": list(critical), "label": [f"critical #{i + 1}" for i in range(len(critical))]})
    rows = []
    for i, (field, title) in enumerate((("delta_q", "ΔQ(s)"), ("radical", "R(s,a)"), ("importance", "I = ΔQ × R"))):
        base = alt.Chart(df).encode(x=alt.X("step:Q", title="step t" if i == 2 else None,
                                            scale=alt.Scale(domain=[0, max(len(df), 1)], nice=False)))
        line = base.mark_line(interpolate="step-after", color=TOP_COLOR if field != "importance" else "#2ca02c").encode(
            y=alt.Y(f"{field}:Q", title=title),
            tooltip=["step", "action", alt.Tooltip("reward:Q", format=".2f"), alt.Tooltip(f"{field}:Q", format=".4g")],
        )
        layers = [line]
        if i == 2:
            layers.append(base.mark_point(opacity=0, size=80).encode(y=f"{field}:Q").add_params(pick))
        if len(crit):
            layers.append(alt.Chart(crit).mark_rule(color=PICK_COLOR, strokeWidth=2, opacity=0.8).encode(
                x="step:Q", tooltip=["label", "step"]))
        if selected is not None:
            layers.append(alt.Chart(pd.DataFrame({"step": [selected]})).mark_rule(
                color="black", strokeDash=[4, 3]).encode(x="step:Q"))
        rows.append(alt.layer(*layers).properties(height=120, width=TIMELINE_WIDTH))
    return alt.vconcat(*rows).resolve_scale(x="shared")


def branch_distribution(records: list[dict], field: str, title: str) -> alt.Chart:
    """One bar per counterfactual branch (or a histogram when there are many), the original as a red line
    (the paper's Figures 2-4)."""
    df = pd.DataFrame(records)
    original = df[df["original"]].iloc[0][field]
    branches = df[~df["original"]].copy()
    rule = alt.Chart(pd.DataFrame({field: [original], "label": ["original"]})).mark_rule(
        color=ORIGINAL_RED, strokeWidth=3).encode(tooltip=["label", alt.Tooltip(f"{field}:Q", format=".1f")])
    if len(branches) <= 40:
        branches["branch"] = branches["path"]
        bars = alt.Chart(branches).mark_bar(color=TOP_COLOR).encode(
            x=alt.X("branch:N", title="counterfactual branch", sort=None, axis=alt.Axis(labelAngle=-30, labelLimit=180)),
            y=alt.Y(f"{field}:Q", title=title),
            tooltip=["path", alt.Tooltip("return:Q", format=".1f"), "length"],
        )
        return (bars + rule.encode(y=f"{field}:Q")).properties(height=260)
    bars = alt.Chart(branches).mark_bar(color=TOP_COLOR).encode(
        x=alt.X(f"{field}:Q", bin=alt.Bin(maxbins=30), title=title), y=alt.Y("count():Q", title="branches"))
    return (bars + rule.encode(x=f"{field}:Q")).properties(height=260)
