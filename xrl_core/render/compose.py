"""Composition of grid frames: header, borders, labels, counters and badges over the panels' frames."""

from __future__ import annotations

from collections.abc import Iterator, Sequence

import numpy as np

from xrl_core.envs.spec import get_env_spec
from xrl_core.foundations.errors import StepOutOfRangeError
from xrl_core.render import layout as L
from xrl_core.render.frames import render_frame
from xrl_core.render.panels import _panel_frames
from xrl_core.render.plan import GridPlan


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


def grid_frame(plan: GridPlan, k: int) -> np.ndarray:
    """Frame ``k`` of ``plan`` alone (e.g. for a slider), equal to the k-th of :func:`iter_grid_frames`."""
    if not isinstance(k, (int, np.integer)) or not 0 <= k < plan.n_frames:
        raise StepOutOfRangeError(f"frame {k} is outside the video, which has frames 0..{plan.n_frames - 1}")

    panels = [render_frame(plan.env_id, p, plan.panel_step(i, int(k)), plan.panel_scale) for i, p in enumerate(plan.paths)]
    return _Compositor(plan).frame(int(k), panels)
