"""Offscreen rendering of trajectories and counterfactual branches: frames, stills and grid videos.

A path (an original episode or a branch) is its env id, reset seed and full action sequence, so
rendering is replay. See docs/RENDERING.md.
"""

from xrl_core.render.captions import counterfactual_subtitles
from xrl_core.render.compose import grid_frame, iter_grid_frames
from xrl_core.render.frames import (
    Frame,
    iter_frames_at,
    render_frame,
    render_frames,
    scale_frame,
)
from xrl_core.render.layout import GridLayout
from xrl_core.render.paths import (
    ORIGINAL_LABEL,
    RenderPath,
    action_label,
    as_render_path,
    counterfactual_paths,
)
from xrl_core.render.plan import GridPlan, plan_grid_video, video_format
from xrl_core.render.stills import filmstrip, filmstrip_image, frame_png
from xrl_core.render.video import (
    compose_grid_video,
    counterfactual_title,
    counterfactual_video,
    episode_video,
    write_grid_video,
)

__all__ = [
    "Frame", "GridLayout", "GridPlan", "ORIGINAL_LABEL", "RenderPath", "action_label", "as_render_path",
    "compose_grid_video", "counterfactual_paths", "counterfactual_subtitles", "counterfactual_title", "counterfactual_video", "episode_video", "filmstrip", "filmstrip_image", "frame_png", "grid_frame", "iter_frames_at", "iter_grid_frames",
    "plan_grid_video", "render_frame", "render_frames", "scale_frame", "video_format", "write_grid_video",
]
