"""The FPFH + RANSAC candidate: right, and the same pose for the same inputs and seed.

Open3D's own RANSAC draws its samples on several threads and is not
repeatable (isl-org/Open3D#7475); ours must be.
"""

from __future__ import annotations

import numpy as np
import open3d as o3d
import trimesh
from conftest import run_seed
from scipy.spatial.transform import Rotation

from core.registration.candidates import fpfh_candidate, ransac_pose
from core.registration.icp import rotation_angle_deg


def _rigid(rng: np.random.Generator) -> np.ndarray:
    pose = np.eye(4)
    pose[:3, :3] = Rotation.random(random_state=rng).as_matrix()
    pose[:3, 3] = rng.uniform(-30.0, 30.0, 3)
    return pose


def test_ransac_finds_the_pose_most_pairs_agree_with_among_outliers() -> None:
    rng = np.random.default_rng([run_seed(), 41])
    truth = _rigid(rng)
    source = rng.uniform(-20.0, 20.0, (300, 3))
    target = source @ truth[:3, :3].T + truth[:3, 3] + rng.normal(0.0, 0.02, (300, 3))
    wrong = rng.random(300) < rng.uniform(0.4, 0.7)  # outlier pairs, as feature matching gives
    target[wrong] = rng.uniform(-50.0, 50.0, (int(wrong.sum()), 3))
    seed = int(rng.integers(1 << 30))
    found = ransac_pose(source, target, 0.1, seed=seed)
    assert found is not None
    assert rotation_angle_deg(found, truth) < 0.1
    assert np.linalg.norm(found[:3, 3] - truth[:3, 3]) < 0.1
    again = ransac_pose(source, target, 0.1, seed=seed)
    assert again is not None and np.array_equal(found, again)


def _cloud(mesh: trimesh.Trimesh, count: int, seed: int, voxel: float) -> o3d.geometry.PointCloud:
    points, faces = trimesh.sample.sample_surface(mesh, count, seed=seed)
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, dtype=np.float64)))
    cloud.normals = o3d.utility.Vector3dVector(np.asarray(mesh.face_normals[faces], dtype=np.float64))
    return cloud.voxel_down_sample(voxel)


def test_the_fpfh_candidate_is_the_same_on_every_call() -> None:
    rng = np.random.default_rng([run_seed(), 42])
    # An asymmetric part: a block with a box and a cylinder on it, random sizes.
    block = trimesh.creation.box(extents=rng.uniform(20.0, 40.0, 3))
    lump = trimesh.creation.cylinder(radius=float(rng.uniform(3.0, 6.0)), height=float(rng.uniform(8.0, 15.0)))
    lump.apply_translation([float(rng.uniform(4.0, 8.0)), float(rng.uniform(-4.0, 4.0)), 8.0])
    mesh = trimesh.util.concatenate([block, lump])
    truth = _rigid(rng)
    voxel = 1.5
    source = _cloud(mesh, 30_000, int(rng.integers(1 << 30)), voxel)
    target = _cloud(mesh.copy().apply_transform(truth), 30_000, int(rng.integers(1 << 30)), voxel)
    seed = int(rng.integers(1 << 30))
    poses = [fpfh_candidate(source, target, voxel, seed=seed) for _ in range(4)]
    assert all(p is not None for p in poses)
    first = poses[0].transform  # type: ignore[union-attr]
    assert all(np.array_equal(p.transform, first) for p in poses[1:])  # type: ignore[union-attr]
