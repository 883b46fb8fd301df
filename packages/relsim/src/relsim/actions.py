"""Actions on the referrant: pushes along the axes and diagonals (fixed and adaptive magnitudes [m]) and the
release, where the virtual robot lets go and gravity acts (docs/design/physics.md, "The release action")."""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from typing import Literal

import numpy as np

ActionKind = Literal["fixed", "adaptive", "release"]
#: The kinds of push: the robot drives the referrant by a commanded displacement.
PUSH_KINDS = ("fixed", "adaptive")
#: The release's direction (that of gravity, in the anchor frame for an unturned anchor) and magnitude [m]:
#: the robot commands no motion, so the displacement is zero; only the kind says what happens.
RELEASE_DIRECTION = (0.0, 0.0, -1.0)
RELEASE_MAGNITUDE = 0.0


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
        kind: "fixed" (the scene's fixed magnitude), "adaptive" (magnitude = centre distance) or "release"
            (the robot's drives and weight compensation are off for the whole rollout; direction
            ``RELEASE_DIRECTION``, magnitude ``RELEASE_MAGNITUDE``).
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
    def is_release(self) -> bool:
        """Whether the robot lets go in this action (see :func:`release_action`)."""
        return self.kind == "release"

    @property
    def one_hot(self) -> np.ndarray:
        """(2,) [fixed, adaptive] indicator, the paper's action-type input (pushes only)."""
        if self.kind not in PUSH_KINDS:
            raise ValueError(f"the action-type input is that of a push (fixed or adaptive), not of a {self.kind!r} action")
        return np.array([1.0, 0.0]) if self.kind == "fixed" else np.array([0.0, 1.0])


def release_action() -> Action:
    """The release: gravity acts on the referrant for the whole rollout while the anchor stays static."""
    return Action("release", np.array(RELEASE_DIRECTION), RELEASE_MAGNITUDE)


def make_actions(
    *, fixed_magnitude: float, centre_distance: float, directions: int = 18, adaptive: bool = True, release: bool = False
) -> list[Action]:
    """The actions of one scene: every direction at the fixed magnitude, then (if ``adaptive``) every
    direction at the centre distance, then (if ``release``) one release. The release comes last, so that
    the pushes keep their indices and every scene of a batch runs its release in the same rollout."""
    if fixed_magnitude <= 0 or centre_distance <= 0:
        raise ValueError(f"magnitudes must be > 0, got fixed {fixed_magnitude} and centre distance {centre_distance}")
    unit = action_directions(directions)
    actions = [Action("fixed", d, float(fixed_magnitude)) for d in unit]
    if adaptive:
        actions += [Action("adaptive", d, float(centre_distance)) for d in unit]
    if release:
        actions.append(release_action())
    return actions
