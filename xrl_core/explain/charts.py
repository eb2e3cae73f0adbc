"""Altair charts of the dashboard and the offline report. Pure presentation: each takes records from xrl_core.explain.ui_records and friends."""

from __future__ import annotations

import altair as alt
import pandas as pd

ORIGINAL_RED = "#d62728"
PICK_COLOR = "#ff7f0e"
TOP_COLOR = "#1f77b4"
OTHER_COLOR = "#c7c7c7"
NULL_COLOR = "#555555"  # the null branch: the agent's own action, played on the same way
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
    # One legend, from colour only: a second channel on the same field with its own legend settings
    # makes Vega-Lite warn "Conflicting legend property".
    top = base.transform_filter("datum.picked != 'other'").mark_point(size=90, filled=True).encode(color=color)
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


LABEL_ROWS = 3  # rows of critical-state labels above the timeline; a label that fits in none is left out
LABEL_PX = 26  # about the width of "#10" and some air, in pixels


def critical_label_rows(critical: list[int], length: int, width: int = TIMELINE_WIDTH,
                        rows: int = LABEL_ROWS) -> dict[int, int]:
    """The row (0 = top) of each critical state's "#rank" label, so that no two labels overlap.

    Most important first, each label takes the first row where no placed label is closer than a
    label's width; one that fits in no row gets none (its rule keeps a tooltip)."""
    gap = LABEL_PX * max(length, 1) / width
    placed: dict[int, int] = {}
    for t in critical:
        for row in range(rows):
            if all(r != row or abs(t - s) >= gap for s, r in placed.items()):
                placed[t] = row
                break
    return placed


def importance_timeline(steps: list[dict], critical: list[int], selected: int | None) -> alt.VConcatChart:
    """dQ, R and I per step (one row each, shared x), critical states as orange rules labelled #1..#n
    above the chart (without overlap), the chosen step as a dashed black rule. Clicking a point of the
    I row selects its step (selection ``step_pick``)."""
    df = pd.DataFrame(steps)
    pick = alt.selection_point(name="step_pick", fields=["step"], on="click", nearest=True, empty=False)
    crit = pd.DataFrame({"step": list(critical), "label": [f"critical #{i + 1}" for i in range(len(critical))]})
    x_scale = alt.Scale(domain=[0, max(len(df), 1)], nice=False)
    rows = []
    if len(crit):
        label_row = critical_label_rows(list(critical), len(df))
        labels = pd.DataFrame([{"step": t, "row": label_row[t], "text": f"#{i + 1}", "label": f"critical #{i + 1}"}
                               for i, t in enumerate(critical) if t in label_row])
        rows.append(alt.Chart(labels).mark_text(color=PICK_COLOR, fontWeight="bold", fontSize=11).encode(
            x=alt.X("step:Q", scale=x_scale, axis=None),
            y=alt.Y("row:O", axis=None, scale=alt.Scale(domain=list(range(max(label_row.values()) + 1)))),
            text="text:N", tooltip=["label", "step"],
        ).properties(height=14 * (max(label_row.values()) + 1), width=TIMELINE_WIDTH))
    for i, (field, title) in enumerate((("delta_q", "ΔQ(s)"), ("radical", "R(s,a)"), ("importance", "I = ΔQ × R"))):
        base = alt.Chart(df).encode(x=alt.X("step:Q", title="step t" if i == 2 else None, scale=x_scale))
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
    return alt.vconcat(*rows, spacing=4).resolve_scale(x="shared")


def branch_distribution(records: list[dict], field: str, title: str) -> alt.Chart:
    """One bar per counterfactual branch (or a histogram when there are many), the null branches (the agent's
    own action played on, the yardstick) in grey bars or as a dashed line at their mean, the original as a red
    line (the paper's Figures 2-4, with the null branch beside what happened)."""
    df = pd.DataFrame(records)
    if "null" not in df:
        df["null"] = False
    original = df[df["original"]].iloc[0][field]
    branches = df[~df["original"]].copy()
    nulls = branches[branches["null"].astype(bool)]
    rule = alt.Chart(pd.DataFrame({field: [original], "label": ["original (what happened)"]})).mark_rule(
        color=ORIGINAL_RED, strokeWidth=3).encode(tooltip=["label", alt.Tooltip(f"{field}:Q", format=".1f")])
    if len(branches) <= 40:
        branches["branch"] = branches["path"]
        branches["kind"] = branches["null"].map({True: "own action, played on", False: "alternative"})
        bars = alt.Chart(branches).mark_bar().encode(
            x=alt.X("branch:N", title="counterfactual branch", sort=None, axis=alt.Axis(labelAngle=-30, labelLimit=180)),
            y=alt.Y(f"{field}:Q", title=title),
            color=alt.Color("kind:N", title=None, legend=alt.Legend(orient="bottom"), scale=alt.Scale(
                domain=["own action, played on", "alternative"], range=[NULL_COLOR, TOP_COLOR])),
            tooltip=["path", alt.Tooltip("return:Q", format=".1f"), "length"],
        )
        return (bars + rule.encode(y=f"{field}:Q")).properties(height=260)
    bars = alt.Chart(branches[~branches["null"].astype(bool)]).mark_bar(color=TOP_COLOR).encode(
        x=alt.X(f"{field}:Q", bin=alt.Bin(maxbins=30), title=title), y=alt.Y("count():Q", title="branches"))
    chart = bars + rule.encode(x=f"{field}:Q")
    if len(nulls):
        mean = alt.Chart(pd.DataFrame({field: [float(nulls[field].mean())], "label": ["own action, played on (mean)"]}))
        chart = chart + mean.mark_rule(color=NULL_COLOR, strokeWidth=3, strokeDash=[6, 3]).encode(
            x=f"{field}:Q", tooltip=["label", alt.Tooltip(f"{field}:Q", format=".1f")])
    return chart.properties(height=260)


def training_returns(rows: list[dict], chosen: int | None, colors: dict[str, str] | None = None) -> alt.LayerChart:
    """The return of every recorded episode against the training step it began at, coloured by how it
    ended, the chosen episode ringed; a click on a point selects its episode (selection ``episode_pick``).
    Episodes of the final agent (``collected_at_timestep`` < 0) are left out: they have no training step."""
    df = pd.DataFrame([{"episode_id": r["episode_id"], "training step": r["collected_at_timestep"],
                        "return": r["return"], "outcome": r["outcome"], "length": r["length"]}
                       for r in rows if r.get("collected_at_timestep", -1) >= 0])
    if df.empty:
        df = pd.DataFrame({"episode_id": [], "training step": [], "return": [], "outcome": [], "length": []})
    pick = alt.selection_point(name="episode_pick", fields=["episode_id"], on="click", nearest=True, empty=False)
    color = (alt.Color("outcome:N", scale=alt.Scale(domain=list(colors), range=list(colors.values())))
             if colors else alt.Color("outcome:N"))
    points = alt.Chart(df).mark_circle(size=28, opacity=0.7).encode(
        x=alt.X("training step:Q", title="training step the episode began at"),
        y=alt.Y("return:Q", title="return"), color=color,
        tooltip=["episode_id", "training step", alt.Tooltip("return:Q", format=".1f"), "outcome", "length"],
    ).add_params(pick)
    layers = [points]
    marked = df[df["episode_id"] == chosen] if chosen is not None else df.iloc[0:0]
    if not marked.empty:
        layers.append(alt.Chart(marked).mark_point(size=220, shape="circle", filled=False, color=PICK_COLOR,
                                                   strokeWidth=3).encode(x="training step:Q", y="return:Q"))
    return alt.layer(*layers).properties(height=280, width="container")
