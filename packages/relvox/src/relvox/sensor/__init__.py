"""Noisy multi-camera perception: ray-cast depth cameras, a depth noise model and TSDF fusion.

:class:`Sensor` runs the whole chain, scene -> per-object voxel masks, as the paper's real setup did
(5 depth cameras fused by TSDF, scene decomposition known).
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from relvox.grid import Grid
from relvox.scene import SceneObject
from relvox.sensor.camera import Camera, default_rig
from relvox.sensor.fusion import FusedScene, fuse
from relvox.sensor.noise import DepthNoise
from relvox.sensor.render import NO_RETURN_ID, TABLE_ID, DepthFrames, render

__all__ = [
    "NO_RETURN_ID",
    "TABLE_ID",
    "Camera",
    "DepthFrames",
    "DepthNoise",
    "FusedScene",
    "Observation",
    "Sensor",
    "SensorConfig",
    "default_rig",
    "fuse",
    "render",
    "workspace_grid",
]


def workspace_grid(*, half_width: float = 0.5, height: float = 0.5, voxel_size: float = 0.01, table_height: float = 0.0) -> Grid:
    """The table-top grid: x, y in +-``half_width`` and z from the table up ``height`` [m], world-aligned."""
    return Grid.from_bounds((-half_width, -half_width, table_height), (half_width, half_width, table_height + height), voxel_size)


@dataclass(frozen=True)
class SensorConfig:
    """Everything that defines a sensor run; ``seed`` fixes the noise.

    Attributes:
        cameras: the true camera poses and intrinsics (default: 5 around the table).
        noise: the noise model (default level 1; ``DepthNoise.at_level(0)`` is a perfect sensor).
        truncation: TSDF truncation [m].
        table_height: z of the table plane [m], or None for no table.
        seed: seed of the noise.
        device: the device of the ray casting (a warp device) and of the fusion.
    """

    cameras: tuple[Camera, ...] = field(default_factory=lambda: tuple(default_rig()))
    noise: DepthNoise = field(default_factory=DepthNoise)
    truncation: float = 0.015
    table_height: float | None = 0.0
    seed: int = 0
    device: str = "cpu"


@dataclass(frozen=True)
class Observation:
    """One pass of the sensor: the noisy frames, the believed camera poses, the fused volume and the
    seconds each stage took ("render", "noise", "fuse")."""

    frames: DepthFrames
    believed_cameras: tuple[Camera, ...]
    fused: FusedScene
    seconds: dict[str, float]

    @property
    def masks(self) -> np.ndarray:
        """(N, L, W, H) boolean per-object masks."""
        return self.fused.masks


class Sensor:
    """Scene in, per-object voxel masks out, through rendered depth, noise and TSDF fusion."""

    def __init__(self, config: SensorConfig | None = None) -> None:
        self.config = config if config is not None else SensorConfig()

    def observe(self, objects: Sequence[SceneObject], grid: Grid, *, seed: int | None = None) -> Observation:
        """Observe ``objects`` and fuse onto ``grid``; ``seed`` overrides the config's noise seed."""
        config = self.config
        rng = np.random.default_rng(config.seed if seed is None else seed)
        start = time.perf_counter()
        clean = render(objects, config.cameras, table_height=config.table_height, device=config.device)
        rendered = time.perf_counter()
        frames = config.noise.apply(clean, rng)
        believed = tuple(config.noise.perturb_cameras(config.cameras, rng))
        noised = time.perf_counter()
        fused = fuse(frames, believed, grid, num_objects=len(objects), truncation=config.truncation, device=config.device)
        seconds = {"render": rendered - start, "noise": noised - rendered, "fuse": time.perf_counter() - noised}
        return Observation(frames, believed, fused, seconds)
