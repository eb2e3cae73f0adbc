"""Writing grid videos (MP4 through imageio-ffmpeg, GIF), cached by content, and the one counterfactual
video every front-end makes (:func:`counterfactual_video`). See :mod:`xrl_core.render.plan` for the timeline."""

from __future__ import annotations

import os
import tempfile
from collections.abc import Sequence
from pathlib import Path

import imageio.v2 as iio

from xrl_core.foundations.cache import cache_dir, cache_enabled, cached_file, content_key, scratch_dir
from xrl_core.foundations.errors import InvalidParameterError, MissingDependencyError
from xrl_core.foundations.io import atomic_path, check_writable
from xrl_core.foundations.lazy import lazy_import
from xrl_core.foundations.progress import ProgressFn
from xrl_core.render import layout as L
from xrl_core.render.compose import iter_grid_frames
from xrl_core.render.paths import RenderPath, counterfactual_paths
from xrl_core.render.plan import (
    DEFAULT_FPS,
    DEFAULT_HOLD_SPLIT_S,
    DEFAULT_LEAD_IN,
    GridPlan,
    plan_grid_video,
    video_format,
)


def require_ffmpeg() -> str:
    """The ffmpeg executable that ships with imageio-ffmpeg, or an error naming the package."""
    try:
        imageio_ffmpeg = lazy_import("imageio_ffmpeg")

        return imageio_ffmpeg.get_ffmpeg_exe()
    except (ImportError, RuntimeError) as exc:
        raise MissingDependencyError(
            f"writing MP4 needs the ffmpeg encoder of imageio-ffmpeg ({exc}); install it with"
            " `pip install imageio-ffmpeg`, or write a .gif instead"
        ) from None


def counterfactual_title(result, traj, step: int) -> str:
    """The header of a counterfactual video, the same wherever it is made (CLI, dashboard, report)."""
    hold = int((result.config or {}).get("hold", 1))
    short = (result.played_by or {}).get("short") or "the loaded agent"
    return (f"{result.env_id} · episode {traj.episode_id} · forced at step {step}"
            + (f" for {hold} steps" if hold > 1 else "") + f" · branches: {short}")


def counterfactual_video(result, traj, step: int, out_path=None, progress: ProgressFn | None = None,
                         **options) -> Path:
    """The side-by-side video of ``result``'s branches at ``step``: one call for every front-end, so the
    same selection gives the same file (title, labels and cache key included)."""
    return compose_grid_video(result.env_id, counterfactual_paths(result, traj, step), step, out_path,
                              title=counterfactual_title(result, traj, step), progress=progress, **options)


def _open_writer(path: Path, fmt: str, fps: float):
    if fmt == "mp4":
        require_ffmpeg()
        return iio.get_writer(
            path, format="FFMPEG", mode="I", fps=fps, codec="libx264", pixelformat="yuv420p",
            macro_block_size=L.MACRO_BLOCK, quality=None, ffmpeg_log_level="error",
            # faststart puts the index first, so a browser starts playing before the download ends.
            output_params=["-preset", "veryfast", "-crf", "23", "-movflags", "+faststart"],
        )
    # GIF durations are in milliseconds; loop=0 repeats forever.
    return iio.get_writer(path, format="GIF", mode="I", duration=1000.0 / fps, loop=0)


def write_grid_video(plan: GridPlan, out: str | os.PathLike, fmt: str, workers: int | None = None,
                     progress: ProgressFn | None = None) -> Path:
    """Render and encode ``plan`` into ``out`` (no cache; see :func:`compose_grid_video`)."""
    out = Path(out)
    writer = _open_writer(out, fmt, plan.fps)
    try:
        for k, frame in enumerate(iter_grid_frames(plan, workers)):
            writer.append_data(frame)
            if progress:
                progress(k + 1, plan.n_frames)
    finally:
        writer.close()
    return out


def compose_grid_video(
    env_id: str,
    paths: Sequence,
    split_step: int,
    out_path: str | os.PathLike | None = None,
    fps: float = DEFAULT_FPS,
    *,
    fmt: str | None = None,
    panel_scale: float | None = None,
    columns: int | None = None,
    title: str | None = None,
    lead_in: int = DEFAULT_LEAD_IN,
    every: int = 1,
    hold_split_s: float = DEFAULT_HOLD_SPLIT_S,
    hold_end_s: float = 1.0,
    workers: int | None = None,
    cache: bool = True,
    progress: ProgressFn | None = None,
) -> Path:
    """The grid video of ``paths`` (original first) branching at ``split_step``; returns its path.

    The format comes from ``out_path``'s suffix (.mp4 or .gif) or ``fmt``. Without ``out_path``
    the video stays in the render cache and that path is returned (``fmt`` then defaults to mp4).
    The result is cached by content: the same paths and options give the file back at once.
    """
    if out_path is not None:
        suffix_fmt = video_format(out_path)
        if fmt is not None and video_format(None, fmt) != suffix_fmt:
            raise InvalidParameterError(f"fmt={fmt!r} contradicts the suffix of {out_path}; give one or make them agree")
        fmt = suffix_fmt
        check_writable(out_path)
    else:
        fmt = video_format(None, fmt or "mp4")
    if fmt == "mp4":
        require_ffmpeg()
    plan = plan_grid_video(env_id, paths, split_step, fps=fps, fmt=fmt, panel_scale=panel_scale, columns=columns,
                           title=title, lead_in=lead_in, every=every, hold_split_s=hold_split_s, hold_end_s=hold_end_s)

    def produce(tmp: Path) -> None:
        write_grid_video(plan, tmp, fmt, workers=workers, progress=progress)

    if cache and cache_enabled():
        key = content_key(plan.cache_parts(), fmt)
        cached = cached_file("render", key, f".{fmt}", produce)
        if progress:
            progress(plan.n_frames, plan.n_frames)
        if out_path is None:
            return cached
        with atomic_path(out_path) as tmp:
            tmp.write_bytes(cached.read_bytes())
        return Path(out_path)
    if out_path is None:
        folder = (cache_dir() if cache_enabled() else scratch_dir()) / "render"
        folder.mkdir(parents=True, exist_ok=True)
        fd, name = tempfile.mkstemp(prefix="uncached-", suffix=f".{fmt}", dir=folder)
        os.close(fd)
        out_path = Path(name)
    with atomic_path(out_path) as tmp:
        produce(tmp)
    return Path(out_path)


def episode_video(env_id: str, traj, fps: float = DEFAULT_FPS, progress: ProgressFn | None = None
                  ) -> tuple[Path, list[float]]:
    """The recorded episode alone, one panel, in real time; and for every step 0..T the second of the
    video at which its frame first shows (what a link to "the video at step t" seeks to)."""
    paths = [RenderPath.from_trajectory(traj)]
    options = {"fps": fps, "lead_in": 0, "hold_split_s": 0.0, "title": f"{env_id} · episode {traj.episode_id}"}
    plan = plan_grid_video(env_id, paths, 0, **options)
    first: dict[int, float] = {}
    for k, t in enumerate(plan.timeline):
        first.setdefault(int(t), k / plan.fps)
    seconds, last = [], 0.0
    for t in range(int(traj.length) + 1):
        last = first.get(t, last)
        seconds.append(last)
    return compose_grid_video(env_id, paths, 0, progress=progress, **options), seconds
