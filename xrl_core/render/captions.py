"""WebVTT subtitles of a grid video, frame-accurate from its plan's timeline."""

from __future__ import annotations

from collections.abc import Callable

from xrl_core.foundations.formatting import fmt_score
from xrl_core.render.paths import action_label, counterfactual_paths
from xrl_core.render.plan import GridPlan, plan_grid_video


def webvtt(plan: GridPlan, text_for_step: Callable[[int], str]) -> str:
    """WebVTT subtitles for ``plan``'s video: one cue per run of frames that show the same text.

    ``text_for_step(s)`` is the caption of timeline step s (e.g. the step, the agent's action and
    its importance); the branch point's frames get "branch point" in front.
    """
    def stamp(k: int) -> str:
        ms = int(round(k / plan.fps * 1000))
        return f"{ms // 3_600_000:02d}:{ms // 60_000 % 60:02d}:{ms // 1000 % 60:02d}.{ms % 1000:03d}"

    texts = [("branch point · " if k in plan.split_frames else "") + text_for_step(s) for k, s in enumerate(plan.timeline)]
    lines = ["WEBVTT", ""]
    start = 0
    for k in range(1, len(texts) + 1):
        if k == len(texts) or texts[k] != texts[start]:
            lines += [f"{stamp(start)} --> {stamp(k)}", texts[start].replace("-->", "->"), ""]
            start = k
    return "\n".join(lines)


def step_caption(env_id: str, traj, step_importance=None) -> Callable[[int], str]:
    """``s -> "step s · agent: <action> · I = <importance>"`` for an original episode's subtitles."""
    def caption(s: int) -> str:
        if s >= traj.length:
            return f"step {s} · the original has ended"
        text = f"step {s} · agent: {action_label(env_id, traj.actions[s])}"
        if step_importance is not None:
            text += f" · I = {fmt_score(step_importance[s])}"  # as the pages write it (13,800, not 1.38e+04)
        return text

    return caption


def counterfactual_subtitles(result, traj, step: int, step_importance=None, **plan_options) -> str:
    """WebVTT subtitles of the counterfactual video at ``step`` (the same plan as :func:`compose_grid_video`
    with the same options): the step, the original's action and its importance, frame by frame."""
    plan = plan_grid_video(result.env_id, counterfactual_paths(result, traj, step), step, **plan_options)
    return webvtt(plan, step_caption(result.env_id, traj, step_importance))
