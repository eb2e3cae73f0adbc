"""One trajectory: the importance timeline (dQ, R, I per step), critical states, and the frame at a step."""

from __future__ import annotations

import streamlit as st

from dashboard import context, glossary, messages, pages, selection
from dashboard.timeline import clickable_timeline
from xrl_core.explain import ui_records

# Seek the page's episode video to the chosen step's frame once it can play (re-run with every new step).
SEEK_SCRIPT = """<script>
(function () {
  const t = SECONDS;
  const seek = (v) => { v.currentTime = t; const p = v.play(); if (p) p.catch(() => {}); };
  const find = (tries) => {
    const v = document.querySelector("video");  // the page's only video
    if (!v) { if (tries > 0) setTimeout(() => find(tries - 1), 100); return; }
    if (v.readyState >= 1) seek(v); else v.addEventListener("loadedmetadata", () => seek(v), {once: true});
  };
  find(50);
})();
</script>"""

st.title("One trajectory")
# The paper's pick is drawn from its stored Q, V and pi (no agent, no pass over the dataset); another episode loads
# the agent and the scores (context.EpisodeContext), which warm up in the background meanwhile (end of the page).
ctx = context.load_episode_context()
episode = context.episode_picker(ctx, key="traj_episode")
traj = ctx.trajectory(episode)
steps = ctx.score_of(episode)
row = next(r for r in ctx.rows if r["episode_id"] == episode)

# The outcome gets two shares: in a sixth of the page a metric cuts "goal reached" (Acrobot) to "goal re…".
cols = st.columns([1, 1, 1, 1, 2, 1])
cols[0].metric("Rank", row["rank"], help="1 = the most important trajectory (highest I_tau)")
cols[1].metric("I_tau", ui_records.fmt_score(row["importance"]), help=glossary.I_TAU)
cols[2].metric("Return", f"{row['return']:.1f}")
cols[3].metric("Length", row["length"])
cols[4].metric("Outcome", row["outcome"])
cols[5].metric("Recorded", "final" if row["collected_at_timestep"] < 0 else f"t={row['collected_at_timestep'] / 1000:.0f}k",
               help="the training timestep at which the episode started, or the final agent for an episode played after training")

most = min(20, max(1, traj.length))
if st.session_state.get("traj_critical_m", 1) > most:  # kept from a longer episode
    st.session_state["traj_critical_m"] = most
m = st.slider("Critical states to mark", 1, most, min(5, traj.length), key="traj_critical_m",
              help="The steps with the highest I(s,a). " + glossary.I)
critical = ui_records.critical_steps(steps, m)
records = ui_records.step_records(traj, steps, ctx.spec, critical)

step = selection.chosen_step(traj.length)
if step is None:
    step = critical[0] if critical else 0
clicked = clickable_timeline(records, critical, step, key=f"traj_chart_{episode}")
if clicked is not None:
    selection.set_chosen_step(clicked)
    st.rerun()  # redraw the chart with the new step marked

st.session_state["traj_step"] = step  # the shared step: set on this page, on Counterfactuals or by a link
step = st.slider("Step", 0, traj.length, key="traj_step", help=f"0..{traj.length}; step {traj.length} is the final state.",
                 on_change=lambda: selection.set_chosen_step(st.session_state["traj_step"]))


def _step_by(delta: int, length: int) -> None:
    selection.set_chosen_step(min(max(int(st.session_state["traj_step"]) + delta, 0), length))


back, forward, keys = st.columns([1, 1, 3], vertical_alignment="center")
back.button("Previous step", icon=":material/chevron_left:", key="traj_prev", shortcut="Left", on_click=_step_by,
            args=(-1, traj.length), disabled=step <= 0, width="stretch")
forward.button("Next step", icon=":material/chevron_right:", key="traj_next", shortcut="Right", on_click=_step_by,
               args=(1, traj.length), disabled=step >= traj.length, width="stretch")
keys.caption("The ← and → keys step through the episode; a click on the chart jumps to a step.")
# A continuous env's grid points have long names ("main engine off, left booster [+0,-1]"): at 2/5 of the
# page the Q and π table cut its π column off, so the frame gets half.
left, right = st.columns([1, 1] if ctx.spec.is_continuous else [3, 2])
with left:
    from xrl_core.render import frame_png

    with messages.user_errors(stop=False):
        st.image(str(frame_png(ctx.spec.id, traj, step, scale=0.8)), caption=f"Episode {episode}, step {step}")
    if st.toggle("Watch the episode from this step", key="traj_watch",
                 help="The recorded episode as a video, started at the chosen step: a click on the chart, the"
                      " slider or the arrow keys move it there."):
        from xrl_core.render import episode_video

        bar = st.progress(0.0, text="Rendering the episode…")

        def on_frame(done: int, total: int) -> None:
            if done == total or done % 20 == 0:
                bar.progress(min(1.0, done / max(total, 1)), text=f"Rendering the episode: frame {done} / {total}")

        with messages.user_errors(stop=False):
            video, seconds = episode_video(ctx.spec.id, traj, progress=on_frame)
            bar.empty()
            # Streamlit seeks to whole seconds (30 steps at 30 fps); the script puts the video on the step's own frame.
            st.video(str(video), format="video/mp4", start_time=int(seconds[step]), autoplay=True, muted=True)
            st.html(SEEK_SCRIPT.replace("SECONDS", f"{seconds[step]:.4f}"), unsafe_allow_javascript=True)
            st.caption(f"From step {step} ({seconds[step]:.1f} s into the episode's video).")
with right:
    if step < traj.length:
        r = records[step]
        tag = f" · critical #{r['critical_rank']}" if r["critical_rank"] else ""
        st.markdown(f"**Step {step}{tag}**  \nThe agent chose **{r['action']}**; reward {r['reward']:+.2f}, "
                    f"return so far {r['return_so_far']:.1f}.")
        st.markdown(f"V(s) = {r['value']:.3f} · ΔQ = {ui_records.fmt_score(r['delta_q'])} · R = {ui_records.fmt_score(r['radical'])} · "
                    f"**I = {ui_records.fmt_score(r['importance'])}**",
                    help=f"V(s): the agent's value of the state. {glossary.DELTA_Q} {glossary.R} {glossary.I}")
        st.dataframe([{"action": name, "Q(s,a)": float(steps.inputs.q_t[step, k]),
                       "pi(a|s)": float(steps.inputs.probs_t[step, k])}
                      for k, name in enumerate(ctx.spec.action_names)], hide_index=True,
                     column_config={"Q(s,a)": st.column_config.NumberColumn(
                                        format="%.3f", help="the estimated return of taking this action here"),
                                    "pi(a|s)": st.column_config.ProgressColumn(
                                        "π(a|s)", min_value=0.0, max_value=1.0, format="%.2f",
                                        help="the agent's probability of taking this action here")})
    else:
        st.markdown(f"**Final state** · the episode ended **{row['outcome']}** with return {row['return']:.1f}.")
    branch_step = min(step, traj.length - 1)
    st.page_link(pages.PAGES["counterfactuals"], label=f"Branch from step {branch_step} (Counterfactuals)",
                 icon=":material/call_split:", query_params=selection.link_params(episode=episode, step=branch_step))

STEP_COLUMNS = {
    "critical": st.column_config.TextColumn("critical", help="rank among the critical states; — for the others"),
    "step": st.column_config.NumberColumn("step"),
    "action": st.column_config.TextColumn("action taken"),
    "reward": st.column_config.NumberColumn("reward", format="%+.2f"),
    "return_so_far": st.column_config.NumberColumn("return so far", format="%.1f"),
    "value": st.column_config.NumberColumn("V(s)", format="%.3f", help="the agent's value of the state"),
    "delta_q": st.column_config.NumberColumn("ΔQ", format="%.4g", help=glossary.DELTA_Q),
    "radical": st.column_config.NumberColumn("R", format="%.4g", help=glossary.R),
    "importance": st.column_config.NumberColumn("I", format="%.4g", help=glossary.I),
}
table = [{**r, "critical": f"#{r['critical_rank']}" if r["critical_rank"] else "—"} for r in records]
st.markdown("**Critical states**")
st.dataframe([table[t] for t in critical], hide_index=True, column_config=STEP_COLUMNS,
             column_order=("critical", "step", "action", "reward", "value", "delta_q", "radical", "importance"))
with st.expander("Filmstrip of the critical states"):
    from xrl_core.render import filmstrip

    with messages.user_errors(stop=False):
        st.image(str(filmstrip(ctx.spec.id, traj, sorted(critical),
                               importance=[steps.importance[t] for t in sorted(critical)], scale=0.35)))
with st.expander("Every step"):
    st.dataframe(table, hide_index=True, column_config=STEP_COLUMNS, column_order=tuple(STEP_COLUMNS))

if getattr(ctx, "is_light", False):  # drawn without the agent: load it now for the next episode or page
    context.warm_up(ctx.selection)
