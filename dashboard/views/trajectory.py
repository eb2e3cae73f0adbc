"""One trajectory: the importance timeline (dQ, R, I per step), critical states, and the frame at a step."""

from __future__ import annotations

import streamlit as st

from dashboard import state
from xrl_core import charts
from xrl_core import explain

st.title("One trajectory")
ctx = state.load_context()
episode = state.episode_picker(ctx, key="traj_episode")
traj = ctx.trajectory(episode)
steps = ctx.score_of(episode)
row = next(r for r in ctx.rows if r["episode_id"] == episode)

cols = st.columns(6)
cols[0].metric("Rank", row["rank"])
cols[1].metric("I_tau", f"{row['importance']:.4g}")
cols[2].metric("Return", f"{row['return']:.1f}")
cols[3].metric("Length", row["length"])
cols[4].metric("Outcome", row["outcome"])
cols[5].metric("Recorded", "frozen" if row["collected_at_timestep"] < 0 else f"t={row['collected_at_timestep'] / 1000:.0f}k",
               help="the training timestep at which the episode started")

m = st.slider("Critical states to mark", 1, min(20, max(1, traj.length)), min(5, traj.length), key="traj_critical_m",
              help="The steps with the highest I(s,a).")
critical = explain.critical_steps(steps, m)
records = explain.step_records(traj, steps, ctx.spec, critical)

if st.session_state.get("traj_step", 0) > traj.length:
    st.session_state.pop("traj_step", None)
event = st.altair_chart(charts.importance_timeline(records, critical, st.session_state.get("traj_step")),
                        width="content", on_select="rerun", key=f"traj_chart_{episode}", selection_mode="step_pick")
picked = (event.selection.get("step_pick") or []) if event is not None else []
if picked and picked[0].get("step") is not None:
    clicked = int(picked[0]["step"])
    # Apply a click once: the chart keeps reporting its selection on every rerun.
    if st.session_state.get("_traj_clicked") != (episode, clicked):
        st.session_state["_traj_clicked"] = (episode, clicked)
        st.session_state["traj_step"] = clicked
        st.rerun()  # redraw the chart with the new step marked
st.caption("Orange: critical states (most important first in the list below). Click the I row to jump to a step.")

initial = {} if "traj_step" in st.session_state else {"value": critical[0] if critical else 0}
step = st.slider("Step", 0, traj.length, key="traj_step", help=f"0..{traj.length}; step {traj.length} is the final state.",
                 **initial)
left, right = st.columns([3, 2])
with left:
    from xrl_core.render import frame_png

    with state.user_errors(stop=False):
        st.image(str(frame_png(ctx.spec.id, traj, step, scale=0.8)), caption=f"Episode {episode}, step {step}")
with right:
    if step < traj.length:
        r = records[step]
        tag = f" · critical #{r['critical_rank']}" if r["critical_rank"] else ""
        st.markdown(f"**Step {step}{tag}**  \nThe agent chose **{r['action']}**; reward {r['reward']:+.2f}, "
                    f"return so far {r['return_so_far']:.1f}.")
        st.markdown(f"V(s) = {r['value']:.3f} · ΔQ = {r['delta_q']:.4g} · R = {r['radical']:.4g} · "
                    f"**I = {r['importance']:.4g}**")
        st.dataframe([{"action": name, "Q(s,a)": float(steps.inputs.q_t[step, k]),
                       "pi(a|s)": float(steps.inputs.probs_t[step, k])}
                      for k, name in enumerate(ctx.spec.action_names)], hide_index=True,
                     column_config={"Q(s,a)": st.column_config.NumberColumn(format="%.3f"),
                                    "pi(a|s)": st.column_config.ProgressColumn(min_value=0.0, max_value=1.0,
                                                                               format="%.2f")})
    else:
        st.markdown(f"**Final state** · the episode ended **{row['outcome']}** with return {row['return']:.1f}.")
    st.page_link(state.PAGES["counterfactuals"], label="Branch from here on the Counterfactuals page",
                 icon=":material/call_split:")

st.markdown("**Critical states**")
st.dataframe([records[t] for t in critical], hide_index=True, column_order=(
    "critical_rank", "step", "action", "reward", "value", "delta_q", "radical", "importance"))
with st.expander("Filmstrip of the critical states"):
    from xrl_core.render import filmstrip

    with state.user_errors(stop=False):
        st.image(str(filmstrip(ctx.spec.id, traj, sorted(critical),
                               importance=[steps.importance[t] for t in sorted(critical)], scale=0.35)))
with st.expander("Every step"):
    st.dataframe(records, hide_index=True)
