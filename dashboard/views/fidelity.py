"""Can I trust this metric? Randomize a metric's critical steps and see whether the return moves more
than when the same number of other steps is randomized (xrl_core.explain.fidelity)."""

from __future__ import annotations

import altair as alt
import pandas as pd
import streamlit as st

from dashboard import cf_view, context, messages
from xrl_core.explain import fidelity
from xrl_core.data import shipped
from xrl_core.foundations.io import to_json_bytes
from xrl_core.metrics import report_metrics

KIND_BOX = {"faithful": st.success, "partly": st.info, "unclear": st.warning, "unfaithful": st.error,
            "no_power": st.warning}

st.title("Can I trust this metric?")
st.caption("A metric calls some steps critical. If it is right, making the agent act otherwise there should change "
           "the outcome more than doing the same at random places or at the steps it calls least important. This "
           "page measures that on the selected data, with 95% intervals, and first checks that the test can tell "
           "a faithful importance from a random one here (docs/FIDELITY.md).")

ctx = context.load_context()
sel = ctx.selection
current = ctx.choice.label
labels = [m.label for m in report_metrics()]
if current not in labels:
    labels.append(current)

with st.expander("Test settings", expanded=False):
    cols = st.columns(4)
    episodes = int(cols[0].number_input("Episodes to test", min_value=1, max_value=100_000,
                                        value=fidelity.DEFAULT_EPISODES, step=10, key="fid_episodes",
                                        help="A seeded sample when the dataset has more; all of them otherwise."))
    frac = float(cols[1].number_input("Critical window: share of steps", min_value=0.01, max_value=1.0,
                                      value=fidelity.DEFAULT_FRAC, step=0.05, format="%g", key="fid_frac",
                                      help="The top share of an episode's steps by importance; the window is their"
                                           " longest run of consecutive steps."))
    seed = int(cols[2].number_input("Seed", min_value=0, value=0, step=1, key="fid_seed",
                                    help="Seeds the sample of episodes, the random windows and the random actions."))
    controls = int(cols[3].number_input("Random windows per episode", min_value=1, max_value=100,
                                        value=fidelity.DEFAULT_CONTROLS, step=1, key="fid_controls",
                                        help="Control windows of the critical window's length at random positions;"
                                             " more of them make the per-episode share finer."))
    chosen = st.multiselect("Metrics side by side", labels, default=labels, key="fid_metrics")
policy = cf_view.policy_choice(ctx)
if current not in chosen:
    chosen = [current] + list(chosen)
chosen = [m for m in labels if m in chosen]

with messages.user_errors():
    config = fidelity.FidelityConfig(frac=frac, episodes=episodes, seed=seed, top_k=sel.top_k,
                                     controls=controls).validate()
    specs, sample, skipped = fidelity.check_inputs(ctx.dataset, chosen, config)
content_key = ctx.dataset.content_key()
key = fidelity.result_key(ctx.agent_key, content_key, chosen, config, policy, ctx.choice.q_estimator,
                          ctx.choice.q_params_dict)
payload = fidelity.stored_result(key, ctx.agent_key, content_key)
for line in shipped.take_problems():  # ignored, never served: say why the run is offered again
    st.warning(line)
origin = "shipped with the bundled data" if payload is not None and fidelity.is_shipped(key) else "computed before (cached)"

if payload is None:
    windows = config.controls + 2
    per_episode = len(chosen) * (windows + 3 * (len(config.fractions) - 1)) + 2 * windows  # + the calibration
    estimate = len(sample) * per_episode + len(chosen) * 3 * config.top_k * config.top_m * (ctx.spec.n_actions - 1)
    reference_steps = sum(t.length for t in sample) * ctx.spec.n_actions * max(1, config.reference_horizon)
    # An upper bound: metrics that pick the same windows share their rollouts, which run once (20 Acrobot
    # episodes, 13 metrics: 4,810 planned, 1,017 distinct), so the progress bar's total is often far lower.
    st.info(f"Not computed yet for this selection: at most {estimate:,} perturbed rollouts over {len(sample)} episodes"
            f" and {len(chosen)} metrics; perturbations that several metrics share are played once, so usually"
            " far fewer (the bundled datasets with the default settings load instantly). The calibration's faithful"
            f" reference first plays every action at every step for {config.reference_horizon} steps: about"
            f" {reference_steps:,} env steps. The result is cached, so this runs once.")
    if not st.button("Run the fidelity tests", type="primary", key="fid_run", icon=":material/science:"):
        st.stop()
    bar = st.progress(0.0, text="Perturbed rollouts…")

    def report(done: int, total: int) -> None:
        bar.progress(min(1.0, done / total) if total else 0.0, text=f"Perturbed rollouts: {done:,} of {total:,}")

    with messages.user_errors():
        source = context.policy_source(ctx, policy)
        result = fidelity.run_fidelity(ctx.agent, ctx.dataset, specs, config, scorer=ctx.scorer, policy=source,
                                       progress=report,
                                       q_estimator=ctx.choice.q_estimator, q_params=ctx.choice.q_params_dict)
    fidelity.store_result(result, key)
    payload = fidelity.result_payload(result, key)
    bar.empty()
    origin = "computed just now (cached)"

metrics = payload["metrics"]
calibration = payload.get("calibration") or {}
mine = metrics[current]
st.subheader(f"{current} on this data")
if calibration.get("line"):
    (st.info if calibration.get("power") else st.warning)(calibration["line"], icon=":material/balance:")
KIND_BOX[fidelity.verdict_kind(mine, calibration)](mine["verdict"])
# The power line is shown above; without power no metric "passes or not" (the sentence would say none did).
overall = ("" if calibration.get("power") is False
           else fidelity.overall_sentence(metrics, {**calibration, "line": ""}))
st.caption(f"{overall} {len(payload['episodes'])} episodes of {payload['dataset']['episodes']}"
           f" ({payload['skipped_short']} too short for a window or without a seed skipped), {payload['branches']:,} perturbed rollouts,"
           f" {payload['elapsed_s']:.0f} s; {origin}. {payload['policy']['description']}")

st.subheader("Fidelity table")
st.caption(f"'Beats random windows': per episode, the share of {config.controls} random windows of the critical "
           "window's length whose change of the return it exceeds (ties count half), mean over episodes [95% "
           "bootstrap interval]; 50% is chance. The last two rows are the calibration: a faithful reference and a "
           "random importance, tested the same way. StateMask's score log(l/L) − log(|R′ − R| / R_range) is shown "
           "by its median (lower is better), beside the share of critical windows that changed nothing.")
rows = fidelity.table_records(metrics, calibration)
rows = sorted(rows, key=lambda r: r["metric"] != current)
st.dataframe(pd.DataFrame(rows), hide_index=True, key="fid_table", height=36 * (len(rows) + 1) + 4, column_config={
    "metric": st.column_config.TextColumn("metric", width="medium", pinned=True),
    "window length": st.column_config.NumberColumn("window length", format="%.1f", help="mean steps"),
    "deletion area vs position-matched": st.column_config.TextColumn(
        help="area between the deletion curves (metric order minus random steps at the same positions in the"
             " episode); positive: the metric's top steps matter more than their position alone explains"),
    "deletion area vs random": st.column_config.TextColumn(
        help="the same against steps drawn anywhere; early steps move the return more, so read the other one"),
    "chance": st.column_config.TextColumn(help="expected successes among k random episodes: k × success rate"),
    "oracle": st.column_config.TextColumn(help="successes among the k best episodes (by return; by length where"
                                               " shorter is better)"),
})

curves = pd.DataFrame(fidelity.deletion_records(metrics))
if len(curves):
    st.subheader("Deletion curves")
    st.caption("Make the agent act otherwise at the top 0, 5, 10, 20, 40% of an episode's steps by importance "
               "(blue), at as many random steps at the same positions in the episode (orange), or at as many steps "
               "drawn anywhere (grey); let the policy play on; the mean return drop as a share of the dataset's "
               "return range, with its 95% interval. A faithful metric's curve lies above the orange one. Below "
               "zero the return rose: the policy that plays on can be better than the one that played the episode.")
    color = alt.Color("order:N", title=None, legend=alt.Legend(orient="bottom"),
                      scale=alt.Scale(domain=["by importance", "position-matched", "random"],
                                      range=["#1f77b4", "#ff7f0e", "#7f7f7f"]))
    x = alt.X("share:Q", title="share of steps randomized", axis=alt.Axis(format="%"))
    band = alt.Chart().mark_area(opacity=0.2).encode(x=x, y=alt.Y("low:Q", title="return drop / range"),
                                                     y2="high:Q", color=color)
    line = alt.Chart().mark_line(point=True).encode(
        x=x, y="drop:Q", color=color,
        tooltip=["metric", "order", alt.Tooltip("share:Q", format=".0%"), alt.Tooltip("drop:Q", format=".3f"),
                 alt.Tooltip("low:Q", format=".3f"), alt.Tooltip("high:Q", format=".3f")])
    chart = alt.layer(band, line, data=curves).properties(width=170, height=130).facet(
        facet=alt.Facet("metric:N", title=None, sort=chosen), columns=4)
    st.altair_chart(chart, width="content")

worse = pd.DataFrame(fidelity.worse_rate_records(metrics))
if len(worse):
    st.subheader("Counterfactual worse-rate")
    st.caption(f"Every other action, once, at the top-{config.top_m} critical steps of the top-{config.top_k} "
               "trajectories: the share of branches that end worse than the agent's own action played on from the same"
               " step (the null branch; one rollout each, near-ties count as equal), against random steps of the "
               "same trajectories and the critical steps of random trajectories (95% Wilson intervals).")
    order = list(fidelity.CONDITION_LABELS[c] for c in fidelity.WORSE_CONDITIONS)
    ccolor = alt.Color("condition:N", title=None, sort=order, legend=alt.Legend(orient="bottom", labelLimit=320),
                       scale=alt.Scale(domain=order, range=["#1f77b4", "#aec7e8", "#c7c7c7"]))
    y = alt.Y("condition:N", title=None, sort=order, axis=None)
    bars = alt.Chart().mark_bar().encode(
        x=alt.X("share:Q", title="share of branches that end worse", axis=alt.Axis(format="%")), y=y, color=ccolor,
        tooltip=["metric", "condition", alt.Tooltip("share:Q", format=".0%"), alt.Tooltip("low:Q", format=".0%"),
                 alt.Tooltip("high:Q", format=".0%"), "branches"])
    rules = alt.Chart().mark_rule(color="black").encode(x="low:Q", x2="high:Q", y=y)
    chart = alt.layer(bars, rules, data=worse).properties(width=560, height=42).facet(
        row=alt.Row("metric:N", sort=chosen, title=None,
                    header=alt.Header(labelAngle=0, labelAlign="left", labelOrient="left")), spacing=6)
    st.altair_chart(chart, width="content")

st.download_button("Fidelity results (JSON)", to_json_bytes(payload), file_name=f"fidelity-{ctx.spec.id}.json",
                   mime="application/json", key="fid_download", icon=":material/download:")
with st.expander("How this is measured"):
    st.markdown(
        f"- **Critical window**: the top {config.frac:g} of an episode's steps by I(s,a), and among them the longest "
        "run of consecutive steps [t0, t1]. From the exact state at t0 its actions are replaced by others (at each "
        "step one of the actions the agent did not take, seeded per episode, the same draws for every window of the "
        "episode); then the policy plays on, deterministic, to the end.\n"
        f"- **Controls**, same length: {config.controls} windows at random positions, and the window of lowest total "
        "importance. The verdict rests on the share of random windows the critical window beats, per episode, "
        "averaged over episodes.\n"
        "- **Calibration**: a faithful reference (the counterfactual ΔQ: each action forced at each step, the policy "
        f"playing on for {config.reference_horizon} steps) and a random importance go through the same test. If the "
        "reference does not clear 50% or random does, the page says the test has no power here and gives no "
        "verdict.\n"
        "- **Deletion curve**: one branch from the first randomized step, every randomized step forced; the control "
        "to read draws as many steps within the same tenths of the episode.\n"
        "- **Ranking**: successes among the metric's top-k against chance (k × the success rate) and the oracle.\n"
        "- Every perturbed rollout can be replayed: `xrl fidelity ... --out records.parquet` writes each one with "
        "its window, forced actions, seeds and outcome.")
