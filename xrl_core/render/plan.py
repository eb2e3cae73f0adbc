"""The plan of a grid video, decided before any pixel is drawn: timeline, geometry, checks.

Timeline. The clip starts ``lead_in`` steps before the split step (the paths are identical there),
shows every ``every``-th step up to the end of the longest path, freezes the split frame for
``hold_split_s`` seconds with a "branch point" banner and yellow borders, and freezes the last frame
for ``hold_end_s`` seconds. Panel i at timeline step s shows path i at step min(s, T_i): a path that
ended early holds its final frame, with its outcome badge, until the longest one ends.

Frames are streamed: each panel is one replay that yields its frames as the video advances, so
memory stays bounded by one frame per panel, not by the video's length. With cores to spare the
panels render in worker processes that stream their frames back in chunks.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import gymnasium
import numpy as np
import PIL

from xrl_core import __version__
from xrl_core.envs.spec import get_env_spec, make_env
from xrl_core.foundations.errors import InvalidParameterError, UnsupportedFormatError
from xrl_core.render import layout as L
from xrl_core.render.frames import as_rgb_frame, scaled_size
from xrl_core.render.paths import RenderPath, as_render_path

VIDEO_SUFFIXES = (".mp4", ".gif")


DEFAULT_FPS = 30


DEFAULT_PANEL_SCALE = 0.5


DEFAULT_LEAD_IN = 10


DEFAULT_HOLD_SPLIT_S = 1.5  # seconds the branch point stays on screen: long enough to see it


GIF_MAX_WIDTH = 640


# GIF frame delays are whole centiseconds: 10 fps (100 ms) keeps the clip at its real speed.
GIF_MAX_FPS = 10


def video_format(path: str | os.PathLike | None, fmt: str | None = None) -> str:
    """``"mp4"`` or ``"gif"``, from ``fmt`` or the file suffix; anything else is a clear error."""
    suffix = f".{fmt.lower().lstrip('.')}" if fmt else Path(path or "").suffix.lower()
    if suffix in VIDEO_SUFFIXES:
        return suffix[1:]
    shown = suffix or "no suffix"
    raise UnsupportedFormatError(
        f"cannot write video {str(path) if path else fmt!r}: {shown} is not a supported format;"
        " use .mp4 (H.264) or .gif for a video, or .png for a single frame"
    )


@dataclass(frozen=True)
class GridPlan:
    """Everything a grid video depends on, decided before any frame is rendered.

    ``timeline[k]`` is the env step frame k shows; ``split_frames`` are the frames marked as the
    branch point.
    """

    env_id: str
    paths: tuple[RenderPath, ...]
    split_step: int
    fps: float
    panel_scale: float
    layout: L.GridLayout
    timeline: tuple[int, ...] = field(repr=False)
    split_frames: frozenset[int] = field(repr=False)
    title: str = ""
    every: int = 1

    @property
    def n_frames(self) -> int:
        return len(self.timeline)

    @property
    def start_step(self) -> int:
        return self.timeline[0]

    @property
    def last_step(self) -> int:
        return max(p.length for p in self.paths)

    @property
    def frame_size(self) -> tuple[int, int]:
        """(height, width) of every frame, both multiples of 16."""
        return self.layout.height, self.layout.width

    def panel_step(self, i: int, k: int) -> int:
        """The step panel i shows in frame k."""
        return min(self.timeline[k], self.paths[i].length)

    def panel_steps(self, i: int) -> list[int]:
        return sorted({min(s, self.paths[i].length) for s in self.timeline})

    def cache_parts(self) -> dict:
        return {
            "what": "grid-video-v2",  # v2: the footer strip under the panels
            "xrl": __version__,
            "gymnasium": gymnasium.__version__,
            "pillow": PIL.__version__,
            "env": self.env_id,
            "paths": [p.fingerprint() for p in self.paths],
            "split": self.split_step,
            "timeline": self.timeline,
            "split_frames": sorted(self.split_frames),
            "fps": self.fps,
            "scale": self.panel_scale,
            "columns": self.layout.columns,
            "title": self.title,
        }


def _frame_size(env_id: str) -> tuple[int, int]:
    """(width, height) of the env's frames, from one render of a fresh env."""
    return _FRAME_SIZES.get(env_id) or _probe_frame_size(env_id)


_FRAME_SIZES: dict[str, tuple[int, int]] = {}


def _probe_frame_size(env_id: str) -> tuple[int, int]:
    env = make_env(env_id, render_mode="rgb_array")
    try:
        env.reset(seed=0)

        h, w = as_rgb_frame(env.render(), env_id).shape[:2]
    finally:
        env.close()
    _FRAME_SIZES[env_id] = (w, h)
    return w, h


def check_paths(env_id: str, paths: Sequence, split_step: int) -> tuple[RenderPath, ...]:
    """Paths as RenderPaths, checked: 1..MAX_PANELS of them, all sharing the original's prefix."""
    get_env_spec(env_id)
    paths = tuple(as_render_path(p) for p in paths)
    if not paths:
        raise InvalidParameterError("no paths to render; pass the original first, then its branches")
    if len(paths) > L.MAX_PANELS:
        raise InvalidParameterError(
            f"{len(paths)} paths do not fit one video; render at most {L.MAX_PANELS} (choose fewer actions)"
        )
    original = paths[0]
    split_step = original.check_step(split_step, allow_final=len(paths) == 1)
    for p in paths[1:]:
        if p.length < split_step or p.seed != original.seed or not np.array_equal(
            p.actions[:split_step], original.actions[:split_step]
        ):
            raise InvalidParameterError(
                f"path {p.label!r} does not start like the original: a branch from step {split_step} must have"
                f" the same seed and the same first {split_step} actions"
            )
    return paths


def plan_grid_video(
    env_id: str,
    paths: Sequence,
    split_step: int,
    fps: float = DEFAULT_FPS,
    fmt: str = "mp4",
    panel_scale: float | None = None,
    columns: int | None = None,
    title: str | None = None,
    lead_in: int = DEFAULT_LEAD_IN,
    every: int = 1,
    hold_split_s: float = DEFAULT_HOLD_SPLIT_S,
    hold_end_s: float = 1.0,
) -> GridPlan:
    """Decide the timeline and geometry of a grid video (see the module docstring).

    For GIF the frame rate is capped at :data:`GIF_MAX_FPS` (by showing every k-th step, so the
    clip keeps its real-time speed) and panels shrink until the frame is at most
    :data:`GIF_MAX_WIDTH` wide.
    """
    paths = check_paths(env_id, paths, split_step)
    split_step = int(split_step)
    if not (fps > 0):
        raise InvalidParameterError(f"fps must be positive, got {fps}")
    if int(every) < 1 or lead_in < 0 or hold_split_s < 0 or hold_end_s < 0:
        raise InvalidParameterError("every must be >= 1; lead_in, hold_split_s and hold_end_s must be >= 0")
    every = int(every)
    fmt = video_format(None, fmt)
    n = len(paths)
    columns = int(columns or L.default_columns(n))
    if not 1 <= columns <= n:
        columns = min(max(columns, 1), n)
    scale = float(panel_scale or DEFAULT_PANEL_SCALE)
    if not 0.05 <= scale <= 2.0:
        raise InvalidParameterError(f"panel_scale must lie in 0.05..2, got {scale}")
    if fmt == "gif":
        stride = max(1, math.ceil(fps / GIF_MAX_FPS))
        every *= stride
        fps = fps / stride
    width, height = _frame_size(env_id)
    layout = L.GridLayout(n, columns, *scaled_size(width, height, scale))
    if fmt == "gif" and layout.used_w > GIF_MAX_WIDTH:
        room = (GIF_MAX_WIDTH - L.GAP) / columns - L.GAP - 2 * L.BORDER
        scale = max(0.05, math.floor(room / width * 1000) / 1000)
        layout = L.GridLayout(n, columns, *scaled_size(width, height, scale))

    start = max(0, split_step - int(lead_in))
    last = max(p.length for p in paths)
    steps = sorted(set(range(start, last + 1, every)) | {split_step, last})
    timeline: list[int] = []
    split_frames: set[int] = set()
    for s in steps:
        timeline.append(s)
        if s == split_step:
            split_frames.add(len(timeline) - 1)
            for _ in range(int(round(hold_split_s * fps))):
                timeline.append(s)
                split_frames.add(len(timeline) - 1)
    timeline.extend([last] * int(round(hold_end_s * fps)))
    if title is None:
        title = f"{env_id} · seed {paths[0].seed} · {n - 1} branch{'es' if n != 2 else ''} from step {split_step}"
    return GridPlan(env_id, paths, split_step, float(fps), scale, layout, tuple(timeline), frozenset(split_frames),
                    title, every)
