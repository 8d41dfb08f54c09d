"""A tiny bitmap font in pure numpy: lower-case labels painted into a raster image.

The top-down picture (:mod:`lobby_sim.viz.topdown`) is drawn with numpy alone, so its legend
cannot ask matplotlib or Pillow for text; these 5 x 9 pixel glyphs are enough for its labels.

A glyph cell is :data:`GLYPH_W` columns by :data:`GLYPH_H` rows: rows 0-1 hold ascenders
(``b``, ``d``, ``l``...), rows 2-6 the x-height, rows 7-8 descenders (``g``, ``p``, ``y``...).
Characters are one pixel apart (times the scale).
"""

from __future__ import annotations

import numpy as np

GLYPH_W = 5
"""Glyph width [px at scale 1]."""

GLYPH_H = 9
"""Glyph height, ascender to descender [px at scale 1]."""

X_HEIGHT_CENTRE = 4.5
"""Row (from the glyph's top, scale 1) at the middle of the x-height, for centring icons."""

# One string per glyph: nine rows of five pixels, '#' painted, '.' blank, rows separated by
# spaces (so each glyph stays on one line of source).
_GLYPH_ROWS: dict[str, str] = {
    "a": "..... ..... .###. ....# .#### #...# .#### ..... .....",
    "b": "#.... #.... ####. #...# #...# #...# ####. ..... .....",
    "c": "..... ..... .###. #.... #.... #.... .###. ..... .....",
    "d": "....# ....# .#### #...# #...# #...# .#### ..... .....",
    "e": "..... ..... .###. #...# ##### #.... .###. ..... .....",
    "f": "..##. .#... ####. .#... .#... .#... .#... ..... .....",
    "g": "..... ..... .#### #...# #...# #...# .#### ....# .###.",
    "h": "#.... #.... ####. #...# #...# #...# #...# ..... .....",
    "i": "..#.. ..... .##.. ..#.. ..#.. ..#.. .###. ..... .....",
    "j": "...#. ..... ..##. ...#. ...#. ...#. ...#. #..#. .##..",
    "k": "#.... #.... #..#. #.#.. ##... #.#.. #..#. ..... .....",
    "l": ".##.. ..#.. ..#.. ..#.. ..#.. ..#.. .###. ..... .....",
    "m": "..... ..... ##.#. #.#.# #.#.# #.#.# #.#.# ..... .....",
    "n": "..... ..... ####. #...# #...# #...# #...# ..... .....",
    "o": "..... ..... .###. #...# #...# #...# .###. ..... .....",
    "p": "..... ..... ####. #...# #...# #...# ####. #.... #....",
    "q": "..... ..... .#### #...# #...# #...# .#### ....# ....#",
    "r": "..... ..... #.##. ##..# #.... #.... #.... ..... .....",
    "s": "..... ..... .#### #.... .###. ....# ####. ..... .....",
    "t": ".#... .#... ####. .#... .#... .#..# ..##. ..... .....",
    "u": "..... ..... #...# #...# #...# #..## .##.# ..... .....",
    "v": "..... ..... #...# #...# #...# .#.#. ..#.. ..... .....",
    "w": "..... ..... #...# #...# #.#.# #.#.# .#.#. ..... .....",
    "x": "..... ..... #...# .#.#. ..#.. .#.#. #...# ..... .....",
    "y": "..... ..... #...# #...# #...# #...# .#### ....# .###.",
    "z": "..... ..... ##### ...#. ..#.. .#... ##### ..... .....",
    "-": "..... ..... ..... ..... .###. ..... ..... ..... .....",
    " ": "..... ..... ..... ..... ..... ..... ..... ..... .....",
}

GLYPHS: dict[str, np.ndarray] = {
    ch: np.array([[c == "#" for c in row] for row in rows.split()], bool)
    for ch, rows in _GLYPH_ROWS.items()
}
"""Glyph masks, (GLYPH_H, GLYPH_W) bool per character (lower-case letters, '-', space)."""


def text_width(text: str, scale: int = 1) -> int:
    """Width of ``text`` as :func:`text_mask` paints it [px]."""
    n = len(text)
    return 0 if n == 0 else scale * (n * (GLYPH_W + 1) - 1)


def text_mask(text: str, scale: int = 1) -> np.ndarray:
    """(GLYPH_H * scale, text_width) bool mask of ``text``, each glyph pixel a scale x scale block.

    Args:
        text: lower-case letters, '-' and spaces.
        scale: integer magnification (>= 1).

    Raises:
        ValueError: a character has no glyph, or the scale is below 1.
    """
    scale = int(scale)
    if scale < 1:
        raise ValueError(f"scale: expected an integer >= 1, got {scale}")
    missing = sorted({c for c in text if c not in GLYPHS})
    if missing:
        raise ValueError(f"text: no glyph for {''.join(missing)!r} (have a-z, '-', ' ')")
    mask = np.zeros((GLYPH_H, max(len(text) * (GLYPH_W + 1) - 1, 0)), bool)
    for k, ch in enumerate(text):
        mask[:, k * (GLYPH_W + 1):k * (GLYPH_W + 1) + GLYPH_W] = GLYPHS[ch]
    if scale > 1:
        mask = np.repeat(np.repeat(mask, scale, axis=0), scale, axis=1)
    return mask
