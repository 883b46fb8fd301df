"""Perturbation actions: directions along the axes and diagonals, fixed and adaptive magnitudes."""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from typing import Literal

import numpy as np

ActionKind = Literal["fixed", "adaptive"]


def action_directions(count: int = 18) -> np.ndarray:
    """(count, 3) unit directions: the 6 axes, the 12 diagonals of each axis pair, and for 26 the 8 3-D diagonals.

    The order is fixed (axes, planar diagonals, 3-D diagonals, each lexicographic), so action ``i`` means
    the same direction in every scene, which the contrastive losses rely on.
    """
    if count not in (18, 26):
        raise ValueError(f"count must be 18 or 26, got {count!r}")
    vectors = [v for v in itertools.product((-1, 0, 1), repeat=3) if any(v)]
    axes = [v for v in vectors if sum(map(abs, v)) == 1]
    planar = [v for v in vectors if sum(map(abs, v)) == 2]
    spatial = [v for v in vectors if sum(map(abs, v)) == 3]
    chosen = axes + planar + (spatial if count == 26 else [])
    directions = np.array(chosen, dtype=np.float64)
    return directions / np.linalg.norm(directions, axis=1, keepdims=True)


@dataclass(frozen=True)
class Action:
    """One perturbation of the referrant.

    Attributes:
        kind: "fixed" (the scene's fixed magnitude) or "adaptive" (magnitude = centre distance).
        direction: (3,) unit direction in the anchor frame: the anchor's rotation turns it into the world
            frame (sampled scenes have an unrotated anchor, so there the two are the same).
        magnitude: commanded distance [m].
    """

    kind: ActionKind
    direction: np.ndarray
    magnitude: float

    @property
    def displacement(self) -> np.ndarray:
        """(3,) commanded displacement in the anchor frame [m]."""
        return self.magnitude * np.asarray(self.direction)

    @property
    def one_hot(self) -> np.ndarray:
        """(2,) [fixed, adaptive] indicator, the paper's action-type input."""
        return np.array([1.0, 0.0]) if self.kind == "fixed" else np.array([0.0, 1.0])


def make_actions(*, fixed_magnitude: float, centre_distance: float, directions: int = 18, adaptive: bool = True) -> list[Action]:
    """The actions of one scene: every direction at the fixed magnitude, then (if ``adaptive``) every
    direction at the centre distance."""
    if fixed_magnitude <= 0 or centre_distance <= 0:
        raise ValueError(f"magnitudes must be > 0, got fixed {fixed_magnitude} and centre distance {centre_distance}")
    unit = action_directions(directions)
    actions = [Action("fixed", d, float(fixed_magnitude)) for d in unit]
    if adaptive:
        actions += [Action("adaptive", d, float(centre_distance)) for d in unit]
    return actions
