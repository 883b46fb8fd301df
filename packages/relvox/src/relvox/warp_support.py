"""Warp, initialised once for the whole workspace (the sensor's ray casting, relsim's physics)."""

from __future__ import annotations

import contextlib
import functools
import os
import sys
from collections.abc import Iterator
from typing import Any


@functools.cache
def init_warp(device: str = "cpu") -> Any:
    """Import and initialise warp without its start-up banner; returns the ``warp`` module.

    The first caller's device decides how: for "cpu", the CUDA-driver warning that warp's native library
    prints on machines without a GPU is silenced (CPU work needs no driver); any CUDA device keeps it.
    """
    import warp as wp

    wp.config.log_level = wp.LOG_WARNING
    if device == "cpu":
        with _c_stderr_silenced():
            wp.init()
    else:
        wp.init()
    return wp


@contextlib.contextmanager
def _c_stderr_silenced() -> Iterator[None]:
    sys.stderr.flush()
    saved = os.dup(2)
    try:
        with open(os.devnull, "wb") as devnull:
            os.dup2(devnull.fileno(), 2)
        yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)
