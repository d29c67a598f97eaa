"""Closest points and signed distances to a generated mesh (Open3D's ray-casting scene)."""

from __future__ import annotations

import numpy as np
import open3d as o3d
import trimesh


class Surface:
    """Queries on one closed mesh (mm), all ``(n, 3)`` float64 in, float64 out."""

    def __init__(self, mesh: trimesh.Trimesh) -> None:
        self.mesh = mesh
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(o3d.core.Tensor(np.asarray(mesh.vertices, dtype=np.float32)),
                                 o3d.core.Tensor(np.asarray(mesh.faces, dtype=np.uint32)))
        self._face_normals = np.asarray(mesh.face_normals, dtype=np.float64)

    def closest(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Closest surface points ``(n, 3)`` and the outward normals of their faces ``(n, 3)``."""
        if len(points) == 0:
            return np.zeros((0, 3)), np.zeros((0, 3))
        hit = self.scene.compute_closest_points(o3d.core.Tensor(np.asarray(points, dtype=np.float32)))
        face = hit["primitive_ids"].numpy().astype(np.int64)
        return hit["points"].numpy().astype(np.float64), self._face_normals[face]

    def distance(self, points: np.ndarray) -> np.ndarray:
        """Unsigned distance ``(n,)`` to the surface."""
        if len(points) == 0:
            return np.zeros(0)
        return self.scene.compute_distance(
            o3d.core.Tensor(np.asarray(points, dtype=np.float32))).numpy().astype(np.float64)

    def signed(self, points: np.ndarray) -> np.ndarray:
        """Signed distance ``(n,)``, negative inside."""
        if len(points) == 0:
            return np.zeros(0)
        return self.scene.compute_signed_distance(
            o3d.core.Tensor(np.asarray(points, dtype=np.float32))).numpy().astype(np.float64)


def sample_surface(mesh: trimesh.Trimesh, count: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """``count`` area-weighted random surface points ``(count, 3)`` and their face normals."""
    area = np.asarray(mesh.area_faces, dtype=np.float64)
    face = rng.choice(len(area), size=count, p=area / area.sum())
    tri = np.asarray(mesh.triangles)[face]
    u, v = rng.random(count), rng.random(count)
    flip = u + v > 1
    u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
    points = tri[:, 0] + u[:, None] * (tri[:, 1] - tri[:, 0]) + v[:, None] * (tri[:, 2] - tri[:, 0])
    return points, np.asarray(mesh.face_normals)[face]
