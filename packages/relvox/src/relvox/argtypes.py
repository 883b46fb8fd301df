"""argparse value types shared by the workspace's command lines: numbers within bounds, clear messages."""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable


def bounded(
    kind: type, *, minimum: float | None = None, maximum: float | None = None, exclusive_minimum: bool = False
) -> Callable[[str], float]:
    """An argparse ``type`` that parses ``kind`` (int or float) and checks ``minimum <= value <= maximum``
    (``minimum < value`` with ``exclusive_minimum``); floats must be finite."""

    def parse(text: str) -> float:
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be {'an integer' if kind is int else 'a number'}, got {text!r}") from None
        if kind is float and not math.isfinite(value):
            raise argparse.ArgumentTypeError(f"must be finite, got {text}")
        if minimum is not None and (value <= minimum if exclusive_minimum else value < minimum):
            raise argparse.ArgumentTypeError(f"must be {'>' if exclusive_minimum else '>='} {minimum}, got {text}")
        if maximum is not None and value > maximum:
            raise argparse.ArgumentTypeError(f"must be <= {maximum}, got {text}")
        return value

    return parse
