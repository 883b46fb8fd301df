"""The relsim dataset schema (protobuf, version 2) and conversion to and from Python objects.

One ``relsim.v2.PairScene`` per scene: the two bodies and one ``Effect`` per action, with Foxglove's
``Pose`` / ``Vector3`` (SI units), built from a descriptor at import that travels inside every file. Body
poses are world poses; an effect's vectors, contacts and trajectory poses are in the anchor frame, only
``delta_position_world`` in the world frame (docs/design/physics.md). Version 2 adds the scene's
``placement`` and an effect's ``outcome``; version 1 files hold the same fields but those two, and read as
version 2 messages with both empty (:data:`OLDER_VERSIONS`).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from foxglove_schemas_protobuf import Pose_pb2, Vector3_pb2
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

from relsim.actions import Action
from relsim.physics import Effect
from relsim.scenes import PairScene
from relvox import Cuboid, Cylinder, Pose, SceneObject, Sphere
from relvox.pose import quaternion_from_rotation, rotation_from_quaternion

SCHEMA_VERSION = 2
PACKAGE = f"relsim.v{SCHEMA_VERSION}"
SCENE_MESSAGE = f"{PACKAGE}.PairScene"
#: Older schema versions still read, by version: their scene message name. Each is wire-compatible with this
#: version (fields were only added), so this version's message class decodes it.
OLDER_VERSIONS = {1: "relsim.v1.PairScene"}
_FILE = f"relsim/v{SCHEMA_VERSION}/pair_scene.proto"

_F = descriptor_pb2.FieldDescriptorProto
_FIELDS: dict[str, list[tuple[str, int, int, str | None, bool]]] = {
    # name: [(field, number, type, message type, repeated)]
    "Shape": [("kind", 1, _F.TYPE_STRING, None, False), ("dims", 2, _F.TYPE_DOUBLE, None, True)],
    "Body": [("shape", 1, _F.TYPE_MESSAGE, f".{PACKAGE}.Shape", False), ("pose", 2, _F.TYPE_MESSAGE, ".foxglove.Pose", False)],
    "ContactPoint": [
        ("position", 1, _F.TYPE_MESSAGE, ".foxglove.Vector3", False),
        ("normal", 2, _F.TYPE_MESSAGE, ".foxglove.Vector3", False),
    ],
    "Effect": [
        ("kind", 1, _F.TYPE_STRING, None, False),
        ("direction", 2, _F.TYPE_MESSAGE, ".foxglove.Vector3", False),
        ("magnitude", 3, _F.TYPE_DOUBLE, None, False),
        ("delta_position", 4, _F.TYPE_MESSAGE, ".foxglove.Vector3", False),
        ("delta_position_world", 5, _F.TYPE_MESSAGE, ".foxglove.Vector3", False),
        ("delta_rotation", 6, _F.TYPE_MESSAGE, ".foxglove.Vector3", False),
        ("voxel_displacement", 7, _F.TYPE_SINT32, None, True),
        ("contact", 8, _F.TYPE_BOOL, None, False),
        ("contacts", 9, _F.TYPE_MESSAGE, f".{PACKAGE}.ContactPoint", True),
        ("contact_mean", 10, _F.TYPE_MESSAGE, ".foxglove.Vector3", False),
        ("contact_covariance", 11, _F.TYPE_DOUBLE, None, True),
        ("contact_samples", 12, _F.TYPE_UINT32, None, False),
        ("peak_penetration", 13, _F.TYPE_DOUBLE, None, False),
        ("trajectory", 14, _F.TYPE_MESSAGE, ".foxglove.Pose", True),  # referrant poses in the anchor frame
        ("outcome", 15, _F.TYPE_STRING, None, False),  # what a release did ("stays", ...); "" for a push (v2)
    ],
    "PairScene": [
        ("index", 1, _F.TYPE_UINT64, None, False),
        ("anchor", 2, _F.TYPE_MESSAGE, f".{PACKAGE}.Body", False),
        ("referrant", 3, _F.TYPE_MESSAGE, f".{PACKAGE}.Body", False),
        ("effects", 4, _F.TYPE_MESSAGE, f".{PACKAGE}.Effect", True),
        ("placement", 5, _F.TYPE_STRING, None, False),  # the placement that drew the scene; "" for specs (v2)
    ],
}


def build_messages(
    file: str, package: str, fields: dict[str, list[tuple[str, int, int, str | None, bool]]], dependencies: Sequence[Any]
) -> dict[str, Any]:
    """Protobuf message classes built from a field table at import (no protoc step), by message name.

    Args:
        file: the .proto file name the descriptor claims (unique per schema version).
        package: the proto package, e.g. "relsim.v1".
        fields: message name -> [(field name, number, FieldDescriptorProto type, message type name or
            None, repeated)].
        dependencies: the generated modules (``*_pb2``) whose messages the fields use.
    """
    pool = descriptor_pool.Default()
    try:
        found = pool.FindFileByName(file)
    except KeyError:
        proto = descriptor_pb2.FileDescriptorProto(name=file, package=package, syntax="proto3")
        proto.dependency.extend([module.DESCRIPTOR.name for module in dependencies])
        for message, message_fields in fields.items():
            descriptor = proto.message_type.add(name=message)
            for name, number, kind, type_name, repeated in message_fields:
                field = descriptor.field.add(name=name, number=number, type=kind)
                field.label = _F.LABEL_REPEATED if repeated else _F.LABEL_OPTIONAL
                if type_name:
                    field.type_name = type_name
        pool.Add(proto)
        found = pool.FindFileByName(file)
    return {name: message_factory.GetMessageClass(found.message_types_by_name[name]) for name in fields}


_CLASSES = build_messages(_FILE, PACKAGE, _FIELDS, (Pose_pb2, Vector3_pb2))
PairSceneMessage = _CLASSES["PairScene"]


def _vector(message: Any, values: np.ndarray) -> None:
    message.x, message.y, message.z = (float(v) for v in values)


def _array(message: Any) -> np.ndarray:
    return np.array([message.x, message.y, message.z])


def _pose(message: Any, pose: Pose) -> None:
    _vector(message.position, pose.position)
    x, y, z, w = quaternion_from_rotation(pose.rotation)
    message.orientation.x, message.orientation.y, message.orientation.z, message.orientation.w = x, y, z, w


def _pose_from(message: Any) -> Pose:
    q = message.orientation
    return Pose(_array(message.position), rotation_from_quaternion([q.x, q.y, q.z, q.w]))


def _shape_dims(shape: Any) -> tuple[str, list[float]]:
    if isinstance(shape, Cuboid):
        return "cuboid", list(shape.size)
    if isinstance(shape, Cylinder):
        return "cylinder", [shape.radius, shape.height]
    if isinstance(shape, Sphere):
        return "sphere", [shape.radius]
    raise ValueError(f"the relsim schema stores cuboids, cylinders and spheres, got {shape.kind!r}")


def _shape_from(message: Any) -> Any:
    dims = list(message.dims)
    try:
        if message.kind == "cuboid":
            return Cuboid(tuple(dims))
        if message.kind == "cylinder":
            return Cylinder(radius=dims[0], height=dims[1])
        if message.kind == "sphere":
            return Sphere(radius=dims[0])
    except (IndexError, ValueError) as error:
        raise ValueError(f"corrupt shape record ({message.kind} {dims}): {error}") from None
    raise ValueError(f"unknown shape kind {message.kind!r} in the dataset")


def encode_scene(scene: PairScene, effects: list[Effect]) -> bytes:
    """Serialise a scene and its effects (one per action) to protobuf bytes."""
    if len(effects) != len(scene.actions):
        raise ValueError(f"scene {scene.index}: {len(effects)} effects for {len(scene.actions)} actions")
    message = PairSceneMessage(index=scene.index, placement=scene.placement)
    for body, obj in ((message.anchor, scene.anchor), (message.referrant, scene.referrant)):
        body.shape.kind, dims = _shape_dims(obj.shape)
        body.shape.dims.extend(dims)
        _pose(body.pose, obj.pose)
    for action, effect in zip(scene.actions, effects, strict=True):
        item = message.effects.add(kind=action.kind, magnitude=action.magnitude, contact=effect.contact)
        _vector(item.direction, action.direction)
        _vector(item.delta_position, effect.delta_position)
        _vector(item.delta_position_world, effect.delta_position_world)
        _vector(item.delta_rotation, effect.delta_rotation)
        item.voxel_displacement.extend(int(v) for v in effect.voxel_displacement)
        for point, normal in zip(effect.contact_points, effect.contact_normals, strict=True):
            contact = item.contacts.add()
            _vector(contact.position, point)
            _vector(contact.normal, normal)
        _vector(item.contact_mean, effect.contact_mean)
        item.contact_covariance.extend(float(v) for v in np.asarray(effect.contact_covariance).ravel())
        item.contact_samples = int(effect.contact_samples)
        item.peak_penetration = float(effect.peak_penetration)
        item.outcome = effect.outcome
        for row in effect.trajectory:
            pose = item.trajectory.add()
            _vector(pose.position, row[:3])
            pose.orientation.x, pose.orientation.y, pose.orientation.z, pose.orientation.w = (float(v) for v in row[3:])
    return message.SerializeToString(deterministic=True)


def decode_scene(data: bytes) -> tuple[PairScene, list[Effect]]:
    """Inverse of :func:`encode_scene`; raises ValueError on a damaged record."""
    try:
        message = PairSceneMessage.FromString(data)
    except Exception as error:  # protobuf raises its own DecodeError
        raise ValueError(f"damaged scene record: {error}") from None
    anchor = SceneObject(_shape_from(message.anchor.shape), _pose_from(message.anchor.pose), name="anchor")
    referrant = SceneObject(_shape_from(message.referrant.shape), _pose_from(message.referrant.pose), name="referrant")
    actions, effects = [], []
    for item in message.effects:
        # One array per kind of value rather than one per vector: a scene holds hundreds of vectors, and
        # making arrays is most of the decoding time (datasets of 100,000 scenes are decoded whole).
        vectors = np.array(
            [
                [v.x, v.y, v.z]
                for v in (item.direction, item.delta_position_world, item.delta_position, item.delta_rotation, item.contact_mean)
            ]
        )
        vectors.flags.writeable = False  # its rows are five fields: an edit in place of one must not change another
        actions.append(Action(item.kind, vectors[0], item.magnitude))
        points = np.array([[c.position.x, c.position.y, c.position.z] for c in item.contacts]).reshape(-1, 3)
        normals = np.array([[c.normal.x, c.normal.y, c.normal.z] for c in item.contacts]).reshape(-1, 3)
        trajectory = np.array(
            [
                [p.position.x, p.position.y, p.position.z, p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w]
                for p in item.trajectory
            ]
        ).reshape(-1, 7)
        effects.append(
            Effect(
                delta_position_world=vectors[1],
                delta_position=vectors[2],
                delta_rotation=vectors[3],
                voxel_displacement=np.array(item.voxel_displacement, dtype=np.int32),
                contact=item.contact,
                contact_points=points,
                contact_normals=normals,
                contact_mean=vectors[4],
                contact_covariance=np.array(item.contact_covariance).reshape(3, 3),
                contact_samples=item.contact_samples,
                peak_penetration=item.peak_penetration,
                trajectory=trajectory,
                outcome=item.outcome,
            )
        )
    return PairScene(int(message.index), anchor, referrant, tuple(actions), placement=message.placement), effects
