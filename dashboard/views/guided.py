"""Guided demo: the best trajectory, its most critical state and what would have happened otherwise,
in words for people who do not work on reinforcement learning.

The first screen (1280x720) holds the headline sentence, the video of the branches (playing) and one
line saying who plays them; the story, the statistics and how far the metric can be trusted follow
below and in expanders."""

from __future__ import annotations

import streamlit as st

from dashboard import cf_view, context, messages, pages, selection
from xrl_core import sentences, ui_records
from xrl_core.counterfactuals import CounterfactualConfig
from xrl_core.fidelity import known_fidelity

# What the Q of each built-in estimator is, in words: "the agent's own estimate" only where it is the agent's.
ESTIMATE_WORDS = {
    "native": "the agent's own estimate",
    "rollout": "what the agent itself went on to score after each choice (played out from that very moment)",
}
FITTED = "an estimate fitted on the recorded episodes"

st.title("Why this path and not another?")
ctx = context.load_context()
spec = ctx.spec
pick = ctx.pick
traj = ctx.trajectory(pick["episode_id"])
steps = ctx.score_of(traj.episode_id)
critical_step = ui_records.critical_steps(steps, 1)[0]
step_rows = ui_records.step_records(traj, steps, spec, [critical_step])
chosen_action = step_rows[critical_step]["action"]
report = ui_records.top_k_report(spec, ctx.rows, ctx.selection.top_k)

# The page's order on screen; filled below in the order the work allows.
headline = st.empty()
working = st.empty()  # the progress of a first run, cleared when the video is ready
video_col, who_col = st.columns([7, 3])
story = st.container()
details = st.container()

with details:
    with st.expander("Who plays the alternatives"):
        policy = cf_view.policy_choice(ctx)
config = CounterfactualConfig(branch_steps=(critical_step,))
resolved = config.resolved(traj)
key = cf_view.run_key(ctx, traj.episode_id, config, policy)
entry = cf_view.stored(key)
if entry is None:
    with working.container():
        entry = cf_view.generate(ctx, traj, config, critical_step, policy)
    working.empty()
result = entry.result
with video_col:
    cf_view.show_video(ctx, traj, entry, "guided_video_step", compact=True, width="stretch")
    cf_view.autoplay_fallback()

headline.info(sentences.decisive_headline(result, spec, critical_step), icon=":material/lightbulb:")
played = (result.played_by or {}).get("kind")
continuing = {"episode": "the agent as it was when it played this episode",
              "final": "the fully trained agent"}.get(played, "the loaded agent")
who_col.markdown(
    f":material/smart_toy: Each panel forces one choice at step {critical_step}; then {continuing} plays on by"
    + (f" itself, {resolved.samples} times per choice (it picks its actions by chance)." if resolved.stochastic
       else " itself.") + " The second panel is its own choice played on the same way: the yardstick.")

with story:
    st.markdown(f"**1. The task.** In *{spec.id}*, {sentences.env_story(spec.id)} An AI agent learned this task by "
                "trial and error; we recorded its attempts (episodes).")
    st.markdown("**2. The episode we look at.** " + " ".join(
        sentences.pick_story(pick, report, len(ctx.dataset), ctx.selection.top_k, ctx.choice.label, spec)))
    estimate = ESTIMATE_WORDS.get(ctx.choice.q_estimator, FITTED)
    st.markdown(f"**3. Its most critical moment** is step **{critical_step}** of {traj.length}. There, {estimate} of"
                f" how well things would go depended most on what it did next. It chose **{chosen_action}**.")
    img, text = st.columns([2, 3])
    with img:
        from xrl_core.render import frame_png

        with messages.user_errors(stop=False):
            st.image(str(frame_png(spec.id, traj, critical_step, scale=0.75)),
                     caption=f"Step {critical_step}, the moment before the agent chose \"{chosen_action}\".")
    with text:
        st.markdown(
            "How we measure *critical*: at every step we look at how good each possible action would be. "
            "Where the best and the worst choice differ a lot, the decision matters. "
            + sentences.radical_story(ctx.choice.metric.name, f"**{ctx.choice.label}**"))
    st.markdown(f"**4. What would have happened otherwise.** We went back to exactly that moment, made the agent take"
                f" each of the other {spec.n_actions - 1} actions, and let it carry on by itself. We did the same with"
                " the action it really took, as the yardstick: the agent playing on from its own choice does not"
                " always redo what the recording shows"
                + (f", since it picks its actions by chance, so each choice was played on {resolved.samples} times"
                   " and only differences clear of that chance count." if resolved.stochastic else "."))
    for sentence in sentences.what_if_sentences(result, spec, critical_step):
        st.markdown(f"- {sentence}")
    st.markdown(f"In reality it **{sentences.ended(result.original['outcome'])}** ({result.original['length']} steps,"
                f" a score of {result.original['return']:.0f}).")
    (st.success if result.summary["better"] == 0 else st.warning)(result.verdict)

with details:
    with st.expander(f"How far can {ctx.choice.label}'s \"decisive\" be trusted here?"):
        trust = known_fidelity(ctx.agent_key, ctx.dataset, ctx.choice.label, policy, ctx.choice.q_estimator,
                               ctx.choice.q_params_dict, ctx.selection.top_k)
        if trust is not None:
            st.markdown(f"Its critical steps randomized, against random ones: {trust['verdict']}")
        else:
            st.markdown(f"How far to trust **{ctx.choice.label}** on this data has not been measured yet; the *Can I"
                        " trust this metric?* page measures it.")
        st.page_link(pages.PAGES["fidelity"], label="Can I trust this metric?", icon=":material/verified:")
    with st.expander("Who played the branches, exactly"):
        st.markdown((result.played_by or {}).get("description", "") or "The loaded agent.")

st.divider()
st.markdown("Go further:")
links = st.columns(3)
links[0].page_link(pages.PAGES["counterfactuals"], label="Try other moments", icon=":material/call_split:")
links[1].page_link(pages.PAGES["trajectory"], label="See every step's importance", icon=":material/timeline:")
links[2].page_link(pages.PAGES["compare"], label="Why this metric?", icon=":material/table_chart:")
selection.set_chosen_episode(traj.episode_id)
