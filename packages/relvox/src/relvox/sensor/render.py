"""Depth and instance-id images by ray casting the scene's meshes with warp (BVH mesh ray queries)."""

from __future__ import annotations

import functools
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from relvox.scene import SceneObject
from relvox.sensor.camera import Camera
from relvox.warp_support import init_warp

#: Instance id of pixels that hit the table; objects are 1..N; -1 is no return.
TABLE_ID = 0
NO_RETURN_ID = -1


@dataclass(frozen=True)
class DepthFrames:
    """What the cameras saw.

    Attributes:
        depth: (K, H, W) float32 z-depth along each camera's optical axis [m]; 0 where there is no return.
        ids: (K, H, W) int16 instance ids: -1 no return, 0 table, i + 1 for object i.
        incidence: (K, H, W) float32 cosine between the ray and the surface normal (0 where no return).
    """

    depth: np.ndarray
    ids: np.ndarray
    incidence: np.ndarray


@functools.cache
def _cast_kernel() -> Any:
    import warp as wp

    @wp.kernel
    def cast_rays(
        mesh: wp.uint64,
        origin: wp.vec3,
        directions: wp.array(dtype=wp.vec3),  # type: ignore[valid-type]  # warp kernel DSL annotation
        max_distance: float,
        distance: wp.array(dtype=float),  # type: ignore[valid-type]  # warp kernel DSL annotation
        face: wp.array(dtype=int),  # type: ignore[valid-type]  # warp kernel DSL annotation
        incidence: wp.array(dtype=float),  # type: ignore[valid-type]  # warp kernel DSL annotation
    ):
        tid = wp.tid()
        direction = directions[tid]
        query = wp.mesh_query_ray(mesh, origin, direction, max_distance)
        # warp's stubs give MeshQueryRay none of the fields its kernels read.
        if query.result:  # type: ignore[attr-defined]
            distance[tid] = query.t  # type: ignore[attr-defined]
            face[tid] = query.face  # type: ignore[attr-defined]
            incidence[tid] = wp.abs(wp.dot(wp.normalize(query.normal), direction))  # type: ignore[attr-defined]
        else:
            distance[tid] = -1.0
            face[tid] = -1
            incidence[tid] = 0.0

    return cast_rays


def render(
    objects: Sequence[SceneObject],
    cameras: Sequence[Camera],
    *,
    table_height: float | None = 0.0,
    max_distance: float = 10.0,
    device: str = "cpu",
) -> DepthFrames:
    """Render noise-free depth, instance ids and incidence for every camera.

    Args:
        objects: the scene, in the world frame.
        cameras: the cameras (all of one image size).
        table_height: z [m] of an infinite table plane (id 0), or None for no table.
        max_distance: rays longer than this [m] return nothing.
        device: warp device ("cpu" or "cuda:N").
    """
    if not objects:
        raise ValueError("render needs at least one object")
    if not cameras or any((c.width, c.height) != (cameras[0].width, cameras[0].height) for c in cameras):
        raise ValueError("render needs at least one camera, all of the same image size")
    wp = init_warp(device)
    kernel = _cast_kernel()
    meshes = [obj.world_mesh() for obj in objects]
    vertices = np.concatenate([m.vertices for m in meshes]).astype(np.float32)
    offsets = np.cumsum([0] + [len(m.vertices) for m in meshes[:-1]])
    faces = np.concatenate([m.faces + offset for m, offset in zip(meshes, offsets, strict=True)]).astype(np.int32)
    face_ids = np.concatenate([np.full(len(m.faces), i + 1, dtype=np.int16) for i, m in enumerate(meshes)])
    with wp.ScopedDevice(device):
        mesh = wp.Mesh(points=wp.array(vertices, dtype=wp.vec3), indices=wp.array(faces.ravel(), dtype=int))
        height, width = cameras[0].height, cameras[0].width
        count = height * width
        distance = wp.empty(count, dtype=float)
        face = wp.empty(count, dtype=int)
        incidence = wp.empty(count, dtype=float)
        out_depth, out_ids, out_incidence = [], [], []
        for camera in cameras:
            directions, cosine = camera.pixel_rays()
            rays = wp.array(directions.reshape(-1, 3).astype(np.float32), dtype=wp.vec3)
            origin = wp.vec3(*camera.pose.position.astype(np.float32))
            wp.launch(kernel, dim=count, inputs=[mesh.id, origin, rays, float(max_distance), distance, face, incidence])
            t, f, cos_n = distance.numpy().astype(np.float64), face.numpy(), incidence.numpy()
            ids = np.where(f >= 0, face_ids[np.maximum(f, 0)], NO_RETURN_ID).astype(np.int16)
            if table_height is not None:
                dz = directions.reshape(-1, 3)[:, 2]
                with np.errstate(divide="ignore", invalid="ignore"):
                    t_table = (table_height - camera.pose.position[2]) / dz
                table = (dz < 0) & (t_table > 0) & (t_table < max_distance) & ((f < 0) | (t_table < t))
                t = np.where(table, t_table, t)
                ids = np.where(table, TABLE_ID, ids).astype(np.int16)
                cos_n = np.where(table, -dz, cos_n)
            hit = ids != NO_RETURN_ID
            out_depth.append(np.where(hit, t * cosine.reshape(-1), 0.0).reshape(height, width))
            out_ids.append(ids.reshape(height, width))
            out_incidence.append(np.where(hit, cos_n, 0.0).reshape(height, width))
    return DepthFrames(np.stack(out_depth).astype(np.float32), np.stack(out_ids), np.stack(out_incidence).astype(np.float32))
