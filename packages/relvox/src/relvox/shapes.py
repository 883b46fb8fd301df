"""Object shapes with exact point-inside queries and triangle meshes.

Every shape lives in its own body frame with its origin at the shape's centre (for the knife: where the
blade meets the handle) and answers inside queries exactly: analytic for the primitives, a generalised
winding number for arbitrary meshes. ``contains_xyz`` takes the three coordinates separately and only
uses arithmetic operators, so the same code runs on numpy arrays and on torch tensors (batched path).

All lengths are metres.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np

from relvox.checks import finite_array, positive
from relvox.pose import Pose

if TYPE_CHECKING:  # trimesh is imported lazily: only meshes need it
    import trimesh

#: Segments of the polygon that approximates a cylinder's circle in its mesh.
CYLINDER_SECTIONS = 64
#: Icosphere subdivisions of a sphere's mesh (1280 faces; radial error < 0.2 % of the radius).
SPHERE_SUBDIVISIONS = 3


def cuboid_inside(x: Any, y: Any, z: Any, half_x: Any, half_y: Any, half_z: Any) -> Any:
    """Inside test of an axis-aligned box centred at the origin (boundary counts as inside)."""
    return (abs(x) <= half_x) & (abs(y) <= half_y) & (abs(z) <= half_z)


def cylinder_inside(x: Any, y: Any, z: Any, radius: Any, half_height: Any) -> Any:
    """Inside test of a z-axis cylinder centred at the origin."""
    return (x * x + y * y <= radius * radius) & (abs(z) <= half_height)


def sphere_inside(x: Any, y: Any, z: Any, radius: Any) -> Any:
    """Inside test of a sphere centred at the origin."""
    return x * x + y * y + z * z <= radius * radius


class Shape(ABC):
    """A solid in its own body frame."""

    kind: ClassVar[str]

    @abstractmethod
    def contains_xyz(self, x: Any, y: Any, z: Any) -> Any:
        """Boolean inside test for body-frame coordinates given as three broadcastable arrays [m]."""

    @abstractmethod
    def local_bounds(self) -> np.ndarray:
        """(2, 3) axis-aligned bounds [min, max] of the solid in its body frame [m]."""

    @abstractmethod
    def volume(self) -> float:
        """Volume of the solid [m^3]."""

    @abstractmethod
    def mesh(self) -> trimesh.Trimesh:
        """A closed triangle mesh of the surface in the body frame [m]."""

    @abstractmethod
    def to_spec(self) -> dict[str, Any]:
        """A JSON-compatible description that :func:`shape_from_spec` turns back into this shape."""

    def contains(self, points: np.ndarray) -> np.ndarray:
        """Boolean (...,) inside test for (..., 3) body-frame points [m]."""
        points = np.asarray(points, dtype=np.float64)
        return self.contains_xyz(points[..., 0], points[..., 1], points[..., 2])


@dataclass(frozen=True)
class Cuboid(Shape):
    """A box with edge lengths ``size`` = (x, y, z) [m], centred at its origin."""

    kind: ClassVar[str] = "cuboid"
    size: tuple[float, float, float]

    def __post_init__(self) -> None:
        size = finite_array("cuboid.size", self.size, (3,))
        for axis, value in zip("xyz", size, strict=True):
            positive(f"cuboid.size[{axis}]", value)
        object.__setattr__(self, "size", tuple(float(v) for v in size))

    def contains_xyz(self, x: Any, y: Any, z: Any) -> Any:
        hx, hy, hz = (0.5 * s for s in self.size)
        return cuboid_inside(x, y, z, hx, hy, hz)

    def local_bounds(self) -> np.ndarray:
        half = 0.5 * np.array(self.size)
        return np.stack([-half, half])

    def volume(self) -> float:
        return float(np.prod(self.size))

    def surface_area(self) -> float:
        """Surface area [m^2]."""
        a, b, c = self.size
        return 2.0 * (a * b + b * c + a * c)

    def mesh(self) -> trimesh.Trimesh:
        import trimesh

        return trimesh.creation.box(extents=self.size)

    def to_spec(self) -> dict[str, Any]:
        return {"kind": self.kind, "size": list(self.size)}


@dataclass(frozen=True)
class Cylinder(Shape):
    """An upright cylinder (axis = body z) of ``radius`` and ``height`` [m], centred at its origin."""

    kind: ClassVar[str] = "cylinder"
    radius: float
    height: float

    def __post_init__(self) -> None:
        object.__setattr__(self, "radius", positive("cylinder.radius", self.radius))
        object.__setattr__(self, "height", positive("cylinder.height", self.height))

    def contains_xyz(self, x: Any, y: Any, z: Any) -> Any:
        return cylinder_inside(x, y, z, self.radius, 0.5 * self.height)

    def local_bounds(self) -> np.ndarray:
        half = np.array([self.radius, self.radius, 0.5 * self.height])
        return np.stack([-half, half])

    def volume(self) -> float:
        return math.pi * self.radius**2 * self.height

    def surface_area(self) -> float:
        """Surface area [m^2]."""
        return 2.0 * math.pi * self.radius * (self.radius + self.height)

    def mesh(self) -> trimesh.Trimesh:
        import trimesh

        return trimesh.creation.cylinder(radius=self.radius, height=self.height, sections=CYLINDER_SECTIONS)

    def to_spec(self) -> dict[str, Any]:
        return {"kind": self.kind, "radius": self.radius, "height": self.height}


@dataclass(frozen=True)
class Sphere(Shape):
    """A sphere of ``radius`` [m] centred at its origin."""

    kind: ClassVar[str] = "sphere"
    radius: float

    def __post_init__(self) -> None:
        object.__setattr__(self, "radius", positive("sphere.radius", self.radius))

    def contains_xyz(self, x: Any, y: Any, z: Any) -> Any:
        return sphere_inside(x, y, z, self.radius)

    def local_bounds(self) -> np.ndarray:
        half = np.full(3, self.radius)
        return np.stack([-half, half])

    def volume(self) -> float:
        return 4.0 / 3.0 * math.pi * self.radius**3

    def surface_area(self) -> float:
        """Surface area [m^2]."""
        return 4.0 * math.pi * self.radius**2

    def mesh(self) -> trimesh.Trimesh:
        import trimesh

        return trimesh.creation.icosphere(subdivisions=SPHERE_SUBDIVISIONS, radius=self.radius)

    def to_spec(self) -> dict[str, Any]:
        return {"kind": self.kind, "radius": self.radius}


@dataclass(frozen=True)
class Knife(Shape):
    """A kitchen knife: a box handle along -x and a thin box blade along +x, meeting at the origin.

    The blade is ``blade_size`` = (length x, thickness y, height z) and the handle ``handle_size`` =
    (length x, width y, height z) [m]; both are centred on the x axis. The cutting edge is the blade's
    lower long edge (body z = -blade height / 2), see :meth:`cutting_edge`.
    """

    kind: ClassVar[str] = "knife"
    blade_size: tuple[float, float, float] = (0.12, 0.003, 0.03)
    handle_size: tuple[float, float, float] = (0.10, 0.02, 0.025)

    def __post_init__(self) -> None:
        for name in ("blade_size", "handle_size"):
            size = finite_array(f"knife.{name}", getattr(self, name), (3,))
            for axis, value in zip("xyz", size, strict=True):
                positive(f"knife.{name}[{axis}]", value)
            object.__setattr__(self, name, tuple(float(v) for v in size))

    def _parts(self) -> tuple[tuple[float, tuple[float, float, float]], ...]:
        """(centre x, size) of the handle and the blade boxes."""
        return ((-0.5 * self.handle_size[0], self.handle_size), (0.5 * self.blade_size[0], self.blade_size))

    def boxes(self) -> tuple[tuple[np.ndarray, Cuboid], ...]:
        """The handle and the blade as ((3,) centre in the body frame [m], cuboid), for simulators."""
        return tuple((np.array([centre, 0.0, 0.0]), Cuboid(size)) for centre, size in self._parts())

    def posed_boxes(self, pose: Pose) -> tuple[tuple[Cuboid, Pose], ...]:
        """The handle and the blade as (cuboid, its pose in the frame ``pose`` is given in): the knife's
        parts for simulators, mass properties and separation tests."""
        return tuple((box, pose.compose(Pose.trusted(centre, np.eye(3)))) for centre, box in self.boxes())

    def contains_xyz(self, x: Any, y: Any, z: Any) -> Any:
        (hc, hs), (bc, bs) = self._parts()
        handle = cuboid_inside(x - hc, y, z, 0.5 * hs[0], 0.5 * hs[1], 0.5 * hs[2])
        blade = cuboid_inside(x - bc, y, z, 0.5 * bs[0], 0.5 * bs[1], 0.5 * bs[2])
        return handle | blade

    def local_bounds(self) -> np.ndarray:
        half_y = 0.5 * max(self.handle_size[1], self.blade_size[1])
        half_z = 0.5 * max(self.handle_size[2], self.blade_size[2])
        return np.array([[-self.handle_size[0], -half_y, -half_z], [self.blade_size[0], half_y, half_z]])

    def volume(self) -> float:
        return float(np.prod(self.blade_size) + np.prod(self.handle_size))

    def cutting_edge(self) -> np.ndarray:
        """(2, 3) end points of the cutting edge in the body frame [m]: the blade's lower edge, mid-thickness."""
        z = -0.5 * self.blade_size[2]
        return np.array([[0.0, 0.0, z], [self.blade_size[0], 0.0, z]])

    def mesh(self) -> trimesh.Trimesh:
        import trimesh

        parts = []
        for centre_x, size in self._parts():
            box = trimesh.creation.box(extents=size)
            box.apply_translation((centre_x, 0.0, 0.0))
            parts.append(box)
        mesh = trimesh.util.concatenate(parts)
        assert isinstance(mesh, trimesh.Trimesh), "boxes concatenate to one Trimesh"
        return mesh

    def to_spec(self) -> dict[str, Any]:
        return {"kind": self.kind, "blade_size": list(self.blade_size), "handle_size": list(self.handle_size)}


@dataclass(frozen=True, eq=False)
class MeshShape(Shape):
    """Any closed triangle mesh, given as ``vertices`` (V, 3) [m] and ``faces`` (F, 3) in its body frame.

    Inside queries use the generalised winding number (> 1/2 is inside), which is exact for closed
    meshes and degrades gracefully for small holes.
    """

    kind: ClassVar[str] = "mesh"
    vertices: np.ndarray
    faces: np.ndarray
    _triangles: np.ndarray = field(init=False, repr=False)

    #: Points x triangles evaluated per chunk of the winding number (bounds the memory to ~100 MB).
    CHUNK: ClassVar[int] = 1_500_000

    def __post_init__(self) -> None:
        vertices = np.asarray(self.vertices, dtype=np.float64)
        faces = np.asarray(self.faces)
        if vertices.ndim != 2 or vertices.shape[1] != 3 or len(vertices) < 4:
            raise ValueError(f"mesh.vertices must have shape (V >= 4, 3), got {vertices.shape}")
        if not np.all(np.isfinite(vertices)):
            raise ValueError("mesh.vertices must be finite (no NaN or inf)")
        if faces.ndim != 2 or faces.shape[1] != 3 or len(faces) < 4 or not np.issubdtype(faces.dtype, np.integer):
            raise ValueError(f"mesh.faces must be integers with shape (F >= 4, 3), got {faces.shape} {faces.dtype}")
        if faces.min() < 0 or faces.max() >= len(vertices):
            raise ValueError(f"mesh.faces index vertices outside [0, {len(vertices)})")
        triangles = vertices[faces]
        if self._signed_volume(triangles) <= 0.0:
            raise ValueError("mesh must enclose a positive volume with outward-facing triangles")
        object.__setattr__(self, "vertices", vertices)
        object.__setattr__(self, "faces", faces.astype(np.int64))
        object.__setattr__(self, "_triangles", triangles)

    @classmethod
    def from_trimesh(cls, mesh: trimesh.Trimesh) -> MeshShape:
        """Wrap a :class:`trimesh.Trimesh` (its vertices are taken as the body frame)."""
        return cls(np.asarray(mesh.vertices), np.asarray(mesh.faces))

    @staticmethod
    def _signed_volume(triangles: np.ndarray) -> float:
        return float(np.einsum("ij,ij->i", triangles[:, 0], np.cross(triangles[:, 1], triangles[:, 2])).sum() / 6.0)

    def contains_xyz(self, x: Any, y: Any, z: Any) -> Any:
        if not isinstance(x, np.ndarray) and hasattr(x, "cpu"):
            raise TypeError("MeshShape supports numpy inputs only; use the CPU voxelizer for meshes")
        x, y, z = np.broadcast_arrays(np.asarray(x, float), np.asarray(y, float), np.asarray(z, float))
        points = np.stack([x, y, z], axis=-1).reshape(-1, 3)
        inside = np.zeros(len(points), dtype=bool)
        bounds = self.local_bounds()
        candidates = np.flatnonzero(np.all((points >= bounds[0]) & (points <= bounds[1]), axis=1))
        step = max(1, self.CHUNK // len(self._triangles))
        for start in range(0, len(candidates), step):
            index = candidates[start : start + step]
            inside[index] = self._winding_number(points[index]) > 0.5
        return inside.reshape(x.shape)

    def _winding_number(self, points: np.ndarray) -> np.ndarray:
        """Generalised winding number of (P, 3) points (Van Oosterom & Strackee solid angles)."""
        a = self._triangles[None, :, 0, :] - points[:, None, :]
        b = self._triangles[None, :, 1, :] - points[:, None, :]
        c = self._triangles[None, :, 2, :] - points[:, None, :]
        la, lb, lc = (np.linalg.norm(v, axis=-1) for v in (a, b, c))
        numerator = np.einsum("ptk,ptk->pt", a, np.cross(b, c))
        denominator = (
            la * lb * lc
            + np.einsum("ptk,ptk->pt", a, b) * lc
            + np.einsum("ptk,ptk->pt", a, c) * lb
            + np.einsum("ptk,ptk->pt", b, c) * la
        )
        return np.arctan2(numerator, denominator).sum(axis=1) / (2.0 * math.pi)

    def local_bounds(self) -> np.ndarray:
        return np.stack([self.vertices.min(axis=0), self.vertices.max(axis=0)])

    def volume(self) -> float:
        return self._signed_volume(self._triangles)

    def mesh(self) -> trimesh.Trimesh:
        import trimesh

        return trimesh.Trimesh(vertices=self.vertices, faces=self.faces, process=False)

    def to_spec(self) -> dict[str, Any]:
        return {"kind": self.kind, "vertices": self.vertices.tolist(), "faces": self.faces.tolist()}


#: The shape kinds that :func:`shape_from_spec` knows, by name.
SHAPE_KINDS: Mapping[str, type[Shape]] = {cls.kind: cls for cls in (Cuboid, Cylinder, Sphere, Knife, MeshShape)}
#: The kinds the paper samples for pairwise interactions.
PRIMITIVE_KINDS: tuple[str, ...] = ("cuboid", "cylinder", "sphere")


def shape_from_spec(spec: Mapping[str, Any]) -> Shape:
    """Build a shape from the dictionary that :meth:`Shape.to_spec` writes; unknown kinds name the known ones."""
    if not isinstance(spec, Mapping) or "kind" not in spec:
        raise ValueError(f"a shape spec must be a mapping with a 'kind' field, got {spec!r}")
    kind = spec["kind"]
    if kind not in SHAPE_KINDS:
        raise ValueError(f"unknown shape kind {kind!r}; known kinds: {', '.join(sorted(SHAPE_KINDS))}")
    fields = {key: value for key, value in spec.items() if key != "kind"}
    try:
        return SHAPE_KINDS[kind](**fields)
    except TypeError as error:
        raise ValueError(f"bad fields for shape kind {kind!r}: {error}") from None


def sample_primitive(
    rng: np.random.Generator,
    *,
    size_range: tuple[float, float] = (0.04, 0.20),
    kinds: Sequence[str] = PRIMITIVE_KINDS,
) -> Shape:
    """Draw a primitive as in the paper: each dimension (edge, diameter, height) uniform in ``size_range`` [m]."""
    low, high = positive("size_range[0]", size_range[0]), positive("size_range[1]", size_range[1])
    if high < low:
        raise ValueError(f"size_range must be (low, high) with low <= high, got {size_range!r}")
    builders: dict[str, Callable[[], Shape]] = {
        "cuboid": lambda: Cuboid(tuple(rng.uniform(low, high, 3))),
        "cylinder": lambda: Cylinder(radius=0.5 * rng.uniform(low, high), height=rng.uniform(low, high)),
        "sphere": lambda: Sphere(radius=0.5 * rng.uniform(low, high)),
    }
    unknown = [kind for kind in kinds if kind not in builders]
    if unknown or not kinds:
        raise ValueError(f"kinds must be a non-empty subset of {sorted(builders)}, got {list(kinds)!r}")
    return builders[kinds[int(rng.integers(len(kinds)))]]()
