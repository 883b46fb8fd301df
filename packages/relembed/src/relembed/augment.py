"""The sensor's errors imitated on exact pair grids, on their device: holes, bleeding, a calibration offset.

Pair grids are (B, 3, L, W, H) in :data:`relvox.PAIR_CHANNELS` order (both, anchor, referrant); distances are in
voxels. Every random draw is a hash of (a key drawn from the caller's generator, the scene's index in its
batch, the voxel), so a scene's errors do not depend on the device or on how a batch is split among ranks.
docs/design/encoder.md says where the default probabilities come from.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from relvox.checks import probability
from relvox.options import option

#: The training augmentations (``relembed train --augment``): none, or the sensor's errors.
AUGMENTATIONS = ("none", "sensor")
#: The six one-voxel steps along the grid axes (x-, x+, y-, y+, z-, z+).
_STEPS = tuple((axis, sign) for axis in range(3) for sign in (-1, 1))
_MASK32 = 0xFFFFFFFF
#: Streams of the keys: one per kind of draw.
_HOLES, _BLEEDING, _OFFSET = range(3)


@dataclass(frozen=True, kw_only=True)
class AugmentConfig:
    """How often each error happens (``relembed train --augment sensor``).

    Attributes:
        hole_probability: an occupied surface voxel (one with an empty 6-neighbour in its own channel) is dropped.
        bleed_probability: a voxel of one object within one voxel (26-neighbourhood) of the other is also set
            in the other's channel, as merged masks do where objects touch.
        offset_probability: per scene, one channel (anchor or referrant, even odds) is shifted by one voxel
            along one of the six axis directions (even odds), as a camera's calibration offset does after fusion.
    """

    hole_probability: float = option(0.3, help="probability that an object's surface voxel is dropped", minimum=0, maximum=1)
    bleed_probability: float = option(
        0.25,
        help="probability that a voxel within one voxel of the other object is also set in its channel",
        minimum=0,
        maximum=1,
    )
    offset_probability: float = option(
        0.45, help="probability per scene that one channel is shifted by one voxel along an axis", minimum=0, maximum=1
    )

    def __post_init__(self) -> None:
        for name in ("hole_probability", "bleed_probability", "offset_probability"):
            probability(name, getattr(self, name))


def augment_grids(
    grids: torch.Tensor, *, config: AugmentConfig, generator: torch.Generator, first_scene: int = 0
) -> torch.Tensor:
    """The pair grids with the sensor's errors, on their device; the input is left as it was.

    Each channel stays within one voxel (Chebyshev) of its object: a scene whose channel is shifted gets no
    bled voxels in that channel, so that the two do not add up. Channel 0 becomes the union of the others.

    Args:
        grids: (B, 3, L, W, H) float or bool pair grids (:data:`relvox.PAIR_CHANNELS`).
        config: the errors' probabilities.
        generator: draws this call's three 32-bit keys (one ``torch.randint`` on its device).
        first_scene: the index of ``grids[0]`` in the batch the keys are for (a rank's slice under torchrun
            gets the errors that its scenes get in the whole batch).

    Returns:
        (B, 3, L, W, H) grids of the input's dtype and memory format.
    """
    if grids.dim() != 5 or grids.shape[1] != 3:
        raise ValueError(f"augment_grids takes (B, 3, L, W, H) pair grids, got shape {tuple(grids.shape)}")
    keys = [int(k) for k in torch.randint(0, 2**32, (3,), generator=generator, device=generator.device).tolist()]
    count = grids.shape[0]
    scenes = torch.arange(first_scene, first_scene + count, dtype=torch.int64)
    objects = grids[:, 1:] != 0  # (B, 2, L, W, H): anchor, referrant
    # The per-scene draws are made on the host (B numbers), so that choosing the shifted scenes needs no sync.
    shifted = _uniform(keys[_OFFSET], scenes, torch.zeros_like(scenes)) < config.offset_probability
    channel = (_uniform(keys[_OFFSET], scenes, torch.ones_like(scenes)) < 0.5).long()
    step = (_uniform(keys[_OFFSET], scenes, torch.full_like(scenes, 2)) * len(_STEPS)).long().clamp_(max=len(_STEPS) - 1)
    out = objects.clone()
    if config.bleed_probability > 0:
        near_other = _dilated(objects.flip(1)) & objects  # a voxel of one object next to the other one
        receives = torch.ones((count, 2), dtype=torch.bool)  # (scene, receiving channel)
        receives[shifted, channel[shifted]] = False  # the channel to be shifted receives nothing
        near_other &= receives.flip(1).to(grids.device)[:, :, None, None, None]  # indexed by the giving channel
        bled = _chosen(near_other, keys[_BLEEDING], first_scene, config.bleed_probability)
        out |= bled.flip(1)
    if config.hole_probability > 0:
        surface = objects & _dilated(~objects, cube=False)
        out &= ~_chosen(surface, keys[_HOLES], first_scene, config.hole_probability)
    for number, (axis, sign) in enumerate(_STEPS):
        for index in (0, 1):
            picked = torch.nonzero(shifted & (channel == index) & (step == number)).flatten().to(grids.device)
            if len(picked):
                out[picked, index] = _moved(out[picked, index], axis=axis, sign=sign)
    result = torch.empty_like(grids)
    result[:, 1:] = out.to(grids.dtype)
    result[:, 0] = (out[:, 0] | out[:, 1]).to(grids.dtype)
    return result


def _mix(values: torch.Tensor) -> torch.Tensor:
    """A 32-bit integer hash (C. Wellons' "hash prospector" constants) of int64 values in [0, 2^32), in int64
    arithmetic that cannot overflow (the factors are below 2^31)."""
    values = values ^ (values >> 16)
    values = (values * 0x21F0AAAD) & _MASK32
    values = values ^ (values >> 15)
    values = (values * 0x735A2D97) & _MASK32
    return values ^ (values >> 15)


def _uniform(key: int, scenes: torch.Tensor, voxels: torch.Tensor) -> torch.Tensor:
    """float32 numbers uniform in [0, 1), one per (scene, voxel) pair of int64 tensors (voxels < 2^32)."""
    hashed = _mix(_mix(_mix(torch.full_like(scenes, key)) ^ (scenes & _MASK32)) ^ voxels)
    return (hashed >> 8).float() * (1.0 / 2**24)


def _chosen(candidates: torch.Tensor, key: int, first_scene: int, chance: float) -> torch.Tensor:
    """(B, ...) bool: each True voxel of ``candidates`` kept with probability ``chance``, by the hash of
    (key, scene index, the voxel's index within its scene)."""
    per_scene = candidates[0].numel()
    flat = torch.nonzero(candidates.reshape(-1)).flatten()
    scenes, voxels = flat // per_scene, flat % per_scene
    keep = _uniform(key, scenes + first_scene, voxels) < chance
    chosen = torch.zeros(candidates.numel(), dtype=torch.bool, device=candidates.device)
    chosen[flat[keep]] = True
    return chosen.view(candidates.shape)


def _dilated(masks: torch.Tensor, *, cube: bool = True) -> torch.Tensor:
    """(B, C, L, W, H) bool: voxels that are True or have a True voxel among their 26 neighbours (``cube``:
    one axis after the other), or among their 6 face neighbours; outside the grid counts as False."""
    out = masks.clone() if cube else torch.zeros_like(masks)
    for dim in (2, 3, 4):
        source = out.clone() if cube else masks
        length = masks.shape[dim]
        out.narrow(dim, 1, length - 1).logical_or_(source.narrow(dim, 0, length - 1))
        out.narrow(dim, 0, length - 1).logical_or_(source.narrow(dim, 1, length - 1))
    return out


def _moved(masks: torch.Tensor, *, axis: int, sign: int) -> torch.Tensor:
    """(S, L, W, H) masks moved by one voxel along grid ``axis`` (1 + axis of the tensor), empty where nothing moved in."""
    out = torch.zeros_like(masks)
    dim = axis + 1
    length = masks.shape[dim]
    if sign > 0:
        out.narrow(dim, 1, length - 1).copy_(masks.narrow(dim, 0, length - 1))
    else:
        out.narrow(dim, 0, length - 1).copy_(masks.narrow(dim, 1, length - 1))
    return out
