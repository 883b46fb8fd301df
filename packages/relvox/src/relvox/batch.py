"""Batched voxelization of primitive pairs in torch, on any device ("cpu", "cuda:N").

In float64 the grids are bit-identical to the CPU path's (:mod:`relvox.voxelize`): the host (numpy) makes the
poses, bounds and index windows by the CPU path's formulas and buckets objects by shape and window; the device
(torch) evaluates the inside tests and scatters into the dense (..., L, W, H) output. Lengths in m.
torch is imported when these functions are called, not with relvox. Details: docs/design/sensor.md.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from relvox.checks import positive_int, probability
from relvox.grid import Grid
from relvox.pose import Pose
from relvox.scene import SceneObject, transformed_bounds_array
from relvox.shapes import Cuboid, Cylinder, Shape, Sphere, cuboid_inside, cylinder_inside, sphere_inside
from relvox.voxelize import (
    Outside,
    body_coordinates,
    index_window,
    pair_coverage,
    pair_frame,
    pose_in_grid,
)

if TYPE_CHECKING:
    import torch

#: Integer codes of the shapes the batched path supports.
PRIMITIVE_CODES: dict[type[Shape], int] = {Cuboid: 0, Cylinder: 1, Sphere: 2}
#: Per code, the parameter columns (see :func:`primitive_parameters`) that hold the body-frame half
#: extents along x, y, z; ``-half, half`` equals the shape's ``local_bounds()``.
_HALF_EXTENT_COLUMNS = np.array([[0, 1, 2], [0, 0, 1], [0, 0, 0]])
#: Per code, the inside test of :mod:`relvox.shapes` and how many parameters it takes.
_INSIDE_TESTS: tuple[tuple[Any, int], ...] = ((cuboid_inside, 3), (cylinder_inside, 2), (sphere_inside, 1))
#: Most window voxels evaluated in one go: bounds device memory (about ten temporaries of this length).
_CHUNK_VOXELS = 1 << 24
#: What one more bucket costs, in voxel evaluations, per device type (docs/design/sensor.md says why).
_BUCKET_OVERHEAD_VOXELS = {"cpu": 1 << 14}
_DEFAULT_BUCKET_OVERHEAD_VOXELS = 1 << 22


def _import_torch() -> Any:
    try:
        import torch
    except ImportError:  # pragma: no cover - torch is a workspace dependency
        raise ImportError("relvox's batched path needs torch: pip install 'torch>=2.4'") from None
    return torch


#: Per primitive type, its three parameters (see :func:`primitive_parameters`) as plain numbers [m].
_PRIMITIVE_PARAMETERS: dict[type[Shape], Callable[[Any], tuple[float, float, float]]] = {
    Cuboid: lambda shape: (0.5 * shape.size[0], 0.5 * shape.size[1], 0.5 * shape.size[2]),
    Cylinder: lambda shape: (shape.radius, 0.5 * shape.height, 0.0),
    Sphere: lambda shape: (shape.radius, 0.0, 0.0),
}


def _primitive_row(shape: Shape) -> tuple[int, float, float, float]:
    """(code, three parameters) of a primitive as plain numbers (see :func:`primitive_parameters`)."""
    # Exact types first: isinstance against the shapes (abc classes) costs more than the rest of a row.
    kind = type(shape) if type(shape) in PRIMITIVE_CODES else next((k for k in PRIMITIVE_CODES if isinstance(shape, k)), None)
    if kind is not None:
        return PRIMITIVE_CODES[kind], *_PRIMITIVE_PARAMETERS[kind](shape)
    raise ValueError(
        f"the batched voxelizer supports {', '.join(c.kind for c in PRIMITIVE_CODES)}; got {shape.kind!r} "
        "(use relvox.voxelize for it)"
    )


def primitive_parameters(shape: Shape) -> tuple[int, np.ndarray]:
    """(code, (3,) parameters) of a primitive: cuboid half sizes; cylinder (radius, half height, 0); sphere (radius, 0, 0)."""
    code, *parameters = _primitive_row(shape)
    return code, np.array(parameters)


@dataclass(frozen=True)
class _Primitives:
    """B primitive objects as arrays, posed in the world frame.

    Attributes:
        codes: (B,) int64 :data:`PRIMITIVE_CODES`.
        params: (B, 3) parameters [m] (see :func:`primitive_parameters`).
        local_bounds: (B, 2, 3) body-frame bounds [min, max] [m], equal to ``shape.local_bounds()``.
        positions: (B, 3) body origins [m].
        rotations: (B, 3, 3) body -> world rotations.
    """

    codes: np.ndarray
    params: np.ndarray
    local_bounds: np.ndarray
    positions: np.ndarray
    rotations: np.ndarray

    @classmethod
    def gather(cls, objects: Sequence[SceneObject]) -> _Primitives:
        """Read the objects with plain attribute reads (the poses were validated when they were made)."""
        rows = np.array([_primitive_row(obj.shape) for obj in objects], dtype=np.float64).reshape(-1, 4)
        codes, params = rows[:, 0].astype(np.int64), rows[:, 1:]
        half = np.take_along_axis(params, _HALF_EXTENT_COLUMNS[codes], axis=1)
        positions = np.array([obj.pose.position for obj in objects], dtype=np.float64).reshape(-1, 3)
        rotations = np.array([obj.pose.rotation for obj in objects], dtype=np.float64).reshape(-1, 3, 3)
        return cls(codes, params, np.stack([-half, half], axis=1), positions, rotations)


def _pair_poses(objects: _Primitives) -> tuple[np.ndarray, np.ndarray]:
    """Positions (2B, 3) [m] and rotations (2B, 3, 3) of interleaved (anchor, referrant) objects in their
    pair grids' frames (:func:`relvox.voxelize.pair_frame`: the anchor's bounding-box centre, world axes).

    The frames do not rotate, so :func:`relvox.voxelize.pose_in_grid` reduces to ``(p - c, R)``, exactly:
    its matmuls multiply by ones and zeros, which round nothing.
    """
    anchor = slice(0, None, 2)
    bounds = transformed_bounds_array(objects.local_bounds[anchor], objects.positions[anchor], objects.rotations[anchor])
    centres = bounds.mean(axis=-2)  # as relvox.voxelize.anchor_centre: (lower + upper) / 2
    return objects.positions - np.repeat(centres, 2, axis=0), objects.rotations


def _grid_poses(objects: Sequence[SceneObject], grids: Sequence[Grid], primitives: _Primitives) -> tuple[np.ndarray, np.ndarray]:
    """Positions (B, 3) [m] and rotations (B, 3, 3) of ``objects[b]`` in ``grids[b]``'s frame."""
    frames = [grid.frame for grid in grids]
    if all(np.array_equal(frame.rotation, np.eye(3)) for frame in frames):  # translation only: exact, as in _pair_poses
        return primitives.positions - np.array([frame.position for frame in frames]), primitives.rotations
    poses = [pose_in_grid(obj, grid) for obj, grid in zip(objects, grids, strict=True)]
    return np.array([pose.position for pose in poses]), np.array([pose.rotation for pose in poses])


@dataclass(frozen=True)
class _Windows:
    """Voxel index windows ``[lows, highs)`` ((B, 3) int64) of B objects on one grid layout.

    ``reaching`` (B,) marks boxes that reach past the grid; ``evaluated`` (B,) those with a window
    (the others may leave the grid and lie wholly outside it: their masks stay empty).
    """

    lows: np.ndarray
    highs: np.ndarray
    reaching: np.ndarray
    evaluated: np.ndarray


def _index_windows(
    primitives: _Primitives,
    positions: np.ndarray,
    rotations: np.ndarray,
    layout: Grid,
    *,
    outside: Outside,
    may_leave: np.ndarray,
) -> _Windows:
    """The CPU path's ``within_grid``, ``overlaps_grid`` and ``index_window`` for all objects at once.

    Raises what :func:`relvox.voxelize.index_window` raises, for the first object it would raise for.
    """
    if outside not in ("clip", "error"):
        raise ValueError(f"outside must be 'clip' or 'error', got {outside!r}")
    bounds = transformed_bounds_array(primitives.local_bounds, positions, rotations)
    low, high = bounds[:, 0], bounds[:, 1]
    lower, upper = layout.lower, layout.upper
    within = np.all(low >= lower, axis=1) & np.all(high <= upper, axis=1)
    overlaps = np.all(high > lower, axis=1) & np.all(low < upper, axis=1)
    skipped = may_leave & ~within & ~overlaps & (outside == "clip")
    dims = np.array(layout.shape)
    lows = np.clip(np.floor((low - lower) / layout.voxel_size).astype(np.int64), 0, dims)
    highs = np.clip(np.floor((high - lower) / layout.voxel_size).astype(np.int64) + 1, 0, dims)
    failing = ~skipped & (np.any(highs <= lows, axis=1) | (~within & (outside == "error")))
    if failing.any():
        b = int(np.argmax(failing))
        # The CPU path on this one object raises the error, with its message.
        index_window(primitives.local_bounds[b], Pose(positions[b], rotations[b]), layout, outside=outside, name=f"object {b}")
        raise AssertionError(f"object {b}: the batched and CPU index windows disagree")  # pragma: no cover
    lows[skipped] = highs[skipped] = 0
    return _Windows(lows, highs, ~within, ~skipped)


@dataclass(frozen=True)
class _Chunk:
    """Objects evaluated together: one shape code, one window of ``window`` (x, y, z) voxels."""

    code: int
    members: np.ndarray  # (n,) object indices
    window: tuple[int, int, int]


def _cheapest_split(windows: list[list[int]], counts: list[int], overhead: int) -> list[int]:
    """Cut points ``0 = c0 < c1 < ... = C`` of C ordered classes (per-axis max window, object count) into
    runs minimising ``overhead`` per run plus, per run, objects x voxels of the run's per-axis max window."""
    best, cut = [0] + [math.inf] * len(windows), [0] * (len(windows) + 1)
    for stop in range(1, len(windows) + 1):
        shape, count = [0, 0, 0], 0
        for start in range(stop - 1, -1, -1):
            shape = [max(a, b) for a, b in zip(shape, windows[start], strict=True)]
            count += counts[start]
            cost = best[start] + overhead + count * shape[0] * shape[1] * shape[2]
            if cost < best[stop]:
                best[stop], cut[stop] = cost, start
    cuts = [len(windows)]
    while cuts[-1] > 0:
        cuts.append(cut[cuts[-1]])
    return cuts[::-1]


def _buckets(extents: np.ndarray, overhead: int) -> list[tuple[np.ndarray, tuple[int, int, int]]]:
    """Split objects with (m, 3) window extents into buckets (object rows, shared window): padding every
    object to the batch's largest window would let a few large objects inflate the work of all.

    Objects are sorted by window volume and grouped into half-octave volume classes; the cheapest split of
    the classes into contiguous runs (:func:`_cheapest_split`) makes the buckets.
    """
    if len(extents) == 0:
        return []
    volumes = extents.prod(axis=1)
    order = np.argsort(-volumes, kind="stable")
    classes = np.floor(2.0 * np.log2(volumes[order]))
    starts = np.flatnonzero(np.r_[True, classes[1:] != classes[:-1]])
    ends = np.r_[starts[1:], len(order)]
    windows = np.maximum.reduceat(extents[order], starts, axis=0)
    cuts = _cheapest_split(windows.tolist(), (ends - starts).tolist(), overhead)
    buckets = []
    for i, j in itertools.pairwise(cuts):
        nx, ny, nz = (int(n) for n in windows[i:j].max(axis=0))
        buckets.append((order[starts[i] : ends[j - 1]], (nx, ny, nz)))
    return buckets


def _chunks(codes: np.ndarray, windows: _Windows, overhead: int) -> list[_Chunk]:
    """The evaluated objects as chunks of one code and window, at most :data:`_CHUNK_VOXELS` voxels each."""
    chunks = []
    extents = windows.highs - windows.lows
    for code in range(len(_INSIDE_TESTS)):
        members = np.flatnonzero(windows.evaluated & (codes == code))
        for rows, window in _buckets(extents[members], overhead):
            objects, step = members[rows], max(1, _CHUNK_VOXELS // math.prod(window))
            chunks += [_Chunk(code, objects[s : s + step], window) for s in range(0, len(objects), step)]
    return chunks


@dataclass(frozen=True)
class _Plan:
    """A batch ready for the device, built on the host by :func:`_plan`, run by :func:`_run`.

    Only per-object rows travel; the device builds each chunk's per-axis arrays itself. The output is a
    flat bool vector of R rows of L*W*H voxels.

    Attributes:
        layout: the grid layout shared by all objects.
        num_rows: R.
        chunks: the evaluated objects, whose columns in ``floats`` and ``ints`` follow one another.
        floats: (15, E) float64, per evaluated object: position in the grid frame (3) [m], then entry
            R[a, i] of its rotation in row 3 + 3a + i, then its parameters (3) [m].
        ints: (11, E) int64, per evaluated object: first voxel index of its chunk's window (3), its own
            window's lows (3) and highs (3), the flat address of its output row, and the offset from that
            row to its union row.
        centres: (L + W + H,) float64 voxel centres along x, y, z [m] (:meth:`relvox.grid.Grid.axis_centers`).
        sub: (samples,) float64 sub-point offsets [m], as the CPU path makes them.
        need: sub-points inside that make a voxel occupied.
        union: whether objects are also or-ed into their union rows.
        reaching: (B,) bool, objects whose bounding box reaches past the grid.
    """

    layout: Grid
    num_rows: int
    chunks: list[_Chunk]
    floats: np.ndarray
    ints: np.ndarray
    centres: np.ndarray
    sub: np.ndarray
    need: int
    union: bool
    reaching: np.ndarray


def _plan(
    primitives: _Primitives,
    positions: np.ndarray,
    rotations: np.ndarray,
    layout: Grid,
    rows: np.ndarray,
    union_rows: np.ndarray | None,
    *,
    num_rows: int,
    outside: Outside,
    samples: int,
    fill_threshold: float,
    may_leave: np.ndarray,
    overhead: int,
) -> _Plan:
    """Plan writing object b (posed in the grid frame: ``positions``, ``rotations``) into output row
    ``rows[b]`` and, if given, or-ing it into row ``union_rows[b]``."""
    samples = positive_int("samples", samples)
    if probability("fill_threshold", fill_threshold) == 0.0:
        raise ValueError("fill_threshold must be in (0, 1], got 0")
    windows = _index_windows(primitives, positions, rotations, layout, outside=outside, may_leave=may_leave)
    chunks = _chunks(primitives.codes, windows, overhead)
    order = np.concatenate([chunk.members for chunk in chunks] or [np.zeros(0, dtype=np.int64)])
    window = np.repeat(np.array([chunk.window for chunk in chunks]).reshape(-1, 3), [len(c.members) for c in chunks], axis=0)
    # Windows start early enough to end inside the grid, so that every window position is a distinct voxel.
    starts = np.minimum(windows.lows[order], np.array(layout.shape) - window)
    base = rows * layout.num_voxels
    shift = (union_rows * layout.num_voxels - base) if union_rows is not None else np.zeros_like(base)
    floats = np.concatenate([positions[order].T, rotations[order].reshape(-1, 9).T, primitives.params[order].T])
    ints = np.concatenate([starts.T, windows.lows[order].T, windows.highs[order].T, base[None, order], shift[None, order]])
    return _Plan(
        layout=layout,
        num_rows=num_rows,
        chunks=chunks,
        floats=floats,
        ints=ints,
        centres=np.concatenate([layout.axis_centers(a) for a in range(3)]),
        # Sub-point offsets as in the CPU path, so that both round identically.
        sub=((np.arange(samples) + 0.5) / samples - 0.5) * layout.voxel_size,
        need=math.ceil(fill_threshold * samples**3),  # count >= threshold, for integer counts
        union=union_rows is not None,
        reaching=windows.reaching,
    )


def _axis_offsets(
    torch: Any, centres: torch.Tensor, index: torch.Tensor, lows: torch.Tensor, highs: torch.Tensor, positions: torch.Tensor,
    sub: torch.Tensor,
) -> torch.Tensor:  # fmt: skip
    """Float64 (samples, n, S) voxel-centre offsets [m] from the body origins along one axis, of the window
    positions ``index`` (n, S), given the grid's voxel centres along the axis, the objects' own windows
    ``[lows, highs)`` and their positions ((n,) each). Positions outside an object's own window get NaN,
    which no inside test accepts."""
    # As relvox.voxelize._window_occupancy: grid.axis_centers(...) - position, then + the sub-point offset.
    offsets = centres[index] - positions[:, None]
    own = (index >= lows[:, None]) & (index < highs[:, None])
    return torch.where(own, offsets, math.nan)[None] + sub[:, None, None]


def _chunk_occupancy(torch: Any, chunk: _Chunk, offsets: list[torch.Tensor], entries: torch.Tensor, need: int) -> torch.Tensor:
    """Boolean (n, Sx, Sy, Sz) occupancy of a chunk's windows, from its per-axis offsets ((samples, n, S)
    each, see :func:`_axis_offsets`) and its (12, n) rotation entries and parameters."""
    n, (sx, sy, sz), samples = len(chunk.members), chunk.window, len(offsets[0])
    dx = offsets[0].view(samples, n, sx, 1, 1).unbind(0)
    dy = offsets[1].view(samples, n, 1, sy, 1).unbind(0)
    dz = offsets[2].view(samples, n, 1, 1, sz).unbind(0)
    values = entries.reshape(12, n, 1, 1, 1).unbind(0)
    rotation = (values[0:3], values[3:6], values[6:9])  # rotation[a][i] = R[a, i], per object
    inside_test, arity = _INSIDE_TESTS[chunk.code]
    params = values[9 : 9 + arity]
    hits = (inside_test(*body_coordinates(ox, oy, oz, rotation), *params) for ox in dx for oy in dy for oz in dz)
    if samples == 1:
        return next(hits)  # a count of 0 or 1 reaches need (1) where the centre is inside
    count = torch.zeros((n, sx, sy, sz), dtype=torch.uint8 if samples**3 < 256 else torch.int32, device=entries.device)
    for hit in hits:
        count += hit
    return count >= need


def _run(plan: _Plan, out: torch.Tensor, *, dtype: Any) -> np.ndarray:
    """Evaluate a plan into ``out`` (the flat (R * L*W*H,) bool output from :func:`_zeros`); return the (B,)
    bool array of the objects that occupy at least one voxel."""
    torch = _import_torch()
    dtype = torch.float64 if dtype is None else dtype
    device = out.device
    floats, ints, sub = (torch.from_numpy(a).to(device) for a in (plan.floats, plan.ints, plan.sub))
    centres = torch.from_numpy(plan.centres).to(device).split(list(plan.layout.shape))
    _, width, height = plan.layout.shape
    occupied, start = [], 0
    for chunk in plan.chunks:
        n = len(chunk.members)
        f, i = floats[:, start : start + n], ints[:, start : start + n]
        start += n
        index = [i[a, :, None] + torch.arange(chunk.window[a], device=device) for a in range(3)]
        # Offsets in float64 (exactly the CPU path's), then rounded once to the evaluation dtype.
        offsets = [_axis_offsets(torch, centres[a], index[a], i[3 + a], i[6 + a], f[a], sub).to(dtype) for a in range(3)]
        inside = _chunk_occupancy(torch, chunk, offsets, f[3:].to(dtype), plan.need)
        sx, sy, sz = chunk.window
        flat = (i[9, :, None] + index[0] * (width * height)).view(n, sx, 1, 1)
        flat = (flat + (index[1] * height).view(n, 1, sy, 1)) + index[2].view(n, 1, 1, sz)
        out.scatter_(0, flat.view(-1), inside.view(-1))  # each window position is a distinct voxel of the row
        if plan.union:
            # Occupied voxels also go to the union row, where anchor and referrant may both write (True); the
            # others rewrite the False they just wrote to their own row. No two writes disagree, and none
            # pile onto one address (as they would onto a spare element).
            flat = torch.where(inside, flat + i[10].view(n, 1, 1, 1), flat)
            out.scatter_(0, flat.view(-1), inside.view(-1))
        occupied.append(inside.view(n, -1).any(dim=1))
    flags = np.zeros(len(plan.reaching), dtype=bool)
    if plan.chunks:
        flags[np.concatenate([chunk.members for chunk in plan.chunks])] = torch.cat(occupied).cpu().numpy()
    return flags


def _zeros(count: int, device: Any) -> torch.Tensor:
    """The flat (count,) bool output, zeroed. Made before the plan: on a GPU its memset (3 MB a pair, the
    largest single kernel) is queued at once and runs while the host plans."""
    torch = _import_torch()
    return torch.zeros(count, dtype=torch.bool, device=device)


def _bucket_overhead(device: Any) -> int:
    torch = _import_torch()
    return _BUCKET_OVERHEAD_VOXELS.get(torch.device(device).type, _DEFAULT_BUCKET_OVERHEAD_VOXELS)


def voxelize_objects(
    objects: Sequence[SceneObject],
    grids: Sequence[Grid],
    *,
    device: str = "cpu",
    dtype: Any = None,
    outside: Outside = "clip",
    samples: int = 1,
    fill_threshold: float = 0.5,
) -> torch.Tensor:
    """Boolean (B, L, W, H) occupancy of ``objects[b]`` on ``grids[b]`` (all grids share one layout).

    Args:
        device: torch device to evaluate on.
        dtype: float dtype of the coordinates; float64 (the default) matches the CPU path bit for bit,
            float32 is faster on GPUs and may flip voxels whose centre lies within ~1e-7 m of a surface.
        outside, samples, fill_threshold: see :func:`relvox.voxelize.voxelize`.
    """
    layout = _common_layout(grids, len(objects))
    primitives = _Primitives.gather(objects)
    positions, rotations = _grid_poses(objects, grids, primitives)
    batch = len(objects)
    out = _zeros(batch * layout.num_voxels, device)
    plan = _plan(
        primitives, positions, rotations, layout, np.arange(batch), None, num_rows=batch, outside=outside, samples=samples,
        fill_threshold=fill_threshold, may_leave=np.zeros(batch, dtype=bool), overhead=_bucket_overhead(device),
    )  # fmt: skip
    _run(plan, out, dtype=dtype)
    return out.view(batch, *layout.shape)


def _common_layout(grids: Sequence[Grid], count: int) -> Grid:
    if count == 0 or count != len(grids):
        raise ValueError(f"need one grid per object and at least one object, got {count} and {len(grids)}")
    layout = grids[0]
    if any(g.shape != layout.shape or g.voxel_size != layout.voxel_size or g.origin != layout.origin for g in grids):
        raise ValueError("all grids of a batch must share shape, voxel_size and origin (frames may differ)")
    return layout


def _plan_pairs(
    pairs: Sequence[tuple[SceneObject, SceneObject]],
    layout: Grid,
    *,
    device: Any,
    outside: Outside,
    samples: int,
    fill_threshold: float,
) -> _Plan:
    """The host half of :func:`pair_grids_batch`: row 3b + 1 holds anchor b, 3b + 2 referrant b, 3b their union."""
    if len(pairs) == 0:
        raise ValueError("need at least one pair")
    primitives = _Primitives.gather([obj for pair in pairs for obj in pair])
    positions, rotations = _pair_poses(primitives)
    rows = 3 * np.repeat(np.arange(len(pairs)), 2) + np.tile([1, 2], len(pairs))
    return _plan(
        primitives, positions, rotations, layout, rows, rows - rows % 3, num_rows=3 * len(pairs), outside=outside,
        samples=samples, fill_threshold=fill_threshold, may_leave=np.tile([False, True], len(pairs)),
        overhead=_bucket_overhead(device),
    )  # fmt: skip


def pair_grids_batch(
    pairs: Sequence[tuple[SceneObject, SceneObject]],
    *,
    grid: Grid | None = None,
    device: str = "cpu",
    dtype: Any = None,
    outside: Outside = "clip",
    samples: int = 1,
    fill_threshold: float = 0.5,
    return_coverage: bool = False,
) -> Any:
    """Boolean (B, 3, L, W, H) relation inputs of (anchor, referrant) pairs, as :func:`relvox.pair_grid` gives
    (translation only, centred on the anchor's bounding box; a referrant wholly outside leaves its
    channel empty); with ``return_coverage`` also the (B,) float64 coverage of each referrant, as
    ``pair_grid(..., return_coverage=True)`` gives it (1.0 where its box lies in the grid; the others
    counted on the host).

    ``samples`` / ``fill_threshold`` supersample as in :func:`relvox.voxelize.voxelize` (coarse grids need
    it for small objects). Raises ``ValueError`` where the CPU path does: an anchor that occupies no
    voxel, or a referrant that lies within the grid and occupies none.
    """
    layout = grid if grid is not None else Grid.centered()
    out = _zeros(3 * len(pairs) * layout.num_voxels, device)
    plan = _plan_pairs(pairs, layout, device=device, outside=outside, samples=samples, fill_threshold=fill_threshold)
    occupied = _run(plan, out, dtype=dtype)
    # An empty channel is an error unless it is a referrant that reaches past the grid.
    empty = ~occupied & ~(plan.reaching & np.tile([False, True], len(pairs)))
    if empty.any():
        b, which = divmod(int(np.argmax(empty)), 2)
        raise ValueError(f"{('anchor', 'referrant')[which]} of pair {b} occupies no voxel of the grid")
    grids = out.view(len(pairs), 3, *layout.shape)
    if not return_coverage:
        return grids
    coverage = np.ones(len(pairs))
    # Only a referrant whose box reaches past the grid can have voxels outside it: those are counted on the host.
    for b in np.flatnonzero(plan.reaching[1::2]).tolist():
        anchor, referrant = pairs[b]
        placed = layout.with_frame(pair_frame(anchor))
        inside = int(grids[b, 2].sum())
        coverage[b] = pair_coverage(referrant, placed, inside, samples=samples, fill_threshold=fill_threshold)
    return grids, coverage
