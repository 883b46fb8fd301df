"""Colours of the views: one fixed palette, and a colour map for effect values.

Colours are (R, G, B, A) uint8. The map is viridis sampled at nine stops and interpolated linearly,
so no plotting library is needed.
"""

from __future__ import annotations

import numpy as np

ANCHOR = (90, 140, 200, 255)
REFERRANT = (235, 140, 50, 255)
MOVED_REFERRANT = (235, 190, 120, 255)
CONTACT_ACTION = (220, 50, 50, 255)
FREE_ACTION = (60, 180, 90, 255)
OBSERVED = (170, 170, 255, 255)
CONTACT_POINT = (255, 230, 0, 255)
NORMAL = (255, 255, 255, 255)
PATH = (235, 190, 120, 255)
HIGHLIGHT = (255, 255, 255, 255)
GRID = (110, 110, 110, 255)
TOOL = (200, 200, 210, 255)
SKILL = (255, 230, 0, 255)
OBSTACLE = (220, 50, 50, 255)
#: Predictions: right in every seed, wrong in every seed, right in some.
RIGHT = (60, 180, 90, 255)
WRONG = (220, 50, 50, 255)
MIXED = (240, 170, 40, 255)
#: One colour per object of a task scene, by its index (no pure red or green: those mean wrong and right).
OBJECTS = (
    (90, 140, 200, 255),
    (235, 140, 50, 255),
    (150, 110, 200, 255),
    (70, 190, 190, 255),
    (225, 120, 180, 255),
    (170, 170, 70, 255),
    (160, 110, 80, 255),
    (120, 200, 250, 255),
    (250, 210, 120, 255),
    (140, 140, 140, 255),
)


def object_color(index: int) -> tuple[int, int, int, int]:
    """The colour of the ``index``-th object of a task scene (the palette repeats after 10)."""
    return OBJECTS[index % len(OBJECTS)]


_VIRIDIS = np.array(
    [
        (68, 1, 84),
        (72, 40, 120),
        (62, 74, 137),
        (49, 104, 142),
        (38, 130, 142),
        (31, 158, 137),
        (53, 183, 121),
        (109, 205, 89),
        (180, 222, 44),
        (253, 231, 37),
    ],
    dtype=np.float64,
)


def colormap(values: np.ndarray, low: float = 0.0, high: float = 1.0) -> np.ndarray:
    """(N, 4) uint8 viridis colours of (N,) values mapped from [low, high] (clipped); NaN is grey."""
    values = np.asarray(values, dtype=np.float64)
    span = high - low if high > low else 1.0
    t = np.clip((values - low) / span, 0.0, 1.0)
    position = np.nan_to_num(t, nan=0.0) * (len(_VIRIDIS) - 1)
    lower = np.floor(position).astype(int).clip(0, len(_VIRIDIS) - 2)
    fraction = (position - lower)[:, None]
    rgb = _VIRIDIS[lower] * (1 - fraction) + _VIRIDIS[lower + 1] * fraction
    rgb[np.isnan(values)] = 128
    out = np.empty((len(values), 4), dtype=np.uint8)
    out[:, :3] = np.round(rgb).astype(np.uint8)
    out[:, 3] = 255
    return out
