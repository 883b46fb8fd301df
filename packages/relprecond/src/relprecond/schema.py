"""Task datasets: ``relprecond.v1.TaskScene`` protobuf messages, one per scene, in relsim's dataset layout.

Every scene stores what every model and baseline needs and what a person needs to check it: the
ground-truth objects (shape spec, pose, task label), the precondition label, the skill's parameters,
what the ground truth computation saw (``outcome``), the sensor settings, the noisy per-object voxel
masks from relvox's multi-camera sensor (packed, CRC-checked relvox blobs) and the baselines' scene grid
(occupancy, object ids and the task's label channels). Poses use Foxglove's ``Pose`` so that viewers
draw them. The files are written and read by :mod:`relsim.datasets` with :data:`TASK_FORMAT`: the same
chunks, crash safety, resume and damage handling as the pair datasets.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from foxglove_schemas_protobuf import Pose_pb2, Vector3_pb2
from google.protobuf import descriptor_pb2

from relsim.datasets.format import DatasetFormat, register_format
from relsim.schema import build_messages
from relvox import Grid, Pose, SceneObject, pack_voxels, shape_from_spec, unpack_voxels
from relvox.pose import quaternion_from_rotation, rotation_from_quaternion

SCHEMA_VERSION = 1
PACKAGE = f"relprecond.v{SCHEMA_VERSION}"
_F = descriptor_pb2.FieldDescriptorProto
_FIELDS: dict[str, list[tuple[str, int, int, str | None, bool]]] = {
    "TaskObject": [
        ("name", 1, _F.TYPE_STRING, None, False),
        ("label", 2, _F.TYPE_STRING, None, False),
        ("shape", 3, _F.TYPE_STRING, None, False),  # relvox shape spec, JSON
        ("pose", 4, _F.TYPE_MESSAGE, ".foxglove.Pose", False),
        ("mask", 5, _F.TYPE_BYTES, None, False),  # sensed voxel mask, a relvox blob
    ],
    "GridLayout": [
        ("dims", 1, _F.TYPE_UINT32, None, True),
        ("voxel_size", 2, _F.TYPE_DOUBLE, None, False),
        ("origin", 3, _F.TYPE_MESSAGE, ".foxglove.Vector3", False),
    ],
    "TaskScene": [
        ("index", 1, _F.TYPE_UINT64, None, False),
        ("task", 2, _F.TYPE_STRING, None, False),
        ("label", 3, _F.TYPE_BOOL, None, False),
        ("count", 4, _F.TYPE_UINT32, None, False),
        ("family", 5, _F.TYPE_STRING, None, False),
        ("part", 6, _F.TYPE_STRING, None, False),
        ("objects", 7, _F.TYPE_MESSAGE, f".{PACKAGE}.TaskObject", True),
        ("skill", 8, _F.TYPE_STRING, None, False),  # JSON
        ("outcome", 9, _F.TYPE_STRING, None, False),  # JSON
        ("sensor", 10, _F.TYPE_STRING, None, False),  # JSON
        ("grid", 11, _F.TYPE_MESSAGE, f".{PACKAGE}.GridLayout", False),
        ("scene_grid", 12, _F.TYPE_BYTES, None, False),  # uint8 (C, L, W, H), a relvox blob
        ("channels", 13, _F.TYPE_STRING, None, True),
    ],
}
_CLASSES = build_messages(f"relprecond/v{SCHEMA_VERSION}/task_scene.proto", PACKAGE, _FIELDS, (Pose_pb2, Vector3_pb2))
TaskSceneMessage = _CLASSES["TaskScene"]


@dataclass(frozen=True)
class TaskScene:
    """One labelled scene of a task.

    Attributes:
        index: scene index in the dataset.
        task: "sweep", "cut" or "unstack".
        objects: the ground-truth objects (world frame; ``label`` is the task label: knife / food /
            distractor, remove / block, or None).
        label: whether the skill's precondition holds.
        count: the scene's count in the task's splits (objects for sweep and unstack, distractors for cut).
        family: "standard" (the training shapes and sizes) or "different".
        part: "train" or "test" (the pool the scene belongs to).
        skill: the skill's parameters (JSON-compatible).
        outcome: what the ground truth computation saw (JSON-compatible: displacements, rule results).
        sensor: the sensor settings (noise level, seed, cameras).
        grid: the workspace grid of the masks and the scene grid.
        masks: (N, L, W, H) bool sensed per-object masks, in ``objects`` order.
        scene_grid: (C, L, W, H) uint8 baseline input; ``channels`` names its channels.
    """

    index: int
    task: str
    objects: tuple[SceneObject, ...]
    label: bool
    count: int
    family: str
    part: str
    skill: dict[str, Any]
    outcome: dict[str, Any]
    sensor: dict[str, Any]
    grid: Grid
    masks: np.ndarray
    scene_grid: np.ndarray
    channels: tuple[str, ...] = field(default=())

    def labelled(self, label: str) -> list[int]:
        """Indices of the objects with task label ``label``."""
        return [i for i, obj in enumerate(self.objects) if obj.label == label]


def _vector(message: Any, values: np.ndarray) -> None:
    message.x, message.y, message.z = (float(v) for v in values)


def encode_task_scene(scene: TaskScene) -> tuple[int, bytes]:
    """(index, protobuf bytes) of a task scene."""
    if len(scene.masks) != len(scene.objects):
        raise ValueError(f"task scene {scene.index}: {len(scene.masks)} masks for {len(scene.objects)} objects")
    message = TaskSceneMessage(
        index=scene.index,
        task=scene.task,
        label=bool(scene.label),
        count=scene.count,
        family=scene.family,
        part=scene.part,
        skill=json.dumps(scene.skill, sort_keys=True),
        outcome=json.dumps(scene.outcome, sort_keys=True),
        sensor=json.dumps(scene.sensor, sort_keys=True),
        scene_grid=pack_voxels(np.asarray(scene.scene_grid, dtype=np.uint8)),
    )
    message.channels.extend(scene.channels)
    for obj, mask in zip(scene.objects, scene.masks, strict=True):
        item = message.objects.add(name=obj.name or "", label=obj.label or "", shape=json.dumps(obj.shape.to_spec()))
        _vector(item.pose.position, obj.pose.position)
        x, y, z, w = quaternion_from_rotation(obj.pose.rotation)
        item.pose.orientation.x, item.pose.orientation.y, item.pose.orientation.z, item.pose.orientation.w = x, y, z, w
        item.mask = pack_voxels(np.asarray(mask, dtype=bool))
    message.grid.dims.extend(scene.grid.shape)
    message.grid.voxel_size = scene.grid.voxel_size
    _vector(message.grid.origin, scene.grid.lower)
    return scene.index, message.SerializeToString(deterministic=True)


def decode_task_scene(data: bytes) -> TaskScene:
    """Inverse of :func:`encode_task_scene`; raises ``ValueError`` on a damaged record."""
    try:
        message = TaskSceneMessage.FromString(data)
        grid = Grid(
            tuple(message.grid.dims),
            message.grid.voxel_size,
            (message.grid.origin.x, message.grid.origin.y, message.grid.origin.z),
        )
        objects: list[SceneObject] = []
        masks: list[np.ndarray] = []
        for item in message.objects:
            q = item.pose.orientation
            pose = Pose(
                np.array([item.pose.position.x, item.pose.position.y, item.pose.position.z]),
                rotation_from_quaternion([q.x, q.y, q.z, q.w]),
            )
            objects.append(SceneObject(shape_from_spec(json.loads(item.shape)), pose, item.label or None, item.name or None))
            mask = unpack_voxels(item.mask)
            grid.check_array(f"mask of object {len(masks)}", mask, leading=0)
            masks.append(mask)
        scene_grid = unpack_voxels(message.scene_grid)
        grid.check_array("scene grid", scene_grid, leading=1)
        return TaskScene(
            index=int(message.index),
            task=message.task,
            objects=tuple(objects),
            label=bool(message.label),
            count=int(message.count),
            family=message.family,
            part=message.part,
            skill=json.loads(message.skill),
            outcome=json.loads(message.outcome),
            sensor=json.loads(message.sensor),
            grid=grid,
            masks=np.stack(masks) if masks else np.zeros((0, *grid.shape), dtype=bool),
            scene_grid=scene_grid,
            channels=tuple(message.channels),
        )
    except ValueError as error:
        raise ValueError(f"damaged task scene record: {error}") from None
    except Exception as error:  # protobuf raises its own DecodeError, json its own
        raise ValueError(f"damaged task scene record: {type(error).__name__}: {error}") from None


#: relprecond's task scenes (``relprecond make-task``).
TASK_FORMAT = DatasetFormat(
    name="relprecond task dataset",
    topic="/relprecond/tasks",
    metadata_name="relprecond",
    schema_version=SCHEMA_VERSION,
    message_class=TaskSceneMessage,
    encode=encode_task_scene,
    decode=decode_task_scene,
    writer="relprecond make-task",
    checker="relprecond info",
)
register_format(TASK_FORMAT)
