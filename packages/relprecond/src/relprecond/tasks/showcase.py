"""A small unstacking set where the relations decide: a tower of two blocks and one beside it, and the
base (the top falls), the top (nothing moves) or the block beside it (nothing moves) is taken away.

Sizes and offsets vary, so a model must read which block the removed one is to the others. It is the
demo's one measured split (``relprecond reproduce --preset demo``) and the tests' unstacking file.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from relsim.files import replace_when_complete


def _block(size: tuple[float, float, float], position: tuple[float, float, float]) -> dict[str, Any]:
    return {"shape": {"kind": "cuboid", "size": [float(v) for v in size]}, "position": [float(v) for v in position]}


def relations_decide_specs(scenes: int, *, train: int, seed: int = 0) -> list[dict[str, Any]]:
    """``scenes`` scene specs (:mod:`relprecond.tasks.specs`), the first ``train`` of the training part;
    the removed block cycles through base, top and beside (labels False, True, True)."""
    if not 0 < train < scenes:
        raise ValueError(f"train must be in 1..{scenes - 1} of {scenes} scenes, got {train}")
    rng = np.random.default_rng(seed)
    specs = []
    for number in range(scenes):
        h, length = rng.uniform(0.03, 0.045), rng.uniform(0.07, 0.1)
        base = _block((length, 0.05, h), (0.0, 0.0, h / 2))
        top = _block((rng.uniform(0.05, 0.08), 0.05, h), (rng.uniform(-0.015, 0.015), 0.0, 1.5 * h))
        beside = _block((0.05, 0.05, h), (rng.uniform(0.15, 0.25), rng.uniform(-0.1, 0.1), h / 2))
        specs.append({"objects": [base, top, beside], "remove": number % 3, "part": "train" if number < train else "test"})
    return specs


def write_specs(path: Path, specs: list[dict[str, Any]]) -> Path:
    """Write specs as JSON lines (beside ``path``, replacing it when complete)."""
    with replace_when_complete(path) as stream:
        stream.write("".join(json.dumps(spec) + "\n" for spec in specs).encode())
    return path
