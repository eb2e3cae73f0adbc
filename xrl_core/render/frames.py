"""Offscreen frames of a path: replay its actions from the seed in an ``rgb_array`` env.

The frame at step t shows o_t, the state before a_t; step T (the path's length) is the final state.
Frames are deterministic: the same path gives the same pixels, because the env is reset with the
path's seed and every random draw it makes (terrain, engine particles) comes from that seed.

LunarLander's frames depend on more than the state: exhaust particles fade a little on every
``render()`` call. A frame at step t is defined as the frame of an env rendered at every step
from 0, so steps that are not wanted still advance the particles (cheaply, without drawing).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator

import numpy as np

from xrl_core.envs.replay import check_replayable
from xrl_core.envs.spec import get_env_spec, make_env
from xrl_core.foundations.errors import InvalidParameterError, NotRenderableError, ReplayMismatchError
from xrl_core.foundations.lazy import lazy_import
from xrl_core.render.paths import RenderPath, as_render_path

Frame = np.ndarray  # H x W x 3, uint8


def _fade_particles(env) -> None:
    # What LunarLander.render() does besides drawing (gymnasium 1.x): age each particle and drop
    # the expired ones. tests/test_render.py checks that skipping this way equals rendering.
    lander = env.unwrapped
    for particle in lander.particles:
        particle.ttl -= 0.15
    lander._clean_particles(False)


def _render_and_drop(env) -> None:
    env.render()


def _nothing(env) -> None:
    pass


# How to advance an env past a step whose frame is not wanted, by the name an EnvSpec gives in
# ``skip_frame``. Envs without one pay for a full render, which is always correct.
SKIP_FRAME_HOOKS: dict[str, Callable] = {"nothing": _nothing, "fade_particles": _fade_particles,
                                         "render": _render_and_drop}


def _skip_hook(env_id: str) -> Callable:
    return SKIP_FRAME_HOOKS.get(get_env_spec(env_id).skip_frame or "render", _render_and_drop)


def scaled_size(width: int, height: int, scale: float) -> tuple[int, int]:
    return max(1, int(round(width * scale))), max(1, int(round(height * scale)))


def _surface_to_array(surface) -> Frame:
    pygame = lazy_import("pygame")

    w, h = surface.get_size()
    return np.frombuffer(pygame.image.tobytes(surface, "RGB"), dtype=np.uint8).reshape(h, w, 3)


def _scale_surface(surface, scale: float):
    pygame = lazy_import("pygame")

    return pygame.transform.smoothscale(surface, scaled_size(*surface.get_size(), scale))


def scale_frame(frame: Frame, scale: float) -> Frame:
    """``frame`` resized by ``scale``, exactly as the renderer scales panel frames."""
    if scale == 1.0:
        return frame
    pygame = lazy_import("pygame")

    surface = pygame.surfarray.make_surface(np.ascontiguousarray(np.asarray(frame, np.uint8).transpose(1, 0, 2)))
    return _surface_to_array(_scale_surface(surface, scale))


# An env whose render(), in a mode other than "human" and "rgb_array", draws onto an attribute of
# the unwrapped env (EnvSpec.drawn_surface) and returns nothing: grabbing (and scaling) that
# surface directly skips rgb_array's full-size copy, the slowest part of a frame.
# tests/test_render.py checks that the result equals the public route, scale_frame(env.render(), scale).
_DRAW_ONLY_MODE = "xrl_offscreen"


def as_rgb_frame(image, env_id: str) -> Frame:
    """What an env's ``render()`` returned in rgb_array mode, as H x W x 3 uint8.

    The bundled envs give that already (and pass through unchanged, so their videos keep their
    bytes); other envs may give RGBA (the alpha dropped), a grey H x W image (repeated to three
    channels) or nothing at all, which no video can be made of."""
    if image is None:
        raise NotRenderableError(f"{env_id} returned no frame from render() in rgb_array mode; videos and frames need"
                                 " an env that renders rgb_array (see its metadata['render_modes'])")
    frame = np.asarray(image)
    if frame.ndim == 2:
        frame = np.repeat(frame[:, :, None], 3, axis=2)
    elif frame.ndim == 3 and frame.shape[2] == 4:
        frame = frame[:, :, :3]
    if frame.ndim != 3 or frame.shape[2] != 3 or frame.shape[0] < 1 or frame.shape[1] < 1:
        raise NotRenderableError(f"{env_id}'s rgb_array frame has shape {frame.shape}; a frame is height x width x 3")
    if frame.dtype != np.uint8:
        if frame.dtype.kind == "f" and float(np.nanmax(frame, initial=0.0)) <= 1.0:
            frame = frame * 255.0  # float images in [0, 1]
        frame = np.clip(np.nan_to_num(frame), 0, 255).astype(np.uint8)
    return np.ascontiguousarray(frame)


def grab_frame(env, env_id: str, scale: float = 1.0) -> Frame:
    """The frame of ``env`` (made with render_mode="rgb_array") in its current state, scaled."""
    attr = get_env_spec(env_id).drawn_surface
    if attr is None or scale == 1.0:
        return scale_frame(as_rgb_frame(env.render(), env_id), scale)
    inner = env.unwrapped
    mode = inner.render_mode
    inner.render_mode = _DRAW_ONLY_MODE
    try:
        inner.render()
    finally:
        inner.render_mode = mode
    return _surface_to_array(_scale_surface(getattr(inner, attr), scale))


def _check_reward(path: RenderPath, t: int, reward: float) -> None:
    # float32 tolerance: a caller may have stored rewards as float32; a divergence is far larger.
    if np.float32(reward) != np.float32(path.rewards[t]):
        raise ReplayMismatchError(
            f"replaying path {path.label!r} from seed {path.seed}: the reward at step {t} is {reward},"
            f" the path says {path.rewards[t]}; its actions do not reproduce it (another env version?)"
        )


def iter_frames_at(env_id: str, path, steps: Iterable[int], scale: float = 1.0) -> Iterator[tuple[int, Frame]]:
    """``(step, frame)`` for each of ``steps`` (ascending, each in 0..T), from one replay of ``path``.

    The replay is checked against the path's rewards and ending; a difference raises
    :class:`ReplayMismatchError`.
    """
    check_replayable(env_id)  # an env that does not replay exactly is refused by name, not drawn wrong
    path = as_render_path(path)
    wanted = sorted({path.check_step(int(s)) for s in steps})
    if not wanted:
        return
    skip = _skip_hook(env_id)
    env = make_env(env_id, render_mode="rgb_array")
    try:
        env.reset(seed=path.seed)
        queue = iter(wanted)
        next_step = next(queue)
        t = 0
        while True:
            if t == next_step:
                yield t, grab_frame(env, env_id, scale)
                next_step = next(queue, None)
                if next_step is None:
                    return
            else:
                skip(env)
            _, reward, terminated, truncated, _ = env.step(path.actions[t])
            _check_reward(path, t, reward)
            t += 1
            ended = bool(terminated or truncated)
            if ended and t < path.length:
                raise ReplayMismatchError(
                    f"replaying path {path.label!r} from seed {path.seed}: the env ended at step {t},"
                    f" but the path has {path.length} actions"
                )
            if t == path.length and (bool(terminated), bool(truncated)) != (path.terminated, path.truncated) and (
                path.terminated or path.truncated
            ):
                raise ReplayMismatchError(
                    f"replaying path {path.label!r} from seed {path.seed}: it ended terminated={bool(terminated)},"
                    f" truncated={bool(truncated)}, the path says terminated={path.terminated},"
                    f" truncated={path.truncated}"
                )
    finally:
        env.close()


def render_frames(env_id: str, path, start: int = 0, stop: int | None = None, every: int = 1,
                  scale: float = 1.0) -> list[Frame]:
    """Frames of ``path`` at steps ``range(start, stop, every)``; ``stop`` defaults to T + 1.

    ``path`` is a :class:`RenderPath`, a Trajectory or any object with seed, actions, rewards,
    terminated and truncated. Each frame is H x W x 3 uint8 (LunarLander 400 x 600, Acrobot
    500 x 500 at ``scale`` 1).
    """
    path = as_render_path(path)
    path.check_step(start)
    stop = path.length + 1 if stop is None else min(int(stop), path.length + 1)
    if every < 1:
        raise InvalidParameterError(f"every must be >= 1, got {every}")
    return [frame for _, frame in iter_frames_at(env_id, path, range(start, stop, every), scale)]


def render_frame(env_id: str, path, step: int, scale: float = 1.0) -> Frame:
    """The frame at one step (0..T)."""
    path = as_render_path(path)
    path.check_step(step)
    return next(iter_frames_at(env_id, path, [step], scale))[1]
