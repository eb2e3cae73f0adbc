"""Where everything sits in a grid frame, and the drawing of labels, counters and badges.

A grid frame is a header bar over ``rows x columns`` panels. Each panel is framed by a border and
stacks, top to bottom: a label strip in the panel's colour, the env frame (scaled), and a status
strip with the step counter and the cumulative return. A footer strip under the panels stays
empty, so a video player's controls never cover a counter. The canvas is padded to multiples of 16,
the macroblock size H.264 needs, so encoders never resize it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from PIL import Image, ImageDraw, ImageFont

MACRO_BLOCK = 16
BORDER = 3
GAP = 4
HEADER_H = 24
LABEL_H = 22
STATUS_H = 20
# Under the panels: room for a browser's video controls, which would otherwise cover the counters.
FOOTER_H = 40
MAX_PANELS = 12

BACKGROUND = (24, 24, 24)
HEADER_BG = (48, 48, 48)
STATUS_BG = (36, 36, 36)
TEXT_LIGHT = (240, 240, 240)
TEXT_DARK = (16, 16, 16)
# The branch point: border of every panel and the header turn this colour on the split frame.
ACCENT = (255, 215, 0)
ORIGINAL_COLOR = (235, 235, 235)
# Okabe-Ito colours (distinguishable with colour-blindness), without yellow: that is the accent.
BRANCH_COLORS = (
    (86, 180, 233), (230, 159, 0), (0, 158, 115), (204, 121, 167),
    (213, 94, 0), (0, 114, 178), (150, 150, 150), (170, 220, 120),
)


def panel_color(index: int) -> tuple[int, int, int]:
    """Panel 0 is the original; branches cycle through :data:`BRANCH_COLORS`."""
    return ORIGINAL_COLOR if index == 0 else BRANCH_COLORS[(index - 1) % len(BRANCH_COLORS)]


def default_columns(n_panels: int) -> int:
    """Up to three side by side; four as 2 x 2; more in rows of three (9 -> 3 x 3)."""
    if n_panels <= 3:
        return n_panels
    if n_panels == 4:
        return 2
    return 3 if n_panels <= 9 else 4


def pad_to(n: int, block: int = MACRO_BLOCK) -> int:
    return int(math.ceil(n / block) * block)


@dataclass(frozen=True)
class Box:
    x: int
    y: int
    w: int
    h: int

    def slice(self) -> tuple[slice, slice]:
        return slice(self.y, self.y + self.h), slice(self.x, self.x + self.w)


@dataclass(frozen=True)
class GridLayout:
    """Pixel geometry of a grid of ``n_panels`` panels whose env frames are ``content_w x content_h``."""

    n_panels: int
    columns: int
    content_w: int
    content_h: int

    @property
    def rows(self) -> int:
        return int(math.ceil(self.n_panels / self.columns))

    @property
    def panel_w(self) -> int:
        return self.content_w + 2 * BORDER

    @property
    def panel_h(self) -> int:
        return LABEL_H + self.content_h + STATUS_H + 2 * BORDER

    @property
    def used_w(self) -> int:
        return GAP + self.columns * (self.panel_w + GAP)

    @property
    def used_h(self) -> int:
        return HEADER_H + GAP + self.rows * (self.panel_h + GAP) + FOOTER_H

    @property
    def width(self) -> int:
        return pad_to(self.used_w)

    @property
    def height(self) -> int:
        return pad_to(self.used_h)

    def header(self) -> Box:
        return Box(0, 0, self.width, HEADER_H)

    def panel(self, i: int) -> Box:
        """The whole panel i, border included; panels fill rows left to right."""
        row, col = divmod(i, self.columns)
        return Box(GAP + col * (self.panel_w + GAP), HEADER_H + GAP + row * (self.panel_h + GAP), self.panel_w, self.panel_h)

    def label(self, i: int) -> Box:
        p = self.panel(i)
        return Box(p.x + BORDER, p.y + BORDER, self.content_w, LABEL_H)

    def content(self, i: int) -> Box:
        """Where panel i's env frame is pasted, exactly ``content_w x content_h``."""
        p = self.panel(i)
        return Box(p.x + BORDER, p.y + BORDER + LABEL_H, self.content_w, self.content_h)

    def status(self, i: int) -> Box:
        p = self.panel(i)
        return Box(p.x + BORDER, p.y + BORDER + LABEL_H + self.content_h, self.content_w, STATUS_H)


@lru_cache(maxsize=8)
def font(size: int):
    try:
        return ImageFont.load_default(size=size)
    except (TypeError, ValueError, OSError):  # Pillow without FreeType: the fixed bitmap font
        return ImageFont.load_default()


def _fit(draw, text: str, fnt, max_w: int) -> str:
    if draw.textlength(text, font=fnt) <= max_w:
        return text
    while text and draw.textlength(text + "…", font=fnt) > max_w:
        text = text[:-1]
    return text + "…"


@lru_cache(maxsize=4096)
def text_strip(w: int, h: int, bg: tuple, fg: tuple, left: str, right: str = "", size: int = 13) -> np.ndarray:
    """A ``h x w`` strip with ``left`` text left-aligned and ``right`` right-aligned; read-only."""
    image = Image.new("RGB", (w, h), bg)
    draw = ImageDraw.Draw(image)
    fnt = font(size)
    pad = 5
    right_w = int(draw.textlength(right, font=fnt)) if right else 0
    y = (h - size) // 2 - 1
    if right:
        draw.text((w - pad - right_w, y), right, font=fnt, fill=fg)
    room = w - 2 * pad - (right_w + 8 if right else 0)
    draw.text((pad, y), _fit(draw, left, fnt, max(room, 0)), font=fnt, fill=fg)
    out = np.asarray(image)
    out.setflags(write=False)
    return out


@lru_cache(maxsize=1024)
def _glyph(char: str, h: int, bg: tuple, fg: tuple, size: int) -> np.ndarray:
    fnt = font(size)
    w = max(1, int(round(fnt.getlength(char))))
    image = Image.new("RGB", (w, h), bg)
    ImageDraw.Draw(image).text((0, (h - size) // 2 - 1), char, font=fnt, fill=fg)
    return np.asarray(image)


def counter_strip(w: int, h: int, bg: tuple, fg: tuple, left: str, right: str = "", size: int = 13) -> np.ndarray:
    """Like :func:`text_strip`, built from cached glyphs: the step and return counters change on
    every frame, and drawing them through FreeType each time cost more than the env frames."""
    out = np.empty((h, w, 3), dtype=np.uint8)
    out[:] = bg
    pad = 5

    def put(text: str, x: int, limit: int) -> None:
        for ch in text:
            g = _glyph(ch, h, bg, fg, size)
            if x < 0 or x + g.shape[1] > limit:  # a panel too narrow for the text (a small --scale) shows less
                return
            out[:, x:x + g.shape[1]] = g
            x += g.shape[1]

    right_w = sum(_glyph(ch, h, bg, fg, size).shape[1] for ch in right)
    if right:
        put(right, w - pad - right_w, w)
    put(left, pad, w - pad - right_w - 8 if right else w - pad)
    return out


@lru_cache(maxsize=64)
def badge(text: str, color: tuple, size: int = 16) -> np.ndarray:
    """A filled box with ``text`` in capitals, pasted over a path's last frame once it has ended."""
    fnt = font(size)
    label = text.upper()
    probe = ImageDraw.Draw(Image.new("RGB", (1, 1)))
    w = int(probe.textlength(label, font=fnt)) + 20
    h = size + 14
    image = Image.new("RGB", (w, h), color)
    draw = ImageDraw.Draw(image)
    draw.rectangle([0, 0, w - 1, h - 1], outline=TEXT_LIGHT, width=2)
    draw.text((10, 6), label, font=fnt, fill=TEXT_LIGHT)
    out = np.asarray(image)
    out.setflags(write=False)
    return out


def paste_centered(canvas: np.ndarray, box: Box, patch: np.ndarray) -> Box:
    """Paste ``patch`` centred in ``box`` (clipped to it); returns where it went."""
    ph, pw = min(patch.shape[0], box.h), min(patch.shape[1], box.w)
    x = box.x + (box.w - pw) // 2
    y = box.y + (box.h - ph) // 2
    canvas[y:y + ph, x:x + pw] = patch[:ph, :pw]
    return Box(x, y, pw, ph)


def fill(canvas: np.ndarray, box: Box, color) -> None:
    canvas[box.slice()] = color


def draw_border(canvas: np.ndarray, box: Box, color, width: int = BORDER) -> None:
    ys, xs = box.slice()
    canvas[box.y:box.y + width, xs] = color
    canvas[box.y + box.h - width:box.y + box.h, xs] = color
    canvas[ys, box.x:box.x + width] = color
    canvas[ys, box.x + box.w - width:box.x + box.w] = color
