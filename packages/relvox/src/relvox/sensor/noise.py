"""A depth-camera noise model with named, seeded parameters.

The effects follow what consumer depth cameras (structured light, stereo, ToF) show and what the paper
reports for its 5-camera TSDF setup: depth-dependent Gaussian noise, missing pixels at grazing angles and
at depth discontinuities, random dropouts, instance masks that bleed across object boundaries, and a
small error in each camera's calibrated pose.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, fields, replace
from typing import Any

import numpy as np

from relvox.checks import non_negative, probability
from relvox.sensor.camera import Camera
from relvox.sensor.render import NO_RETURN_ID, TABLE_ID, DepthFrames


@dataclass(frozen=True)
class DepthNoise:
    """Noise parameters; :meth:`at_level` scales them all (0 = perfect sensor, 1 = these defaults).

    Attributes:
        sigma_base: depth noise standard deviation at zero range [m].
        sigma_per_m2: growth of that deviation with the square of the z-depth [m / m^2]
            (sigma(z) = sigma_base + sigma_per_m2 * z^2, the usual axial model for structured light).
        grazing_cosine: pixels whose ray meets the surface at a cosine below this are lost.
        edge_jump: a depth step to a neighbouring pixel larger than this [m] marks a depth edge.
        edge_dropout: probability that a depth-edge pixel is lost.
        dropout: probability that any pixel is lost.
        mask_bleed_px: radius [px] within which instance ids bleed across boundaries.
        mask_bleed: probability that a pixel near a boundary takes a neighbour's id.
        extrinsic_translation: standard deviation of each camera's calibration position error [m].
        extrinsic_rotation: standard deviation of each camera's calibration rotation error [rad].
    """

    sigma_base: float = 0.001
    sigma_per_m2: float = 0.0025
    grazing_cosine: float = 0.2
    edge_jump: float = 0.02
    edge_dropout: float = 0.6
    dropout: float = 0.01
    mask_bleed_px: int = 2
    mask_bleed: float = 0.4
    extrinsic_translation: float = 0.002
    extrinsic_rotation: float = 0.002

    def __post_init__(self) -> None:
        for name in ("sigma_base", "sigma_per_m2", "edge_jump", "extrinsic_translation", "extrinsic_rotation"):
            non_negative(f"noise.{name}", getattr(self, name))
        for name in ("grazing_cosine", "edge_dropout", "dropout", "mask_bleed"):
            probability(f"noise.{name}", getattr(self, name))
        if (
            isinstance(self.mask_bleed_px, bool)
            or not isinstance(self.mask_bleed_px, (int, np.integer))
            or self.mask_bleed_px < 0
        ):
            raise ValueError(f"noise.mask_bleed_px must be a non-negative integer, got {self.mask_bleed_px!r}")

    @classmethod
    def at_level(cls, level: float) -> DepthNoise:
        """The defaults with every magnitude and probability scaled by ``level`` (probabilities capped at 1)."""
        level = non_negative("noise level", level)
        defaults = cls()
        scaled: dict[str, Any] = {}
        for field in fields(cls):
            if field.name in ("edge_jump", "mask_bleed_px"):
                continue  # thresholds and radii, not magnitudes
            value = getattr(defaults, field.name) * level
            scaled[field.name] = (
                min(value, 1.0) if field.name in ("grazing_cosine", "edge_dropout", "dropout", "mask_bleed") else value
            )
        return replace(defaults, **scaled)

    def perturb_cameras(self, cameras: Sequence[Camera], rng: np.random.Generator) -> list[Camera]:
        """The poses the fusion believes: each camera's pose with its calibration error."""
        return [
            c.perturbed(rng, translation_sigma=self.extrinsic_translation, rotation_sigma=self.extrinsic_rotation)
            for c in cameras
        ]

    def apply(self, frames: DepthFrames, rng: np.random.Generator) -> DepthFrames:
        """Noisy copies of noise-free frames (lost pixels get depth 0 and id -1)."""
        depth = frames.depth.astype(np.float64)
        hit = frames.ids != NO_RETURN_ID
        sigma = self.sigma_base + self.sigma_per_m2 * depth**2
        noisy = depth + rng.standard_normal(depth.shape) * sigma
        lost = ~hit | (noisy <= 0)
        lost |= hit & (frames.incidence < self.grazing_cosine)
        lost |= _depth_edges(depth, hit, self.edge_jump) & (rng.random(depth.shape) < self.edge_dropout)
        lost |= rng.random(depth.shape) < self.dropout
        ids = _bleed_ids(frames.ids, self.mask_bleed_px, self.mask_bleed, rng)
        ids = np.where(lost, NO_RETURN_ID, ids).astype(np.int16)
        return DepthFrames(
            np.where(lost, 0.0, noisy).astype(np.float32), ids, np.where(lost, 0.0, frames.incidence).astype(np.float32)
        )


def _shifted(image: np.ndarray, dy: int, dx: int, fill: float) -> np.ndarray:
    """``image`` moved by (dy, dx) pixels along its last two axes, with ``fill`` where nothing moved in."""
    out = np.full_like(image, fill)
    height, width = image.shape[-2:]
    out[..., max(dy, 0) : height + min(dy, 0), max(dx, 0) : width + min(dx, 0)] = image[
        ..., max(-dy, 0) : height + min(-dy, 0), max(-dx, 0) : width + min(-dx, 0)
    ]
    return out


def _depth_edges(depth: np.ndarray, hit: np.ndarray, jump: float) -> np.ndarray:
    """Pixels whose depth differs from a 4-neighbour's by more than ``jump``, or that border a no-return pixel."""
    edges = np.zeros(depth.shape, dtype=bool)
    for dy, dx in ((0, 1), (0, -1), (1, 0), (-1, 0)):
        neighbour = _shifted(depth, dy, dx, 0.0)
        neighbour_hit = _shifted(hit, dy, dx, False)
        edges |= hit & (~neighbour_hit | (np.abs(depth - neighbour) > jump))
    return edges


def _bleed_ids(ids: np.ndarray, radius: int, probability_: float, rng: np.random.Generator) -> np.ndarray:
    """Segmentation noise: with some probability a pixel takes the id of a random pixel within ``radius``,
    where that differs and is an object or the table (so masks grow and shrink along their boundaries)."""
    if radius == 0 or probability_ == 0.0:
        return ids.copy()
    out = ids.copy()
    dy = rng.integers(-radius, radius + 1, ids.shape)
    dx = rng.integers(-radius, radius + 1, ids.shape)
    k, row, column = np.indices(ids.shape)
    height, width = ids.shape[-2:]
    neighbour = ids[k, np.clip(row + dy, 0, height - 1), np.clip(column + dx, 0, width - 1)]
    take = (neighbour != ids) & (neighbour >= TABLE_ID) & (ids != NO_RETURN_ID) & (rng.random(ids.shape) < probability_)
    out[take] = neighbour[take]
    return out
