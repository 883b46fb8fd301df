"""Parts shared by the default blueprints: the panels, and a 3-D eye that frames a pair."""

from __future__ import annotations

from typing import Any

import rerun.blueprint as rrb

#: Looking at the anchor from the front right, from above: objects are 4-20 cm, actions reach about 0.5 m.
PAIR_EYE = rrb.EyeControls3D(position=(0.3, -0.42, 0.28), look_target=(0.0, 0.0, 0.0), eye_up=(0.0, 0.0, 1.0))
#: The same for the pair voxels (the view is narrower).
VOXEL_EYE = rrb.EyeControls3D(position=(0.3, -0.42, 0.28), look_target=(0.0, 0.0, 0.0), eye_up=(0.0, 0.0, 1.0))


def panels(timeline: str) -> list[Any]:
    """The time panel on ``timeline``, paused, and the selection panel collapsed (hovering still shows values)."""
    return [rrb.TimePanel(timeline=timeline, state="expanded", play_state="paused"), rrb.SelectionPanel(state="collapsed")]
