"""The side-by-side grid video: the original and its branches from the branch point on.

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
import queue as queue_mod
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from xrl_core.envs import get_env_spec
from xrl_core.errors import (
    InvalidParameterError,
    MissingDependencyError,
    UnsupportedFormatError,
)
from xrl_core.progress import ProgressFn
from xrl_core.render import layout as L
from xrl_core.render.frames import iter_frames_at, scaled_size
from xrl_core.render.paths import RenderPath, as_render_path

VIDEO_SUFFIXES = (".mp4", ".gif")
DEFAULT_FPS = 30
DEFAULT_PANEL_SCALE = 0.5
DEFAULT_LEAD_IN = 10
DEFAULT_HOLD_SPLIT_S = 1.5  # seconds the branch point stays on screen: long enough to see it
GIF_MAX_WIDTH = 640
# GIF frame delays are whole centiseconds: 10 fps (100 ms) keeps the clip at its real speed.
GIF_MAX_FPS = 10
# Below this many frames in total, starting worker processes costs more than it saves.
PARALLEL_MIN_FRAMES = 400
# Render workers pay off only with cores to spare: ffmpeg already takes one while the main process
# renders, and shipping frames between processes costs about as much as drawing them. On the 2-core
# reference machine one process was faster (docs/RENDERING.md).
PARALLEL_MIN_CPUS = 4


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


def require_ffmpeg() -> str:
    """The ffmpeg executable that ships with imageio-ffmpeg, or an error naming the package."""
    try:
        import imageio_ffmpeg

        return imageio_ffmpeg.get_ffmpeg_exe()
    except (ImportError, RuntimeError) as exc:
        raise MissingDependencyError(
            f"writing MP4 needs the ffmpeg encoder of imageio-ffmpeg ({exc}); install it with"
            " `pip install imageio-ffmpeg`, or write a .gif instead"
        ) from None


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
        import gymnasium
        import PIL

        from xrl_core import __version__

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
    from xrl_core.envs import make_env

    env = make_env(env_id, render_mode="rgb_array")
    try:
        env.reset(seed=0)
        h, w = np.asarray(env.render()).shape[:2]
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


# -- panel frames, in this process or in workers --------------------------------------------------

def _panel_stream(env_id: str, paths: Sequence[RenderPath], timeline: Sequence[int], scale: float):
    """Per timeline entry, one item per path: its new frame, or None when it shows the same step again."""
    iters = [iter_frames_at(env_id, p, [min(s, p.length) for s in timeline], scale) for p in paths]
    shown = [-1] * len(paths)
    for s in timeline:
        out = []
        for i, p in enumerate(paths):
            need = min(s, p.length)
            if need == shown[i]:
                out.append(None)
                continue
            step, frame = next(iters[i])
            shown[i] = step
            out.append(frame)
        yield out


def _worker_main(env_id, paths, timeline, scale, out_queue, chunk) -> None:
    try:
        batch = []
        for item in _panel_stream(env_id, paths, timeline, scale):
            batch.append(item)
            if len(batch) == chunk:
                out_queue.put(("frames", batch))
                batch = []
        if batch:
            out_queue.put(("frames", batch))
        out_queue.put(("done", None))
    except BaseException as exc:  # handed to the parent, which raises it
        out_queue.put(("error", exc))


def _remote_stream(process, in_queue) -> Iterator[list]:
    while True:
        try:
            kind, payload = in_queue.get(timeout=1.0)
        except queue_mod.Empty:
            if not process.is_alive():
                raise RuntimeError(f"a render worker died (exit code {process.exitcode})") from None
            continue
        if kind == "error":
            raise payload
        if kind == "done":
            return
        yield from payload


def _assign(paths: Sequence[RenderPath], workers: int) -> list[list[int]]:
    """Panel indices per worker, longest paths first to the least loaded worker."""
    groups: list[list[int]] = [[] for _ in range(workers)]
    load = [0] * workers
    for i in sorted(range(len(paths)), key=lambda i: -paths[i].length):
        w = load.index(min(load))
        groups[w].append(i)
        load[w] += paths[i].length
    return [g for g in groups if g]


def default_workers(plan: GridPlan) -> int:
    total = sum(len(plan.panel_steps(i)) for i in range(len(plan.paths)))
    cpus = os.cpu_count() or 1
    if len(plan.paths) < 2 or total < PARALLEL_MIN_FRAMES or cpus < PARALLEL_MIN_CPUS:
        return 1
    return max(1, min(cpus - 2, len(plan.paths)))


def _panel_frames(plan: GridPlan, workers: int | None) -> Iterator[list]:
    """Per frame of the plan, one new-frame-or-None per panel, in panel order."""
    workers = default_workers(plan) if workers is None else max(1, int(workers))
    workers = min(workers, len(plan.paths))
    if workers == 1:
        yield from _panel_stream(plan.env_id, plan.paths, plan.timeline, plan.panel_scale)
        return
    import multiprocessing as mp

    # spawn, not fork: the caller may be a threaded server (the dashboard) or hold torch's threads.
    ctx = mp.get_context("spawn")
    groups = _assign(plan.paths, workers)
    procs, streams = [], []
    try:
        for group in groups:
            q = ctx.Queue(maxsize=4)
            proc = ctx.Process(
                target=_worker_main,
                args=(plan.env_id, [plan.paths[i] for i in group], plan.timeline, plan.panel_scale, q, 16),
                daemon=True,
            )
            proc.start()
            procs.append((proc, q))
            streams.append(_remote_stream(proc, q))
        for parts in zip(*streams):
            out = [None] * len(plan.paths)
            for group, items in zip(groups, parts):
                for i, frame in zip(group, items):
                    out[i] = frame
            yield out
    finally:
        for proc, q in procs:
            if proc.is_alive():
                proc.terminate()
            proc.join(timeout=5)
            q.close()
            q.cancel_join_thread()


# -- composition ----------------------------------------------------------------------------------

class _Compositor:
    """Draws grid frames; everything that does not change between frames is drawn once."""

    def __init__(self, plan: GridPlan) -> None:
        self.plan = plan
        lay = plan.layout
        base = np.empty((lay.height, lay.width, 3), dtype=np.uint8)
        base[:] = L.BACKGROUND
        L.fill(base, lay.header(), L.HEADER_BG)
        split_note = f"branch point: step {plan.split_step}"
        L.paste_centered(base, lay.header(), L.text_strip(lay.width, L.HEADER_H, L.HEADER_BG, L.TEXT_LIGHT,
                                                          plan.title, split_note))
        for i, path in enumerate(plan.paths):
            color = L.panel_color(i)
            L.draw_border(base, lay.panel(i), color)
            box = lay.label(i)
            base[box.slice()] = L.text_strip(box.w, box.h, color, L.TEXT_DARK, path.label)
        self.base = base
        self.split_header = L.text_strip(
            lay.width, L.HEADER_H, L.ACCENT, L.TEXT_DARK,
            f"BRANCH POINT · step {plan.split_step} · the paths split here",
        )
        self.cum_returns = [np.concatenate([[0.0], np.cumsum(p.rewards, dtype=np.float64)]) for p in plan.paths]
        spec_outcomes = [p.outcome(plan.env_id) for p in plan.paths]
        env_spec = get_env_spec(plan.env_id)
        self.badges = [L.badge(o, env_spec.outcome_color(o)) for o in spec_outcomes]

    def frame(self, k: int, panels: Sequence[np.ndarray]) -> np.ndarray:
        plan, lay = self.plan, self.plan.layout
        canvas = self.base.copy()
        at_split = k in plan.split_frames
        if at_split:
            canvas[lay.header().slice()] = self.split_header
        for i, path in enumerate(plan.paths):
            step = plan.panel_step(i, k)
            box = lay.content(i)
            canvas[box.slice()] = panels[i]
            if step >= path.length:
                # In the upper half: a landed or crashed lander lies in the lower half.
                L.paste_centered(canvas, L.Box(box.x, box.y, box.w, box.h // 2), self.badges[i])
            status = lay.status(i)
            canvas[status.slice()] = L.counter_strip(
                status.w, status.h, L.STATUS_BG, L.TEXT_LIGHT,
                f"step {step}", f"return {self.cum_returns[i][step]:.1f}",
            )
            if at_split:
                L.draw_border(canvas, lay.panel(i), L.ACCENT)
        return canvas


def iter_grid_frames(plan: GridPlan, workers: int | None = None) -> Iterator[np.ndarray]:
    """The frames of ``plan``, H x W x 3 uint8 (``plan.frame_size``), one per timeline entry."""
    compositor = _Compositor(plan)
    current: list[np.ndarray | None] = [None] * len(plan.paths)
    for k, fresh in enumerate(_panel_frames(plan, workers)):
        for i, frame in enumerate(fresh):
            if frame is not None:
                current[i] = frame
        yield compositor.frame(k, current)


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
    from xrl_core.render.paths import action_label

    def caption(s: int) -> str:
        if s >= traj.length:
            return f"step {s} · the original has ended"
        text = f"step {s} · agent: {action_label(env_id, traj.actions[s])}"
        if step_importance is not None:
            text += f" · I = {float(step_importance[s]):.3g}"
        return text

    return caption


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
    from xrl_core.render.paths import counterfactual_paths

    return compose_grid_video(result.env_id, counterfactual_paths(result, traj, step), step, out_path,
                              title=counterfactual_title(result, traj, step), progress=progress, **options)


def counterfactual_subtitles(result, traj, step: int, step_importance=None, **plan_options) -> str:
    """WebVTT subtitles of the counterfactual video at ``step`` (the same plan as :func:`compose_grid_video`
    with the same options): the step, the original's action and its importance, frame by frame."""
    from xrl_core.render.paths import counterfactual_paths

    plan = plan_grid_video(result.env_id, counterfactual_paths(result, traj, step), step, **plan_options)
    return webvtt(plan, step_caption(result.env_id, traj, step_importance))


def grid_frame(plan: GridPlan, k: int) -> np.ndarray:
    """Frame ``k`` of ``plan`` alone (e.g. for a slider), equal to the k-th of :func:`iter_grid_frames`."""
    if not isinstance(k, (int, np.integer)) or not 0 <= k < plan.n_frames:
        from xrl_core.errors import StepOutOfRangeError

        raise StepOutOfRangeError(f"frame {k} is outside the video, which has frames 0..{plan.n_frames - 1}")
    from xrl_core.render.frames import render_frame

    panels = [render_frame(plan.env_id, p, plan.panel_step(i, int(k)), plan.panel_scale) for i, p in enumerate(plan.paths)]
    return _Compositor(plan).frame(int(k), panels)


# -- encoding -------------------------------------------------------------------------------------

def _open_writer(path: Path, fmt: str, fps: float):
    import imageio.v2 as iio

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
    from xrl_core.cache import cache_enabled, cached_file, content_key
    from xrl_core.io import atomic_path, check_writable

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
        import tempfile

        from xrl_core.cache import cache_dir

        folder = cache_dir() / "render"
        folder.mkdir(parents=True, exist_ok=True)
        fd, name = tempfile.mkstemp(prefix="uncached-", suffix=f".{fmt}", dir=folder)
        os.close(fd)
        out_path = Path(name)
    with atomic_path(out_path) as tmp:
        produce(tmp)
    return Path(out_path)
