"""Running and showing counterfactuals: shared by the Counterfactuals page and the guided demo."""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import streamlit as st

from dashboard import context, glossary, messages, selection
from xrl_core.explain import charts, ui_records
from xrl_core.counterfactuals.records import (
    CounterfactualConfig,
    CounterfactualResult,
    step_statistics,
)
from xrl_core.explain.report_html import (
    CUE_STYLE,  # one caption style for the app and the report
)
from xrl_core.counterfactuals.records import null_record
from xrl_core.data.shipped import take_problems
from xrl_core.explain.fidelity import known_fidelity
from xrl_core.explain.pipeline import explain as explain_pipeline
from xrl_core.explain.report_html import report_content, report_html, reproduce_commands
from xrl_core.render import counterfactual_subtitles, counterfactual_video

VIDEO_WIDTH = 760  # px; the grid video is about 620 px wide, so it is shown near its own size


@dataclass
class CFEntry:
    """A finished run kept in the session: the result and the videos rendered for it, by branch step."""

    key: str
    episode_id: int
    focus_step: int
    result: CounterfactualResult
    videos: dict[int, str] = field(default_factory=dict)
    elapsed_s: float = 0.0


POLICY_LABELS = {"episode": "the policy that played the episode", "final": "the final agent"}
POLICY_HELP = ("A counterfactual asks: had this agent acted otherwise here, would it have done better? For an episode"
               " recorded during training, 'this agent' is the training checkpoint that played it. The final agent"
               " answers another question: how much better the agent has become since.")


def policy_choice(ctx: context.Context) -> str:
    """The toggle of who plays the branches (shared by every page that branches, through its key)."""
    return policy_radio(ctx.dataset.has_checkpoints)


def run_key(ctx: context.Context, episode_id: int, config: CounterfactualConfig, policy: str = "final") -> str:
    return json.dumps([ctx.agent_key, ctx.dataset_key, int(episode_id), config.to_dict(), ctx.choice_json, policy],
                      sort_keys=True)


def stored(key: str) -> CFEntry | None:
    return st.session_state.get("cf_results", {}).get(key)


def store(entry: CFEntry) -> None:
    results = dict(st.session_state.get("cf_results", {}))
    results[entry.key] = entry
    # Keep the session small: the last few runs only.
    while len(results) > 6:
        results.pop(next(iter(results)))
    st.session_state["cf_results"] = results
    st.session_state["cf_last"] = entry.key


def last_entry() -> CFEntry | None:
    key = st.session_state.get("cf_last")
    return stored(key) if key else None


def generate(ctx: context.Context, traj, config: CounterfactualConfig, focus_step: int, policy: str = "final") -> CFEntry:
    """Play the branches (with a progress bar), then render the video at ``focus_step``.

    Goes through :func:`xrl_core.explain.pipeline.explain`, as ``xrl explain`` does, so both share one disk cache.
    """
    started = time.perf_counter()
    with st.status("Generating counterfactuals…", expanded=True) as status:
        bar = st.progress(0.0, text="Playing the alternative paths to the end…")

        def on_branch(done: int, total: int) -> None:
            bar.progress(min(1.0, done / max(total, 1)), text=f"Alternative paths played to the end: {done} / {total}")

        with messages.user_errors(where=st):
            source = context.policy_source(ctx, policy)
            result = explain_pipeline(ctx.scorer, ctx.choice.metric, episode_id=traj.episode_id, config=config,
                                      top_k=ctx.selection.top_k, scores=ctx.scores, progress=on_branch,
                                      policy=source).result
        bar.progress(1.0, text=f"{len(result.branches)} alternative paths played to the end")
        if focus_step not in result.branch_steps:
            focus_step = result.branch_steps[0]
        entry = CFEntry(run_key(ctx, traj.episode_id, config, policy), traj.episode_id, focus_step, result)
        render_video(ctx, traj, entry, focus_step)
        entry.elapsed_s = time.perf_counter() - started
        status.update(label=f"Counterfactuals and video ready in {entry.elapsed_s:.1f} s", state="complete",
                      expanded=False)
    store(entry)
    return entry


def render_video(ctx: context.Context, traj, entry: CFEntry, step: int) -> str:
    """The side-by-side MP4 of the original and its branches from ``step`` (cached on disk by content)."""
    if step in entry.videos and Path(entry.videos[step]).exists():
        return entry.videos[step]

    bar = st.progress(0.0, text="Rendering the side-by-side video…")

    def on_frame(done: int, total: int) -> None:
        if done == total or done % 20 == 0:
            bar.progress(min(1.0, done / max(total, 1)), text=f"Rendering the side-by-side video: frame {done} / {total}")

    with messages.user_errors(where=st):
        path = counterfactual_video(entry.result, traj, step, progress=on_frame)
    bar.progress(1.0, text="Video ready")
    entry.videos[step] = str(path)
    return str(path)


def play_video(path: str, subtitles: str, width: int | str = "stretch") -> None:
    """The MP4 with its subtitles (step, action, importance), autoplaying muted in a loop."""
    # Browsers draw captions large enough to hide a row of panels; one small line fits the footer strip.
    st.markdown(f"<style>{CUE_STYLE}</style>", unsafe_allow_html=True)
    st.video(str(path), format="video/mp4", width=width, autoplay=True, muted=True, loop=True,
             subtitles={"Step, action, importance": subtitles.encode()})


def policy_radio(has_checkpoints: bool) -> str:
    """:func:`policy_choice` where only whether the dataset names checkpoints is known (no dataset loaded)."""
    if not has_checkpoints:
        st.caption(":material/smart_toy: Branches are played by the loaded agent: this dataset names no training"
                   " checkpoints.")
        return "final"
    return st.radio("Branches played by", list(POLICY_LABELS), format_func=POLICY_LABELS.get, horizontal=True,
                    key="branch_policy", help=POLICY_HELP)


def show_video(ctx: context.Context, traj, entry: CFEntry, key: str, compact: bool = False,
               width: int | str | None = None) -> None:
    """The side-by-side video of the branches at the entry's step, its caption and the report download.
    ``compact`` (the guided demo): no "played by" line (the page says it in words) and the caption and the
    download in an expander, so the video sits on the first screen; ``width`` overrides the default."""
    steps = entry.result.branch_steps
    step = entry.focus_step
    if len(steps) > 1:
        step = st.selectbox("Video of the branches from step", steps, index=steps.index(entry.focus_step), key=key,
                            help="Each branch step has its own side-by-side video; it is rendered when first shown.")
    path = render_video(ctx, traj, entry, step)
    played_by = entry.result.played_by or {}
    if played_by.get("short") and not compact:
        st.markdown(f":material/smart_toy: **Branches played by {played_by['short']}**")

    subtitles = counterfactual_subtitles(entry.result, traj, step, ctx.score_of(traj.episode_id).importance)
    # Nine panels (continuous actions) are too small at the default width: give them the page's.
    if width is None:
        width = VIDEO_WIDTH if len(entry.result.branches_at(step)) <= 3 else "stretch"
    play_video(path, subtitles, width)
    sampled = entry.result.summary.get("rule") == "interval"
    box = st.expander("About this video") if compact else st.container()
    with box:
        _video_notes(ctx, traj, entry, step, key, path, played_by, sampled)


def _video_notes(ctx, traj, entry: CFEntry, step: int, key: str, path: str, played_by: dict, sampled: bool) -> None:
    st.caption(f"First panel: the original episode (what happened); then the agent's own action at step {step}"
               " played on by the same policy (the null branch, what the verdict compares with); then one panel"
               f" per alternative action forced at step {step}"
               + (" (each panel the first of its sampled continuations)" if sampled else "")
               + ". Each panel shows the step, the return so far and, at the end, how it ended. "
               + played_by.get("description", ""))
    st.download_button("Download an offline report (HTML)", data=lambda: report_html_for(ctx, traj, entry, step, path),
                       file_name=f"xrl-report-{ctx.spec.id}-episode{traj.episode_id}-step{step}.html", mime="text/html",
                       key=f"{key}_report", icon=":material/description:", on_click="ignore",
                       help="One file with the video, the charts, the verdict and the commands that reproduce it;"
                            " it opens in any browser with no network.")


# Autoplay is asked of the browser (autoplay, muted), which may still leave a video paused at 0:00 (a
# load racing the element's insertion, a tab in the background): this starts every video on the page when
# its data has loaded or it comes into view, once per element. Our own script, never user content.
AUTOPLAY_FALLBACK = """<script>
(function () {
  if (window.__xrlAutoplay) { window.__xrlAutoplay(); return; }
  const start = (v) => { if (v.paused && !v.dataset.xrlUserPaused) { v.muted = true; const p = v.play(); if (p) p.catch(() => {}); } };
  const hook = (v) => {
    if (v.dataset.xrlAutoplay) return;
    v.dataset.xrlAutoplay = "1"; v.muted = true; v.setAttribute("playsinline", "");
    ["loadeddata", "canplay"].forEach((e) => v.addEventListener(e, () => start(v)));
    v.addEventListener("pause", () => { if (v.currentTime > 0 && !v.ended) v.dataset.xrlUserPaused = "1"; });
    v.addEventListener("play", () => { delete v.dataset.xrlUserPaused; });
    new IntersectionObserver((es) => es.forEach((e) => { if (e.isIntersecting) start(v); }), {threshold: 0.25}).observe(v);
    start(v);
  };
  window.__xrlAutoplay = () => document.querySelectorAll("video").forEach(hook);
  window.__xrlAutoplay();
  new MutationObserver(window.__xrlAutoplay).observe(document.body, {childList: true, subtree: true});
})();
</script>"""


def rollout_and_video_bars():
    """Two progress bars (inside a status): rollouts played, then the video's frames; their callbacks, in
    the (done, total) form the core's ``progress`` arguments take."""
    bar = st.progress(0.0, text="Rollouts played: 0")
    frames = st.progress(0.0, text="Rendering the video…")

    def on_rollout(done: int, total: int) -> None:
        bar.progress(min(1.0, done / max(total, 1)), text=f"Rollouts played: {done} / {total}")

    def on_frame(done: int, total: int) -> None:
        if done == total or done % 20 == 0:
            frames.progress(min(1.0, done / max(total, 1)), text=f"Rendering the video: frame {done} / {total}")

    return on_rollout, on_frame


def autoplay_fallback() -> None:
    """Make the page's videos play (see AUTOPLAY_FALLBACK); call once after the videos."""
    st.html(AUTOPLAY_FALLBACK, unsafe_allow_javascript=True)


def report_html_for(ctx: context.Context, traj, entry: CFEntry, step: int, video_path: str) -> str:
    """The offline report of what this page shows (xrl_core.explain.report_html, the same as `xrl report`)."""
    kind = (entry.result.played_by or {}).get("kind")
    policy = kind if kind in ("episode", "final") else None
    own = ctx.selection.source == "own"
    commands = reproduce_commands(ctx.spec.id, ctx.choice.metric.label, traj.episode_id, step, policy)
    if own:
        commands = [c.replace(f"--env {ctx.spec.id}", f"--env {ctx.spec.id} --agent AGENT.zip --dataset DATA.parquet")
                    for c in commands]
    elif ctx.selection.source == "frozen":
        commands = [c.replace(f"--env {ctx.spec.id}", f"--env {ctx.spec.id} --dataset-kind frozen") for c in commands]

    fidelity = known_fidelity(ctx.agent_key, ctx.dataset, ctx.choice.label, policy, ctx.choice.q_estimator,
                              ctx.choice.q_params_dict, ctx.selection.top_k)

    for line in take_problems():
        st.warning(line)
    content = report_content(ctx.dataset, ctx.scores, ctx.rows, ctx.selection.top_k, traj.episode_id, step,
                             entry.result, video_path, ctx.agent_key, selection.SOURCE_LABELS.get(ctx.selection.source, ""),
                             commands, fidelity)
    return report_html(content)


def null_rows(result) -> list[dict]:
    """One row per branch point: the null branch's mean return, its interval where sampled, and the record's."""
    rows = []
    for t in result.branch_steps:
        n = null_record(result, t)
        if n is not None:
            rows.append({"branch step": t, "own action": n["action_name"],
                         "return" + (f" (mean of {n['samples']})" if n["samples"] > 1 else ""): f"{n['return']:.1f}",
                         "95% interval of the mean": f"{n['low']:.1f} .. {n['high']:.1f}" if n["low"] is not None
                         else "one rollout", "length": f"{n['length']:.0f}",
                         "the record's return (what happened)": f"{float(result.original['return']):.1f}"})
    return rows


def show_result(ctx: context.Context, traj, entry: CFEntry, key_prefix: str) -> None:
    """Verdict, video, outcome table and the distributions of branch returns and lengths."""
    result = entry.result
    s = result.summary
    sampled = s.get("rule") == "interval"
    (st.success if s["better"] == 0 else st.warning)(result.verdict)
    cols = st.columns([1.05, 1, 1.2, 1, 1.4])  # the last label, "Own action, played on", was cut off
    cols[0].metric("Alternatives tried", s["total"],
                   help=f"{s['branches']} rollouts: {s['samples']} sampled continuations each" if sampled else
                   "one deterministic rollout each: each verdict rests on one rollout")
    cols[1].metric("Ended worse", s["worse"], help=glossary.NULL_BRANCH)
    cols[2].metric("No clear difference" if sampled else "Ended the same", s["equal"], help=(
        "the 95% interval of the mean return difference from the null branch includes 0" if sampled else
        "within the near-tie tolerance of the null branch's return (Options)"))
    cols[3].metric("Ended better", s["better"], help=glossary.NULL_BRANCH)
    if s.get("null_return_mean") is not None:
        cols[4].metric("Own action, played on", f"{s['null_return_mean']:.1f}", help=glossary.NULL_BRANCH,
                       delta=f"{s['null_return_mean'] - float(result.original['return']):+.1f} vs the record",
                       delta_color="off")
    if "by_length" in s:
        bl = s["by_length"]
        st.caption(f"By length (shorter is better here), against the null branch: {bl['worse']} longer, {bl['equal']}"
                   f" {'with no clear difference' if sampled else 'as long'}, {bl['better']} shorter.")
    show_video(ctx, traj, entry, f"{key_prefix}_video_step")

    st.markdown("**The agent's own action, played on (the null branch):** what every alternative below is compared"
                " with.", help=glossary.NULL_BRANCH)
    st.markdown(ui_records.markdown_table(null_rows(result)))
    st.markdown("**Outcome of every alternative path**")
    rows = ui_records.branch_records(result)
    # No constant column: the sample only with several samples, the note only where a branch has one
    # (a grid point that acts like the agent's own action or like another's); a missing note is blank, not "None".
    # The verdict and its interval next to the forced action: at the end they were off the grid's right edge.
    first = ("step", "action_name", "note", "compared", "interval")
    order = [c for c in (*first, *(c for c in ui_records.BRANCH_COLUMNS if c not in first))
             if (c != "sample" or len({r["sample"] for r in rows}) > 1)
             and (c != "note" or any(r["note"] for r in rows))
             and (c != "interval" or sampled)]
    rows = [{**r, "note": r["note"] or ""} for r in rows]
    st.dataframe(rows, hide_index=True, column_order=order, column_config={
        "step": st.column_config.NumberColumn("branch step"),
        "action_name": st.column_config.TextColumn("forced action"),
        "sample": st.column_config.NumberColumn("sample", help="which draw of the stochastic policy after the branch"),
        "return": st.column_config.NumberColumn(format="%.1f"),
        "null_return": st.column_config.NumberColumn("own action, played on", format="%.1f",
                                                     help=glossary.NULL_BRANCH),
        "return_change": st.column_config.NumberColumn("Δ return", format="%+.1f",
                                                       help="the branch's return minus the null branch's (its mean where"
                                                            " sampled)"),
        "length_change": st.column_config.NumberColumn("Δ length", format="%+.0f",
                                                       help="the branch's length minus the null branch's"),
        "importance": st.column_config.NumberColumn("I_tau", format="%.4g", help=glossary.I_TAU),
        "compared": st.column_config.TextColumn("vs own action played on", help=(
            "the alternative's verdict over its continuations: the 95% interval of its mean return difference from"
            " the null branch" if sampled else "by return, one rollout each, within the tolerance set in Options")),
        "interval": st.column_config.TextColumn("95% interval of Δ", help="of the alternative's mean return difference"
                                                " from the null branch (Welch t)"),
    })
    st.caption(f"What happened (the recorded episode): return {result.original['return']:.1f},"
               f" {result.original['length']} steps, {result.original['outcome']}. The alternatives are compared with"
               " the agent's own action played on the same way, not with the record.")
    dist = ui_records.distribution_records(result)
    left, right = st.columns(2)
    with left:
        st.markdown("**Returns** (red: the original; grey: the agent's own action, played on)")
        st.altair_chart(charts.branch_distribution(dist, "return", "episode return"), width="stretch")
    with right:
        st.markdown("**Lengths** (red: the original; grey: the agent's own action, played on)")
        st.altair_chart(charts.branch_distribution(dist, "length", "episode length (steps)"), width="stretch")
    if len(result.branch_steps) > 1:
        st.markdown("**Per branch step**")
        st.dataframe(step_statistics(result), hide_index=True, column_config={
            "step": st.column_config.NumberColumn("branch step"),
            "null_return": st.column_config.NumberColumn("own action, played on", format="%.1f",
                                                         help=glossary.NULL_BRANCH),
            "null_low": st.column_config.NumberColumn("its 95% low", format="%.1f"),
            "null_high": st.column_config.NumberColumn("its 95% high", format="%.1f"),
            "equal": st.column_config.NumberColumn("no clear difference" if sampled else "equal"),
            "min_return": st.column_config.NumberColumn("lowest return", format="%.1f"),
            "max_return": st.column_config.NumberColumn("highest return", format="%.1f"),
            "mean_return": st.column_config.NumberColumn("mean return", format="%.1f"),
            "regret": st.column_config.NumberColumn("regret", format="%+.1f", help=glossary.REGRET),
        })
