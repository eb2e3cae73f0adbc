"""Guided demo: the best trajectory, its most critical state and what would have happened otherwise,
in words for people who do not work on reinforcement learning.

The first screen (1280x720) holds the headline sentence, the video of the branches (playing) and one
line saying who plays them; the story, the statistics and how far the metric can be trusted follow
below and in expanders. The page shows a demo bundle (xrl_core.explain.demo): shipped with the bundled data or
stored by an earlier run or `xrl warm`, it is served without loading the agent; otherwise it is
computed here (with its progress) and stored for the next visitor."""

from __future__ import annotations

import streamlit as st

from dashboard import cf_view, context, messages, pages, selection
from dashboard.loaders import cached_dataset, cached_facts
from dashboard.messages import user_errors
from xrl_core.explain import demo, sentences
from xrl_core.envs.spec import get_env_spec

# What the Q of each built-in estimator is, in words: "the agent's own estimate" only where it is the agent's.
ESTIMATE_WORDS = {
    "native": "the agent's own estimate",
    "rollout": "what the agent itself went on to score after each choice (played out from that very moment)",
}
FITTED = "an estimate fitted on the recorded episodes"
# The tallest the video may be drawn for the whole of it to sit on a 1280x720 first screen under the title
# and the headline (browser test: tests/test_browser.py).
VIDEO_MAX_HEIGHT = 390


def _find(sel, policy: str, choice, agent_sha: str, dataset_path: str, dataset_sha: str, metadata):
    key = demo.demo_key(agent_sha, dataset_sha, demo.checkpoints_sha256(dataset_path, metadata), choice.to_dict(),
                        policy, sel.top_k)
    return key, demo.stored_demo(key)


def _build(key: str, policy: str):
    """Compute the bundle for the selection (agent, scores, branches, video), with progress; store it."""
    ctx = context.load_context()
    with st.status("Preparing the demo: playing the alternatives and rendering the video…", expanded=True) as status:
        moment = st.progress(0.0, text="Finding the decisive moment: every action played out from every step…")
        bar = st.progress(0.0, text="Playing the alternative paths to the end…")
        frames = st.progress(0.0, text="Rendering the side-by-side video…")

        def on_branch(done: int, total: int) -> None:
            bar.progress(min(1.0, done / max(total, 1)), text=f"Alternative paths played to the end: {done} / {total}")

        def on_moment(done: int, total: int) -> None:
            moment.progress(min(1.0, done / max(total, 1)), text=f"Finding the decisive moment: {done} / {total}"
                            " actions played out")

        def on_frame(done: int, total: int) -> None:
            if done == total or done % 20 == 0:
                frames.progress(min(1.0, done / max(total, 1)), text=f"Rendering the video: frame {done} / {total}")

        with messages.user_errors(where=st):
            payload, video = demo.build_demo(ctx.agent, ctx.dataset, ctx.choice, policy, ctx.selection.top_k,
                                             scorer=ctx.scorer, scores=ctx.scores, progress=on_branch,
                                             render_progress=on_frame, moment_progress=on_moment)
        status.update(label="Demo ready", state="complete", expanded=False)
    if demo.cache_enabled():
        entry = demo.write_demo(key, payload, video)
        stored = demo.stored_demo(key)
        if stored is not None:
            return stored
        entry.unlink(missing_ok=True)
    return {**payload, "video_sha256": None}, video


st.title("Why this path and not another?")
sel = selection.selection()
context.require_own_data(sel)
with user_errors():
    choice, agent_path, agent_sha, dataset_path, dataset_sha = context.selection_files(sel)
    facts = cached_facts(dataset_path, sel.env_id, dataset_sha)
spec = get_env_spec(sel.env_id)

# The page's order on screen; filled below in the order the work allows.
headline = st.empty()
working = st.empty()  # the progress of a first run, cleared when the video is ready
video_col, who_col = st.columns([7, 3])
story = st.container()
details = st.container()

with details:
    with st.expander("Who plays the alternatives"):
        policy = cf_view.policy_radio(bool((facts.metadata or {}).get("checkpoints")))
key, found = _find(sel, policy, choice, agent_sha, dataset_path, dataset_sha, facts.metadata)
if found is None:
    with working.container():
        found = _build(key, policy)
    working.empty()
payload, video = found
result = demo.result_of(payload)
step = int(payload["critical_step"])

with video_col:
    height, width = payload["video_size"]
    cf_view.play_video(str(video), payload["subtitles"], min(VIDEO_MAX_HEIGHT * width // height, 640))
    cf_view.autoplay_fallback()
    with st.expander("About this video"):
        st.caption(f"First panel: the original episode (what happened); then the agent's own action at step {step}"
                   " played on by the same policy (the null branch, what the verdict compares with); then one panel"
                   f" per alternative action forced at step {step}"
                   + (" (each panel the first of its sampled continuations)" if payload["stochastic"] else "")
                   + ". Each panel shows the step, the return so far and, at the end, how it ended.")

headline.info(sentences.decisive_headline(result, spec, step), icon=":material/lightbulb:")
played = (result.played_by or {}).get("kind")
continuing = {"episode": "the agent as it was when it played this episode",
              "final": "the fully trained agent"}.get(played, "the loaded agent")
who_col.markdown(
    f":material/smart_toy: Each panel forces one choice at step {step}; then {continuing} plays on by"
    + (f" itself, {payload['samples']} times per choice (it picks its actions by chance)." if payload["stochastic"]
       else " itself.") + " The second panel is its own choice played on the same way: the yardstick.")
chosen_by = payload["moment"]
if chosen_by["rule"] == "counterfactual":
    who_col.caption(f"No measure of \"decisive\" passed its fidelity test on this data, so this is the moment the"
                    f" played-out choices single out (step {step}), not the one {payload['metric']} points at"
                    f" (step {chosen_by['metric_step']}).")

with story:
    st.markdown(f"**1. The task.** In *{spec.id}*, {sentences.env_story(spec.id)} An AI agent learned this task by "
                "trial and error; we recorded its attempts (episodes).")
    st.markdown("**2. The episode we look at.** " + " ".join(
        sentences.pick_story(payload["pick"], payload["report"], payload["n_episodes"], payload["top_k"],
                             payload["metric"], spec)))
    estimate = ESTIMATE_WORDS.get(payload["q_estimator"], FITTED)
    chosen = payload["chosen_action"]
    if chosen_by["rule"] == "counterfactual":
        st.markdown(
            f"**3. Its most decisive moment** is step **{step}** of {payload['length']}. We went back to every step,"
            f" made the agent take each possible action there and let it play on by itself for"
            f" {chosen_by['horizon']} steps: at step {step} the outcomes of the different choices lay furthest apart."
            f" It chose **{chosen}**. (The {payload['metric']} metric, {estimate} weighed as described below, points"
            f" at step {chosen_by['metric_step']}; but on this data no measure of \"decisive\" passed its fidelity"
            " test, while these played-out choices are evidence in themselves.)")
    else:
        st.markdown(f"**3. Its most critical moment** is step **{step}** of {payload['length']}. There, {estimate}"
                    f" of how well things would go depended most on what it did next. It chose **{chosen}**. On this"
                    f" data {payload['metric']} passed its fidelity test.")
    img, text = st.columns([2, 3])
    with img:
        from xrl_core.render import frame_png

        with messages.user_errors(stop=False):
            traj = cached_dataset(dataset_path, sel.env_id, dataset_sha).by_id(payload["episode_id"])
            st.image(str(frame_png(spec.id, traj, step, scale=0.75)),
                     caption=f"Step {step}, the moment before the agent chose \"{chosen}\".")
    with text:
        st.markdown(
            "How we measure *critical*: at every step we look at how good each possible action would be. "
            "Where the best and the worst choice differ a lot, the decision matters. "
            + sentences.radical_story(choice.metric.name, f"**{payload['metric']}**"))
    st.markdown(f"**4. What would have happened otherwise.** We went back to exactly that moment, made the agent take"
                f" each of the other {spec.n_actions - 1} actions, and let it carry on by itself. We did the same with"
                " the action it really took, as the yardstick: the agent playing on from its own choice does not"
                " always redo what the recording shows"
                + (f", since it picks its actions by chance, so each choice was played on {payload['samples']} times"
                   " and only differences clear of that chance count." if payload["stochastic"] else "."))
    for sentence in sentences.what_if_sentences(result, spec, step):
        st.markdown(f"- {sentence}")
    st.markdown(f"In reality it **{sentences.ended(result.original['outcome'])}** ({result.original['length']} steps,"
                f" a score of {result.original['return']:.0f}).")
    (st.success if result.summary["better"] == 0 else st.warning)(result.verdict)

with details:
    with st.expander(f"How far can {payload['metric']}'s \"decisive\" be trusted here?"):
        trust = payload.get("trust")
        if trust is not None:
            st.markdown(f"Its critical steps randomized, against random ones: {trust['verdict']}")
        else:
            st.markdown(f"How far to trust **{payload['metric']}** on this data has not been measured yet; the *Can I"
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
selection.set_chosen_episode(int(payload["episode_id"]))
