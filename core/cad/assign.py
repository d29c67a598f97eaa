"""Which face of a B-rep each scan point belongs to, and its exact distance.

The closest face is searched on the B-rep's triangulation (one Open3D
ray-casting scene per face, so trim boundaries are respected), among the
faces whose outward normal agrees with the point's: a point on the wall of
a hole filed wider belongs to the hole, not to the plane it is nearer to.
The distance reported is then the exact one, to the face's own surface
(:func:`core.cad.faces.signed_surface_distance`, OCP's projection for
free-form faces), never to the triangles or to samples.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np

from core.cad.faces import (
    FaceInfo,
    face_list,
    signed_face_distance_generic,
    signed_surface_distance,
)
from core.cad.step import LINEAR_DEFLECTION_REL, bounding_diagonal_mm
from core.mesh.raycast import raycasting_scene, tensor
from core.types import Geometry

logger = logging.getLogger(__name__)

#: A point's normal may differ this much from its face's and still belong to it.
MAX_NORMAL_ANGLE_DEG = 45.0


@dataclass(frozen=True)
class FaceAssignment:
    """Per-point face and distance.

    Attributes
    ----------
    face_id : (n,) int64
        Closest compatible face, −1 when no face is within ``max_distance``.
    distance : (n,) float64
        Signed distance (mm, positive outside the material) to that face's
        surface; NaN for unassigned points.
    on_face : (n,) bool
        The point's foot on the surface lies inside the face's trim, so
        ``distance`` is the distance to the face itself.
    """

    face_id: np.ndarray
    distance: np.ndarray
    on_face: np.ndarray


def assign_to_faces(model: Geometry, infos: list[FaceInfo], points: np.ndarray,
                    normals: np.ndarray | None = None, *, max_distance: float,
                    max_angle_deg: float = MAX_NORMAL_ANGLE_DEG) -> FaceAssignment:
    """Assign points (in the model frame) to the model's faces.

    Parameters
    ----------
    model : Geometry
        A B-rep geometry with ``mesh`` and ``meta["triangle_face"]``.
    infos : list of FaceInfo
        :func:`core.cad.faces.describe_faces` of ``model.brep``.
    points : (n, 3) float64, mm
    normals : (n, 3) float64, optional
        Outward unit normals; without them any face may take any point.
    max_distance : float
        Points farther than this from every face stay unassigned.
    """
    points = np.asarray(points, dtype=np.float64)
    n = len(points)
    mesh = model.mesh
    if mesh is None:
        raise ValueError("assign_to_faces needs the B-rep's triangulation (model.mesh)")
    owners = np.asarray(model.meta["triangle_face"])
    vertices = np.asarray(mesh.vertices, dtype=np.float32)
    triangles = np.asarray(mesh.faces, dtype=np.uint32)
    best = np.full(n, np.inf)
    best_any = np.full(n, np.inf)
    face_id = np.full(n, -1, dtype=np.int64)
    face_any = np.full(n, -1, dtype=np.int64)
    patch = np.full(n, np.nan)
    patch_any = np.full(n, np.nan)
    cos_min = math.cos(math.radians(max_angle_deg))
    query_all = points.astype(np.float32)
    for info in infos:
        tri = triangles[owners == info.face_id]
        if len(tri) == 0:
            continue
        lo = vertices[tri].reshape(-1, 3).min(axis=0) - max_distance
        hi = vertices[tri].reshape(-1, 3).max(axis=0) + max_distance
        near = np.flatnonzero(np.all((points >= lo) & (points <= hi), axis=1))
        if len(near) == 0:
            continue
        scene = raycasting_scene(vertices, tri)
        hit = scene.compute_closest_points(tensor(query_all[near]))
        foot = hit["points"].numpy().astype(np.float64)
        dist = np.linalg.norm(points[near] - foot, axis=1)
        dist[dist > max_distance] = np.inf
        # Any face at all, for points whose normal matches none.
        closer = dist < best_any[near]
        best_any[near[closer]], face_any[near[closer]], patch_any[near[closer]] = (
            dist[closer], info.face_id, dist[closer])
        if normals is not None:
            tri_normal = hit["primitive_normals"].numpy().astype(np.float64)
            dist = np.where(np.einsum("ij,ij->i", normals[near], tri_normal) >= cos_min, dist, np.inf)
        closer = dist < best[near]
        best[near[closer]], face_id[near[closer]], patch[near[closer]] = dist[closer], info.face_id, dist[closer]
    fallback = (face_id < 0) & (face_any >= 0)
    face_id[fallback], patch[fallback] = face_any[fallback], patch_any[fallback]

    distance = np.full(n, np.nan)
    faces = face_list(model.brep)
    for info in infos:
        sel = np.flatnonzero(face_id == info.face_id)
        if len(sel) == 0:
            continue
        d = signed_surface_distance(info, points[sel])
        if d is None:
            d = signed_face_distance_generic(faces[info.face_id], points[sel])
        distance[sel] = d
    # Inside the trim, the distance to the triangles equals the distance to
    # the surface up to the triangulation's chord error.
    chord_mm = 2.0 * LINEAR_DEFLECTION_REL * bounding_diagonal_mm(model.brep) + 1e-9
    on_face = (face_id >= 0) & (np.abs(np.abs(distance) - patch) <= chord_mm)
    logger.debug("assigned %d of %d points to faces (%d inside the trim)",
                 int((face_id >= 0).sum()), n, int(on_face.sum()))
    return FaceAssignment(face_id=face_id, distance=distance, on_face=on_face)
