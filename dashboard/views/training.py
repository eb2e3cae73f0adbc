"""Across training: every recorded episode against the training step it began at, and one moment replayed
by a strip of training checkpoints (xrl_core.explain.drift), side by side."""

from __future__ import annotations

import streamlit as st

from dashboard import cf_view, context, messages, selection
from xrl_core.explain import charts, ui_records

MAX_PANELS = 8  # checkpoints in one video strip: more panels are too small to read
DEFAULT_PANELS = 5

st.title("Across training")
ctx = context.load_context()
if not ctx.dataset.has_checkpoints:
    st.info("This dataset names no training checkpoints, so there is no training to look across: record data with"
            " `xrl train` (it saves the weights that played each episode), or choose a bundled dataset recorded"
            " during training.")
    st.stop()

episode = context.episode_picker(ctx, key="training_episode")
traj = ctx.trajectory(episode)
colors = {o: "#{:02x}{:02x}{:02x}".format(*ctx.spec.outcome_color(o)) for o in sorted({r["outcome"] for r in ctx.rows})}
st.markdown("Each point is a recorded episode: its return against the training step it began at. **Click a point**"
            " to look at that episode; the ringed one is the episode chosen.")
event = st.altair_chart(charts.training_returns(ctx.rows, episode, colors), on_select="rerun",
                        selection_mode="episode_pick", key=f"training_scatter_{episode}")
picked = (event.selection.get("episode_pick") or []) if event is not None else []
if picked and picked[0].get("episode_id") is not None and int(picked[0]["episode_id"]) != episode:
    selection.set_chosen_episode(int(picked[0]["episode_id"]))
    st.rerun()

steps = ctx.score_of(episode)
step = selection.chosen_step(traj.length - 1)
if step is None:
    step = ui_records.critical_steps(steps, 1)[0]
if st.session_state.get("training_step", 0) > traj.length - 1:  # kept from a longer episode
    st.session_state.pop("training_step")
step = st.number_input("Moment (step)", 0, traj.length - 1, int(step), key="training_step",
                       help="The step to replay; by default the episode's most critical step under the metric.")

from xrl_core.counterfactuals.policies import resolve_policy_source  # noqa: E402  (the agent is loaded by now)

with messages.user_errors():
    store = resolve_policy_source(ctx.agent, ctx.dataset, "episode").store
ids = store.ids
spread = [ids[round(i * (len(ids) - 1) / max(DEFAULT_PANELS - 1, 1))] for i in range(min(DEFAULT_PANELS, len(ids)))]
chosen_ids = st.multiselect(
    "Checkpoints to ask", ids, default=sorted(set(spread)), max_selections=MAX_PANELS - 1, key="training_checkpoints",
    format_func=lambda i: f"checkpoint {i} (training step {store.timestep(i):,})",
    help="Each plays on from the exact state of the moment; the final agent is always asked last.")

key = ("drift", ctx.agent_key, ctx.dataset_key, int(episode), int(step), tuple(sorted(chosen_ids)))
result = st.session_state.get("training_drift", {}).get(key)
if st.button("Replay this moment with these checkpoints", type="primary", key="training_run",
             disabled=not chosen_ids) and result is None:
    from xrl_core.explain.drift import drift, drift_video

    with st.status("Every checkpoint plays on from the moment…", expanded=True) as status:
        on_rollout, on_frame = cf_view.rollout_and_video_bars()
        with messages.user_errors(where=st):
            result = drift(ctx.agent, ctx.dataset, traj, int(step), list(chosen_ids), progress=on_rollout)
            video = drift_video(result, traj, progress=on_frame)
        status.update(label=f"Replayed by {len(result.rows)} policies in {result.elapsed_s:.1f} s", state="complete",
                      expanded=False)
    result = (result, str(video))
    st.session_state["training_drift"] = {key: result}
elif result is None:
    st.caption("Press the button to replay the moment: each checkpoint plays every action and its own choice to"
               " the end of the episode (its mode, so each figure is one rollout).")

if result is not None:
    result, video = result
    st.success(result.sentence)
    cf_view.play_video(video, "WEBVTT\n\n")
    cf_view.autoplay_fallback()
    st.caption("First panel: the original episode; then each policy playing on from the moment by its own choice"
               " (its mode), in training order, the final agent last.")
    names = ctx.spec.action_names
    table = [{"policy": r.policy, "training step": r.training_step, "chooses": r.action_name,
              "probability": round(r.probability, 3), "return": round(r.ret, 1), "ending": r.outcome,
              **{f"Q {names[k]}": round(q, 1) for k, q in enumerate(r.q)}} for r in result.rows]
    st.dataframe(table, hide_index=True, width="stretch",
                 column_config={"policy": st.column_config.TextColumn(pinned=True)})
    st.caption("Q of an action: the return from the moment with that action forced, then the policy's mode to the"
               " episode's end (no critic). Return: the whole episode along the policy's own continuation.")

from dashboard import agreement_view  # noqa: E402

agreement_view.show(ctx, chosen_ids)
