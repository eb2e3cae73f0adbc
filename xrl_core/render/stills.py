"""Still images: one frame as PNG, and a filmstrip of a trajectory's critical states."""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import gymnasium
import numpy as np
import PIL
from PIL import Image

from xrl_core import __version__
from xrl_core.foundations.cache import cache_enabled, cached_file, content_key
from xrl_core.foundations.errors import InvalidParameterError, UnsupportedFormatError
from xrl_core.foundations.formatting import fmt_score
from xrl_core.foundations.io import atomic_path, check_writable
from xrl_core.render import layout as L
from xrl_core.render.frames import iter_frames_at, render_frame
from xrl_core.render.paths import as_render_path

FILMSTRIP_MAX_FRAMES = 24


def check_png(path: str | os.PathLike) -> Path:
    path = Path(path)
    if path.suffix.lower() != ".png":
        raise UnsupportedFormatError(
            f"cannot write image {str(path)!r}: {path.suffix or 'no suffix'} is not supported; use .png"
            " (videos: .mp4 or .gif)"
        )
    return path


def write_png(image: np.ndarray, out: str | os.PathLike) -> Path:
    Image.fromarray(np.ascontiguousarray(image)).save(out, format="PNG")
    return Path(out)


def _cache_parts(what: str, env_id: str, path, **options) -> dict:
    return {"what": what, "xrl": __version__, "gymnasium": gymnasium.__version__, "pillow": PIL.__version__,
            "env": env_id, "path": path.fingerprint(), **options}


def _deliver(key_parts: dict, out_path, make_image) -> Path:
    """Cache the PNG by content; copy it to ``out_path`` if given, else return the cached file."""
    if out_path is not None:
        check_png(out_path)
        check_writable(out_path)
    if not cache_enabled() and out_path is not None:
        with atomic_path(out_path) as tmp:
            write_png(make_image(), tmp)
        return Path(out_path)
    cached = cached_file("render", content_key(key_parts), ".png", lambda tmp: write_png(make_image(), tmp))
    if out_path is None:
        return cached
    with atomic_path(out_path) as tmp:
        tmp.write_bytes(cached.read_bytes())
    return Path(out_path)


def frame_png(env_id: str, traj_or_path, step: int, out: str | os.PathLike | None = None,
              scale: float = 1.0) -> Path:
    """The frame at ``step`` (0..T) as a PNG; cached by content. Returns ``out`` or the cached file."""
    path = as_render_path(traj_or_path)
    step = path.check_step(step)
    if out is not None:
        check_png(out)
    parts = _cache_parts("frame", env_id, path, step=step, scale=scale)
    return _deliver(parts, out, lambda: render_frame(env_id, path, step, scale))


def filmstrip_image(env_id: str, traj, steps: Sequence[int], importance: Sequence[float] | None = None,
                    scale: float = 0.4, columns: int | None = None) -> np.ndarray:
    """The frames at ``steps`` side by side (in step order), each captioned with its step and importance.

    ``importance[j]`` belongs to ``steps[j]``. Rows hold ``columns`` frames (default: all in one row up
    to 6, then rows of 6).
    """
    path = as_render_path(traj)
    steps = [path.check_step(s) for s in steps]
    if not steps:
        raise InvalidParameterError("a filmstrip needs at least one step")
    if len(steps) > FILMSTRIP_MAX_FRAMES:
        raise InvalidParameterError(f"{len(steps)} steps for one filmstrip; pass at most {FILMSTRIP_MAX_FRAMES}")
    if importance is not None and len(importance) != len(steps):
        raise InvalidParameterError(f"{len(importance)} importance values for {len(steps)} steps; give one per step")
    captions = {}
    for j, s in enumerate(steps):
        imp = "" if importance is None else f"I = {fmt_score(importance[j])}"
        captions.setdefault(s, imp)
    order = sorted(captions)
    frames = dict(iter_frames_at(env_id, path, order, scale))
    fh, fw = next(iter(frames.values())).shape[:2]
    cols = int(columns or min(len(order), 6))
    rows = -(-len(order) // cols)
    cell_w, cell_h = fw + 2 * L.BORDER, fh + L.STATUS_H + 2 * L.BORDER
    width = L.GAP + cols * (cell_w + L.GAP)
    height = L.GAP + rows * (cell_h + L.GAP)
    canvas = np.empty((height, width, 3), dtype=np.uint8)
    canvas[:] = L.BACKGROUND
    for j, s in enumerate(order):
        r, c = divmod(j, cols)
        x, y = L.GAP + c * (cell_w + L.GAP), L.GAP + r * (cell_h + L.GAP)
        L.draw_border(canvas, L.Box(x, y, cell_w, cell_h), L.ACCENT if captions[s] else L.ORIGINAL_COLOR)
        canvas[y + L.BORDER:y + L.BORDER + fh, x + L.BORDER:x + L.BORDER + fw] = frames[s]
        canvas[y + L.BORDER + fh:y + L.BORDER + fh + L.STATUS_H, x + L.BORDER:x + L.BORDER + fw] = L.text_strip(
            fw, L.STATUS_H, L.STATUS_BG, L.TEXT_LIGHT, f"step {s}", captions[s]
        )
    return canvas


def filmstrip(env_id: str, traj, steps: Sequence[int], out_png: str | os.PathLike | None = None,
              importance: Sequence[float] | None = None, scale: float = 0.4, columns: int | None = None) -> Path:
    """:func:`filmstrip_image` as a PNG, cached by content; returns ``out_png`` or the cached file."""
    path = as_render_path(traj)
    if out_png is not None:
        check_png(out_png)
    imp = None if importance is None else [float(v) for v in importance]
    parts = _cache_parts("filmstrip", env_id, path, steps=[int(s) for s in steps], importance=imp, scale=scale,
                         columns=columns)
    return _deliver(parts, out_png, lambda: filmstrip_image(env_id, path, steps, imp, scale, columns))
