"""Issue 5's knight carving sequence, as ``tests/test_reflect_sequence.py`` runs it.

Three carves and a glued-on handle on the repaired knight, at fixed spots
(this is a regression test's fixed scenario, not the held-out benchmark:
``bench/reflect.py`` draws its parts and changes fresh every run). Kept
from the earlier ``bench/reflect.py``; it re-exports these names.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import open3d as o3d
import trimesh

from bench.datadir import KNIGHT
from core.points.sampling import sample_mesh
from core.reflect.delta import ModelField
from core.types import PointCloud
from simulators.physics import SensorGeometry, random_rest_pose, simulate_scan
from simulators.workpiece import Workpiece

DISTANCE_SAMPLES = 50_000
#: Samples farther than this from the starting model are on changed surface.
CHANGED_MM = 0.05
#: A rest pose is redrawn while the changed spot's normal points this far
#: down (an operator does not put the modified face on the table).
FACING_TABLE_Z = -0.2
#: A second placement's scan uses the seed plus this.
PLACEMENT_SEED_STEP = 1000

#: A tool: the modified workpiece and the outward normal where it worked.
Tool = Callable[[Workpiece], tuple[Workpiece, np.ndarray]]


def knight() -> Workpiece:
    """The repaired knight, stood upright (its height is the file's y axis)."""
    piece = Workpiece.from_file(KNIGHT)
    upright = np.eye(4)
    upright[:3, :3] = [[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]]
    return Workpiece.from_mesh(piece.mesh.copy().apply_transform(upright))


def surface_point(mesh: trimesh.Trimesh, azimuth_deg: float, height_frac: float,
                  elevation_deg: float = 20.0) -> tuple[np.ndarray, np.ndarray]:
    """The first surface point a ray from outside hits, and the outward normal there."""
    lo, hi = mesh.bounds
    centre = 0.5 * (lo + hi)
    target = np.array([centre[0], centre[1], lo[2] + height_frac * (hi[2] - lo[2])])
    az, el = np.radians(azimuth_deg), np.radians(elevation_deg)
    direction = -np.array([np.cos(az) * np.cos(el), np.sin(az) * np.cos(el), np.sin(el)])
    origin = target - 3.0 * float(np.linalg.norm(hi - lo)) * direction
    # Open3D's ray caster (trimesh's needs the optional rtree package).
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(mesh.vertices, dtype=np.float32)),
                        o3d.core.Tensor(np.asarray(mesh.faces, dtype=np.uint32)))
    ray = np.hstack([origin, direction]).astype(np.float32)[None, :]
    hit = scene.cast_rays(o3d.core.Tensor(ray))
    t_hit = float(hit["t_hit"].numpy()[0])
    if not np.isfinite(t_hit):
        raise RuntimeError(f"no surface at azimuth {azimuth_deg}, height {height_frac}")
    face = int(hit["primitive_ids"].numpy()[0])
    return origin + t_hit * direction, mesh.face_normals[face]


def carve(depth_mm: float, radius_mm: float, azimuth: float, height: float,
          elevation: float = 20.0) -> Tool:
    def tool(piece: Workpiece) -> tuple[Workpiece, np.ndarray]:
        point, normal = surface_point(piece.mesh, azimuth, height, elevation)
        return piece.carve_sphere(point + normal * (radius_mm - depth_mm), radius_mm), normal
    return tool


def blob_on(height_mm: float, radius_mm: float, azimuth: float, height: float,
            elevation: float = 20.0) -> Tool:
    def tool(piece: Workpiece) -> tuple[Workpiece, np.ndarray]:
        point, normal = surface_point(piece.mesh, azimuth, height, elevation)
        return piece.add_sphere(point + normal * (height_mm - radius_mm), radius_mm), normal
    return tool


def slot(width_mm: float, depth_mm: float, length_mm: float, azimuth: float,
         height: float, elevation: float = 60.0) -> Tool:
    def tool(piece: Workpiece) -> tuple[Workpiece, np.ndarray]:
        point, normal = surface_point(piece.mesh, azimuth, height, elevation)
        return piece.saw_cut(point, normal, width_mm=width_mm, depth_mm=depth_mm,
                             length_mm=length_mm), normal
    return tool


def handle(azimuth: float, height: float) -> Tool:
    """A glued-on handle: a 4 x 4 x 12 mm bar standing out of the surface."""
    def tool(piece: Workpiece) -> tuple[Workpiece, np.ndarray]:
        point, normal = surface_point(piece.mesh, azimuth, height, 0.0)
        axis = normal / np.linalg.norm(normal)
        frame = np.column_stack([np.cross([0.0, 0.0, 1.0], axis), [0.0, 0.0, 1.0], axis])
        frame[:, 0] /= np.linalg.norm(frame[:, 0])
        frame[:, 1] = np.cross(axis, frame[:, 0])
        return piece.add_box(point + axis * 4.0, np.array([4.0, 4.0, 12.0]), rotation=frame), axis
    return tool


def scan(piece: Workpiece, spot_normal: np.ndarray, seed: int, quick: bool) -> tuple[PointCloud, np.ndarray]:
    """Scan ``piece`` in a random rest pose (any rotation) that does not hide the change.

    Returns the cloud (turntable frame) and the pose (model -> turntable).
    """
    rng = np.random.default_rng(seed)
    for _ in range(100):
        pose = random_rest_pose(piece.mesh, rng)
        if (pose[:3, :3] @ spot_normal)[2] > FACING_TABLE_Z:
            break
    placed = piece.mesh.copy().apply_transform(pose)
    size = {"width_px": 240, "height_px": 180} if quick else {}
    sensor = SensorGeometry.fitting(placed, **size)
    cloud, _ = simulate_scan(placed, pose=np.eye(4), views=8, seed=seed, sensor=sensor)
    return cloud, pose


def surface_distances(mesh: trimesh.Trimesh, truth: trimesh.Trimesh,
                      before: trimesh.Trimesh) -> tuple[np.ndarray, np.ndarray]:
    """Unsigned distances both ways, ``(2 * DISTANCE_SAMPLES,)``, and which lie on changed surface.

    A sample is on changed surface when it is more than
    :data:`CHANGED_MM` off ``before`` (the model the case started from):
    on the truth that is the real change, on the result what was reflected.
    """
    a = sample_mesh(mesh, count=DISTANCE_SAMPLES, seed=11).points
    b = sample_mesh(truth, count=DISTANCE_SAMPLES, seed=12).points
    old = ModelField(before)
    both = np.vstack([a, b])
    distance = np.concatenate([np.abs(ModelField(truth).signed_distance(a)),
                               np.abs(ModelField(mesh).signed_distance(b))])
    return distance, np.abs(old.signed_distance(both)) > CHANGED_MM


def sequence_steps() -> list[tuple[str, Tool]]:
    return [
        ("knight step 1: carve", carve(1.5, 5.0, 30.0, 0.5)),
        ("knight step 2: carve", carve(1.0, 3.0, 150.0, 0.7)),
        ("knight step 3: carve", carve(1.2, 4.0, 270.0, 0.35)),
        ("knight step 4: glued handle", handle(90.0, 0.3)),
    ]
