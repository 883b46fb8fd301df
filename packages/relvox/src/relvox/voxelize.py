"""Object-centric voxelization on the CPU (numpy, vectorised over the object's bounding window).

A voxel is occupied when its centre lies inside the solid (``samples=1``), or, with supersampling, when
at least ``fill_threshold`` of its ``samples**3`` sub-points do. Only the voxels under the object's
bounding box are evaluated, which keeps a 100^3 pair at a few milliseconds on one core.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal, overload

import numpy as np

from relvox.checks import positive_int, probability
from relvox.features import mask_box, mask_index_bounds
from relvox.grid import Grid
from relvox.pose import Pose
from relvox.scene import SceneObject, transformed_bounds

#: What to do with an object that extends past the grid: keep the part inside, or raise.
Outside = Literal["clip", "error"]
#: Channels of a pair grid, in order.
PAIR_CHANNELS: tuple[str, ...] = ("both", "anchor", "referrant")
#: Most objects a scene grid's uint8 id channel can hold (0 is empty space).
MAX_SCENE_OBJECTS = 255


def pose_in_grid(obj: SceneObject, grid: Grid) -> Pose:
    """The object's body frame expressed in the grid frame."""
    return grid.frame.inverse().compose(obj.pose)


def index_window(
    local_bounds: np.ndarray, pose: Pose, grid: Grid, *, outside: Outside, name: str
) -> tuple[np.ndarray, np.ndarray]:
    """Voxel index range ``[lo, hi)`` (two (3,) int arrays) of the voxels that the posed box can touch.

    Raises ``ValueError`` when the box leaves the grid and ``outside="error"``, or when it lies wholly
    outside the grid.
    """
    if outside not in ("clip", "error"):
        raise ValueError(f"outside must be 'clip' or 'error', got {outside!r}")
    bounds = transformed_bounds(local_bounds, pose)
    if outside == "error" and (np.any(bounds[0] < grid.lower) or np.any(bounds[1] > grid.upper)):
        raise ValueError(
            f"{name} extends outside the grid: its bounds {np.round(bounds, 4).tolist()} m are not within "
            f"{np.round(grid.lower, 4).tolist()}..{np.round(grid.upper, 4).tolist()} m (pass outside='clip' to crop it)"
        )
    lo = np.floor((bounds[0] - grid.lower) / grid.voxel_size).astype(np.int64)
    hi = np.floor((bounds[1] - grid.lower) / grid.voxel_size).astype(np.int64) + 1
    dims = np.array(grid.shape)
    lo, hi = np.clip(lo, 0, dims), np.clip(hi, 0, dims)
    if np.any(hi <= lo):
        raise ValueError(f"{name} lies entirely outside the grid (bounds {np.round(bounds, 4).tolist()} m)")
    return lo, hi


def body_coordinates(dx: Any, dy: Any, dz: Any, rotation: Sequence[Sequence[Any]]) -> tuple[Any, Any, Any]:
    """Body-frame coordinates R^T (p - t) from per-axis offsets ``p - t`` that broadcast against each other.

    ``rotation[a][i]`` holds entry (a, i) of R as a scalar or a broadcastable array. The products are
    written out (no matmul) so that numpy and torch round identically: the CPU and batched paths give
    the same grids bit for bit.
    """
    return tuple(dx * rotation[0][i] + dy * rotation[1][i] + dz * rotation[2][i] for i in range(3))


def _window_occupancy(
    obj: SceneObject, pose: Pose, grid: Grid, lo: np.ndarray, hi: np.ndarray, samples: int, fill_threshold: float
) -> np.ndarray:
    """Boolean occupancy of the voxels ``lo..hi`` (shape hi - lo)."""
    rotation = pose.rotation.tolist()
    offsets = ((np.arange(samples) + 0.5) / samples - 0.5) * grid.voxel_size
    centres = [grid.axis_centers(a, int(lo[a]), int(hi[a])) - pose.position[a] for a in range(3)]
    count = np.zeros(tuple(hi - lo), dtype=np.int32)
    for ox in offsets:
        dx = (centres[0] + ox)[:, None, None]
        for oy in offsets:
            dy = (centres[1] + oy)[None, :, None]
            for oz in offsets:
                dz = (centres[2] + oz)[None, None, :]
                count += obj.shape.contains_xyz(*body_coordinates(dx, dy, dz, rotation))
    return count >= fill_threshold * samples**3


def voxelize(
    obj: SceneObject,
    grid: Grid,
    *,
    outside: Outside = "clip",
    samples: int = 1,
    fill_threshold: float = 0.5,
    name: str = "object",
    allow_empty: bool = False,
) -> np.ndarray:
    """Boolean (L, W, H) occupancy of ``obj`` on ``grid``.

    Args:
        obj: the object, posed in the world frame.
        grid: the grid (its ``frame`` places it in the world).
        outside: "clip" keeps the part inside the grid; "error" raises if any part is outside.
        samples: sub-points per axis and voxel (1 = centre sampling).
        fill_threshold: fraction of sub-points that must be inside for the voxel to count (0, 1].
        name: how error messages call the object.
        allow_empty: with ``outside="clip"``, an object that reaches past the grid may leave it empty
            (wholly outside, or only its empty bounding-box corner inside) instead of raising.

    Raises:
        ValueError: the object is outside the grid (see ``outside`` and ``allow_empty``) or, lying within
            the grid, occupies no voxel at all (thinner than a voxel).
    """
    samples = positive_int("samples", samples)
    if probability("fill_threshold", fill_threshold) == 0.0:
        raise ValueError("fill_threshold must be in (0, 1], got 0")
    pose = pose_in_grid(obj, grid)
    partly_outside = not within_grid(obj, grid)
    if allow_empty and partly_outside and outside == "clip" and not overlaps_grid(obj, grid):
        return np.zeros(grid.shape, dtype=bool)
    lo, hi = index_window(obj.shape.local_bounds(), pose, grid, outside=outside, name=name)
    block = _window_occupancy(obj, pose, grid, lo, hi, samples, fill_threshold)
    if not block.any():
        if allow_empty and partly_outside:
            return np.zeros(grid.shape, dtype=bool)
        raise ValueError(
            f"{name} occupies no voxel of the {grid.voxel_size} m grid (it is thinner than a voxel there); "
            "use a finer grid, or samples > 1 with a lower fill_threshold"
        )
    out = np.zeros(grid.shape, dtype=bool)
    out[lo[0] : hi[0], lo[1] : hi[1], lo[2] : hi[2]] = block
    return out


def anchor_centre(anchor: SceneObject) -> np.ndarray:
    """(3,) world-frame centre [m] of the anchor's axis-aligned bounding box: the point a pair grid is
    centred on. For the primitives it is the body origin; for a knife it is not (its origin is where the
    blade meets the handle). Sensed masks use the same point, the middle of the mask's voxel bounds."""
    return transformed_bounds(anchor.shape.local_bounds(), anchor.pose).mean(axis=0)


def pair_frame(anchor: SceneObject, *, remove_yaw: bool = False) -> Pose:
    """The frame of a pair grid: at the centre of the anchor's bounding box, with the world's axes.

    The paper only translates (the anchor "centered at (0, 0, 0)"), and voxel masks from a sensor carry
    no heading, so translation-only is the default and the same rule serves simulated and sensed pairs.
    ``remove_yaw`` turns the frame by the anchor's heading instead (about world z), centred on the
    anchor's bounding box in that turned frame: an opt-in for yaw-invariant inputs.
    """
    if not remove_yaw:
        return Pose(anchor_centre(anchor), np.eye(3))
    heading = anchor.pose.heading_frame()
    local = heading.inverse().compose(anchor.pose)
    centre = transformed_bounds(anchor.shape.local_bounds(), local).mean(axis=0)
    return Pose(heading.transform_points(centre), heading.rotation)


def _lattice_window(obj: SceneObject, grid: Grid) -> Grid:
    """A grid on ``grid``'s voxel lattice (same frame, voxel size and voxel positions) that covers ``obj``."""
    bounds = transformed_bounds(obj.shape.local_bounds(), pose_in_grid(obj, grid))
    lower = np.floor((bounds[0] - grid.lower) / grid.voxel_size) - 1
    upper = np.ceil((bounds[1] - grid.lower) / grid.voxel_size) + 1
    nx, ny, nz = (int(n) for n in upper - lower)
    return Grid((nx, ny, nz), grid.voxel_size, tuple(grid.lower + lower * grid.voxel_size), grid.frame)


def overlaps_grid(obj: SceneObject, grid: Grid) -> bool:
    """Whether the object's bounding box reaches into the grid at all."""
    bounds = transformed_bounds(obj.shape.local_bounds(), pose_in_grid(obj, grid))
    return bool(np.all(bounds[1] > grid.lower) and np.all(bounds[0] < grid.upper))


def within_grid(obj: SceneObject, grid: Grid) -> bool:
    """Whether the object's bounding box lies wholly inside the grid."""
    bounds = transformed_bounds(obj.shape.local_bounds(), pose_in_grid(obj, grid))
    return bool(np.all(bounds[0] >= grid.lower) and np.all(bounds[1] <= grid.upper))


@overload
def pair_grid(
    anchor: SceneObject,
    referrant: SceneObject,
    *,
    grid: Grid | None = None,
    remove_yaw: bool = False,
    outside: Outside = "clip",
    samples: int = 1,
    fill_threshold: float = 0.5,
    return_coverage: Literal[False] = ...,
) -> np.ndarray: ...


@overload
def pair_grid(
    anchor: SceneObject,
    referrant: SceneObject,
    *,
    grid: Grid | None = None,
    remove_yaw: bool = False,
    outside: Outside = "clip",
    samples: int = 1,
    fill_threshold: float = 0.5,
    return_coverage: Literal[True],
) -> tuple[np.ndarray, float]: ...


def pair_grid(
    anchor: SceneObject,
    referrant: SceneObject,
    *,
    grid: Grid | None = None,
    remove_yaw: bool = False,
    outside: Outside = "clip",
    samples: int = 1,
    fill_threshold: float = 0.5,
    return_coverage: bool = False,
) -> np.ndarray | tuple[np.ndarray, float]:
    """The relation input: a boolean (3, L, W, H) grid centred on the anchor (see :func:`pair_frame`).

    Channels follow :data:`PAIR_CHANNELS`: both masks, the anchor's, the referrant's. A referrant that
    reaches past the grid is clipped, and one wholly outside it leaves its channel empty (the pair is
    farther apart than the grid spans); ``return_coverage`` also returns the fraction of the
    referrant's voxels that lie inside the grid (1.0 all, 0.0 none), the flag downstream models use.

    Args:
        grid: layout in the pair frame (its ``frame`` is replaced); default the paper's 100^3 at 1 cm.
        remove_yaw: turn the grid by the anchor's heading (default: translation only, as the paper).
        outside: "clip" (default) or "error": raise if either object reaches past the grid.
        samples, fill_threshold: see :func:`voxelize`.
    """
    layout = grid if grid is not None else Grid.centered()
    placed = layout.with_frame(pair_frame(anchor, remove_yaw=remove_yaw))
    anchor_mask = voxelize(anchor, placed, name="anchor", outside=outside, samples=samples, fill_threshold=fill_threshold)
    referrant_mask = voxelize(
        referrant, placed, name="referrant", allow_empty=True, outside=outside, samples=samples, fill_threshold=fill_threshold
    )
    stacked = np.stack([anchor_mask | referrant_mask, anchor_mask, referrant_mask])
    if not return_coverage:
        return stacked
    return stacked, pair_coverage(referrant, placed, int(referrant_mask.sum()), samples=samples, fill_threshold=fill_threshold)


def pair_coverage(referrant: SceneObject, placed: Grid, inside: int, *, samples: int = 1, fill_threshold: float = 0.5) -> float:
    """The fraction of the referrant's voxels that lie in the pair grid ``placed`` (the layout in the pair
    frame), given the ``inside`` voxels of its channel: 1.0 for a referrant whose bounding box lies in the
    grid, else its voxels on the same lattice counted over a window that holds it whole."""
    if within_grid(referrant, placed):
        # Counting again on the window could round a face that lies on voxel centres the other way.
        return 1.0
    window = _lattice_window(referrant, placed)
    total = int(voxelize(referrant, window, name="referrant", samples=samples, fill_threshold=fill_threshold).sum())
    return inside / total


def scene_channels(
    masks: np.ndarray,
    *,
    labels: Sequence[str | None] = (),
    ids: bool = False,
    label_names: Sequence[str] = (),
) -> np.ndarray:
    """Stack per-object masks into the baselines' scene input, a uint8 (C, L, W, H) array.

    Channel 0 is occupancy (any object); with ``ids`` channel 1 holds 1-based object ids (0 = empty;
    where masks overlap, the later object's id wins); then one mask channel per name in ``label_names``
    for the objects whose label matches (e.g. knife / food / distractor, or the block to remove).

    Args:
        masks: boolean (N, L, W, H) object masks, ground truth or from the sensor.
        labels: N labels (None for unlabelled objects); needed only with ``label_names``.
    """
    masks = np.asarray(masks)
    if masks.ndim != 4 or masks.dtype != bool:
        raise ValueError(f"masks must be a boolean (N, L, W, H) array, got {masks.dtype} {masks.shape}")
    if len(masks) == 0:
        raise ValueError("masks must hold at least one object")
    if len(masks) > MAX_SCENE_OBJECTS:
        raise ValueError(f"a scene grid holds at most {MAX_SCENE_OBJECTS} objects, got {len(masks)}")
    if label_names and len(labels) != len(masks):
        raise ValueError(f"labels must have one entry per mask ({len(masks)}), got {len(labels)}")
    channels = [masks.any(axis=0).astype(np.uint8)]
    if ids:
        id_channel = np.zeros(masks.shape[1:], dtype=np.uint8)
        for index, mask in enumerate(masks):
            id_channel[mask] = index + 1
        channels.append(id_channel)
    for label_name in label_names:
        selected = [mask for mask, label in zip(masks, labels, strict=True) if label == label_name]
        channel = np.any(selected, axis=0) if selected else np.zeros(masks.shape[1:], dtype=bool)
        channels.append(channel.astype(np.uint8))
    return np.stack(channels)


def scene_grid(
    objects: Sequence[SceneObject],
    grid: Grid,
    *,
    ids: bool = False,
    label_names: Sequence[str] = (),
    outside: Outside = "clip",
) -> np.ndarray:
    """Ground-truth scene input for the baselines: :func:`scene_channels` of each object's :func:`voxelize`."""
    masks = np.stack([voxelize(obj, grid, outside=outside, name=f"object {i}") for i, obj in enumerate(objects)])
    return scene_channels(masks, labels=[obj.label for obj in objects], ids=ids, label_names=label_names)


def pair_grid_from_masks(
    anchor_mask: np.ndarray,
    referrant_mask: np.ndarray,
    scene: Grid,
    *,
    grid: Grid | None = None,
    samples: int = 1,
    fill_threshold: float = 0.5,
    return_coverage: bool = False,
) -> np.ndarray | tuple[np.ndarray, float]:
    """Relation input for objects known only as voxel masks (e.g. from the sensor), (3, L, W, H) bool.

    The same rule as :func:`pair_grid`: translation only, centred on the anchor's bounding box, here the
    middle of its voxel bounds, snapped to the scene's voxel corners, so that a pair grid of the scene's
    voxel size samples the scene exactly (nearest voxel, no blur). Each pair voxel tests the scene voxels
    under its ``samples**3`` sub-points and is occupied when ``fill_threshold`` of them are, the rule
    :func:`voxelize` applies to exact shapes (so coarser pair grids match the simulated ones). Where the
    pair grid reaches past the scene grid it is empty. ``return_coverage`` also returns the fraction of
    the referrant's voxels inside the pair grid (1.0 all, 0.0 none), as :func:`pair_grid` does.
    """
    samples = positive_int("samples", samples)
    if probability("fill_threshold", fill_threshold) == 0.0:
        raise ValueError("fill_threshold must be in (0, 1], got 0")
    for name, mask in (("anchor_mask", anchor_mask), ("referrant_mask", referrant_mask)):
        scene.check_array(name, mask, leading=0)
        if not mask.any():
            raise ValueError(f"{name} is empty")
    layout = grid if grid is not None else Grid.centered()
    bounds = mask_index_bounds(anchor_mask)
    centre_index = np.round(0.5 * (bounds[0] + bounds[1] + 1)).astype(np.int64)  # a voxel corner
    centre = scene.lower + centre_index * scene.voxel_size
    offsets = ((np.arange(samples) + 0.5) / samples - 0.5) * layout.voxel_size
    count = np.zeros((2, *layout.shape), dtype=np.int32)
    for sub in itertools.product(offsets, repeat=3):
        axes = [np.floor((centre[a] + layout.axis_centers(a) + sub[a] - scene.lower[a]) / scene.voxel_size) for a in range(3)]
        inside = [(index >= 0) & (index < scene.shape[a]) for a, index in enumerate(axes)]
        clipped = [np.clip(index, 0, scene.shape[a] - 1).astype(np.int64) for a, index in enumerate(axes)]
        valid = inside[0][:, None, None] & inside[1][None, :, None] & inside[2][None, None, :]
        for channel, mask in enumerate((anchor_mask, referrant_mask)):
            count[channel] += mask[np.ix_(*clipped)] & valid
    anchor_out, referrant_out = count >= fill_threshold * samples**3
    stacked = np.stack([anchor_out | referrant_out, anchor_out, referrant_out])
    if not return_coverage:
        return stacked
    return stacked, _mask_coverage(referrant_mask, scene, centre, layout)


@dataclass(frozen=True)
class MaskPairPlan:
    """What the pair grids of many ordered pairs of one scene's masks are made from (host side).

    Attributes:
        pairs: (anchor, referrant) object indices; by_anchor: anchor -> the numbers of its pairs.
        boxes: object -> inclusive (low, high) voxel bounds of its mask.
        indices: anchor -> per axis the (samples, layout length) scene voxel index of every sub-point
            (may lie outside the scene); minimum: the sub-points a pair voxel needs.
        layout: the pair grid; coverage: (P,) share of each referrant's voxels inside its anchor's window.
    """

    pairs: list[tuple[int, int]]
    by_anchor: dict[int, list[int]]
    boxes: dict[int, tuple[np.ndarray, np.ndarray]]
    indices: dict[int, list[np.ndarray]]
    minimum: int
    layout: Grid
    coverage: np.ndarray


def mask_pair_plan(
    masks: np.ndarray,
    scene: Grid,
    *,
    pairs: Sequence[tuple[int, int]] | None = None,
    grid: Grid | None = None,
    samples: int = 1,
    fill_threshold: float = 0.5,
) -> MaskPairPlan:
    """The plan of :func:`pair_grids_from_masks` (its arguments); checks them."""
    samples = positive_int("samples", samples)
    if probability("fill_threshold", fill_threshold) == 0.0:
        raise ValueError("fill_threshold must be in (0, 1], got 0")
    scene.check_array("masks", masks, leading=1)
    if masks.dtype != bool:
        raise ValueError(f"masks must be boolean, got {masks.dtype}")
    count = len(masks)
    if pairs is None:
        pairs = [(i, j) for i in range(count) for j in range(count) if i != j]
    pairs = [(int(i), int(j)) for i, j in pairs]
    used = sorted({k for pair in pairs for k in pair})
    if any(not 0 <= k < count for k in used):
        raise ValueError(f"pairs name objects outside 0..{count - 1}")
    boxes = {}
    for k in used:
        box = mask_box(masks[k])
        if box is not None:
            boxes[k] = (box[0], box[1])
    empty = [k for k in used if k not in boxes]
    if empty:
        raise ValueError(f"the masks of objects {empty} are empty")
    layout = grid if grid is not None else Grid.centered()
    offsets = ((np.arange(samples) + 0.5) / samples - 0.5) * layout.voxel_size
    by_anchor: dict[int, list[int]] = {}
    for number, (anchor, _) in enumerate(pairs):
        by_anchor.setdefault(anchor, []).append(number)
    indices, coverage = {}, np.zeros(len(pairs))
    for anchor, numbers in by_anchor.items():
        low, high = boxes[anchor]
        centre_index = np.round(0.5 * (low + high + 1)).astype(np.int64)  # a voxel corner
        centre = scene.lower + centre_index * scene.voxel_size
        # The scene index of each sub-point: the arithmetic of pair_grid_from_masks, in its order.
        indices[anchor] = [
            np.floor((centre[a] + layout.axis_centers(a)[None, :] + offsets[:, None] - scene.lower[a]) / scene.voxel_size).astype(
                np.int64
            )
            for a in range(3)
        ]
        # Which scene voxels' centres lie in the window, per axis (the reference's float test, separably).
        within = []
        for a in range(3):
            centres = scene.lower[a] + (np.arange(scene.shape[a], dtype=np.float64) + 0.5) * scene.voxel_size - centre[a]
            within.append((centres >= layout.lower[a]) & (centres < layout.upper[a]))
        for number in numbers:
            low, high = boxes[pairs[number][1]]
            block = np.asarray(masks[pairs[number][1]])[low[0] : high[0] + 1, low[1] : high[1] + 1, low[2] : high[2] + 1]
            w0, w1, w2 = (within[a][low[a] : high[a] + 1] for a in range(3))
            inside = np.count_nonzero(block & w0[:, None, None] & w1[None, :, None] & w2[None, None, :])
            coverage[number] = inside / np.count_nonzero(block)
    return MaskPairPlan(pairs, by_anchor, boxes, indices, math.ceil(samples**3 * fill_threshold), layout, coverage)


def pair_grids_from_masks(
    masks: np.ndarray,
    scene: Grid,
    *,
    pairs: Sequence[tuple[int, int]] | None = None,
    grid: Grid | None = None,
    samples: int = 1,
    fill_threshold: float = 0.5,
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`pair_grid_from_masks` of many ordered pairs of one scene's masks at once, bit for bit.

    The sub-point test is separable: a pair voxel's count of occupied sub-points is a sum over the
    ``samples`` sub-points of each axis in turn, and a sub-point outside the scene counts on no axis. So
    each object is sampled once per anchor, one axis at a time, and only over the block of the window
    that its bounding box reaches (:func:`relvox.mask_batch.mask_pair_grids` does the same on a torch device).

    Args:
        masks: (N, L, W, H) bool masks of the scene's objects on ``scene``; the masks in ``pairs`` must not
            be empty.
        pairs: (anchor, referrant) index pairs (default: every ordered pair of distinct objects).
        grid, samples, fill_threshold: as for :func:`pair_grid_from_masks`.

    Returns:
        ((P, 3, l, w, h) bool pair grids, (P,) float64 coverage of the referrant), in ``pairs`` order.
    """
    masks = np.asarray(masks)
    plan = mask_pair_plan(masks, scene, pairs=pairs, grid=grid, samples=samples, fill_threshold=fill_threshold)
    grids = np.zeros((len(plan.pairs), 3, *plan.layout.shape), dtype=bool)
    for anchor, numbers in plan.by_anchor.items():
        members = sorted({anchor, *(plan.pairs[n][1] for n in numbers)})
        occupied = {
            m: _sampled_mask(masks[m], plan.boxes[m], plan.indices[anchor], plan.minimum, plan.layout.shape) for m in members
        }
        for number in numbers:
            anchor_out, referrant_out = occupied[anchor], occupied[plan.pairs[number][1]]
            grids[number] = (anchor_out | referrant_out, anchor_out, referrant_out)
    return grids, plan.coverage


def _sampled_mask(
    mask: np.ndarray, box: tuple[np.ndarray, np.ndarray], indices: Sequence[np.ndarray], needed: int, shape: tuple[int, ...]
) -> np.ndarray:
    """(shape) bool: the layout voxels at least ``needed`` of whose sub-points (scene ``indices`` per axis,
    (samples, layout length) each) fall on the mask. Only the layout voxels whose sub-points reach the
    mask's bounding ``box`` can be occupied, so only that block is sampled, one axis at a time."""
    low, high = box
    block = mask[low[0] : high[0] + 1, low[1] : high[1] + 1, low[2] : high[2] + 1].astype(np.int32)
    spans = []
    for axis in range(3):
        hits = (indices[axis] >= low[axis]) & (indices[axis] <= high[axis])  # (samples, layout length)
        reached = np.flatnonzero(hits.any(axis=0))
        if len(reached) == 0:
            return np.zeros(shape, dtype=bool)
        first, last = int(reached[0]), int(reached[-1]) + 1
        spans.append((first, last))
        total: np.ndarray | None = None
        for sub in range(len(indices[axis])):
            index = indices[axis][sub, first:last] - low[axis]
            inside = hits[sub, first:last]
            part = np.take(block, np.clip(index, 0, high[axis] - low[axis]), axis=axis)
            if not inside.all():
                part = part * inside.reshape([-1 if a == axis else 1 for a in range(3)])
            total = part if total is None else total + part
        assert total is not None, "indices holds at least one sub-point per voxel"
        block = total
    out = np.zeros(shape, dtype=bool)
    out[tuple(slice(first, last) for first, last in spans)] = block >= needed
    return out


def _mask_coverage(mask: np.ndarray, scene: Grid, centre: np.ndarray, layout: Grid) -> float:
    """Fraction of the occupied voxel centres of ``mask`` that lie inside ``layout`` placed at ``centre``."""
    points = scene.index_to_points(np.argwhere(mask)) - centre
    inside = np.all((points >= layout.lower) & (points < layout.upper), axis=1)
    return float(inside.mean())
