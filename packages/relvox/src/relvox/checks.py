"""Input checks shared by every relvox constructor.

Each check raises :class:`ValueError` naming the offending field, so that bad input never turns into a
silently wrong grid.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np


def positive(name: str, value: float) -> float:
    """Return ``value`` as a float, or raise if it is not a finite number greater than zero."""
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number, got {value!r}") from None
    if not math.isfinite(number) or number <= 0.0:
        raise ValueError(f"{name} must be finite and > 0, got {value!r}")
    return number


def non_negative(name: str, value: float) -> float:
    """Return ``value`` as a float, or raise if it is negative, NaN or infinite."""
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number, got {value!r}") from None
    if not math.isfinite(number) or number < 0.0:
        raise ValueError(f"{name} must be finite and >= 0, got {value!r}")
    return number


def finite_array(name: str, value: object, shape: tuple[int, ...]) -> np.ndarray:
    """Return ``value`` as a float64 array of ``shape``, or raise if its shape is wrong or it holds NaN/inf."""
    try:
        array = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be numeric with shape {shape}, got {value!r}") from None
    if array.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {array.shape}")
    if not np.all(np.isfinite(array)):
        raise ValueError(f"{name} must be finite (no NaN or inf), got {array.tolist()}")
    return array


def non_negative_int(name: str, value: int) -> int:
    """Return ``value``, or raise if it is not a Python integer >= 0 (a bool is not one)."""
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise ValueError(f"{name} must be an integer >= 0, got {value!r}")
    return value


def positive_int(name: str, value: int) -> int:
    """Return ``value`` as an int, or raise if it is not an integer >= 1."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
    return int(value)


def positive_int_triple(name: str, value: int | Sequence[int]) -> tuple[int, int, int]:
    """Return ``value`` (an int or three ints) as three positive ints, or raise."""
    items = (value, value, value) if isinstance(value, (int, np.integer)) else tuple(value)
    if len(items) != 3:
        raise ValueError(f"{name} must be one int or three ints, got {value!r}")
    if any(isinstance(item, bool) or not isinstance(item, (int, np.integer)) or item < 1 for item in items):
        raise ValueError(f"{name} must hold positive integers, got {value!r}")
    return (int(items[0]), int(items[1]), int(items[2]))


def probability(name: str, value: float) -> float:
    """Return ``value`` as a float in [0, 1], or raise."""
    number = non_negative(name, value)
    if number > 1.0:
        raise ValueError(f"{name} must be in [0, 1], got {value!r}")
    return number
