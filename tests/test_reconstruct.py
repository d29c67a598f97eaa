"""Watertight reconstruction from one turntable scan (version 1 without a model)."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from core.errors import InputError
from core.mesh.checks import mesh_checks
from core.mesh.reconstruct import find_open_side, reconstruct_watertight
from core.points.sampling import sample_mesh
from core.reflect.delta import ModelField
from core.types import PointCloud
from simulators.physics import SensorGeometry, simulate_scan
from simulators.workpiece import Workpiece


@pytest.fixture(scope="module")
def standing_blob() -> trimesh.Trimesh:
    """An egg-like shape cut flat underneath, 30 x 20 x 13 mm, standing on z = 0."""
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=1.0)
    egg = Workpiece.from_mesh(trimesh.Trimesh(sphere.vertices * [15.0, 10.0, 8.0], sphere.faces,
                                              process=False))
    flat = egg.saw_cut(np.array([0.0, 0.0, -5.0]), np.array([0.0, 0.0, -1.0]),
                       width_mm=40.0, depth_mm=5.0, length_mm=40.0)
    return flat.mesh.copy().apply_translation([0.0, 0.0, 5.0])


def test_a_turntable_scan_becomes_a_closed_volume_flat_underneath(standing_blob) -> None:
    sensor = SensorGeometry.fitting(standing_blob, width_px=200, height_px=150)
    scan, _ = simulate_scan(standing_blob, pose=np.eye(4), views=6, seed=1, sensor=sensor)
    mesh = reconstruct_watertight(scan)
    checks = mesh_checks(mesh)
    assert checks.closed_volume, checks
    assert checks.genus == 0
    assert abs(checks.volume - standing_blob.volume) <= 0.05 * standing_blob.volume
    # Closed where the table was: nothing below the table, a flat face on it.
    assert mesh.bounds[0, 2] > -0.3
    bottom = mesh.face_normals[:, 2] < -0.99
    assert mesh.area_faces[bottom].sum() > 0.5 * standing_blob.area_faces[
        standing_blob.face_normals[:, 2] < -0.99].sum()
    # Surface within a few noise sigmas of the truth, both ways.
    a = sample_mesh(mesh, count=20000, seed=2).points
    b = sample_mesh(standing_blob, count=20000, seed=3).points
    distance = np.concatenate([np.abs(ModelField(standing_blob).signed_distance(a)),
                               np.abs(ModelField(mesh).signed_distance(b))])
    assert distance.mean() < 0.25


def test_the_unseen_side_is_found_from_the_normals() -> None:
    rng = np.random.default_rng(0)
    normals = rng.normal(size=(5000, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    assert find_open_side(normals) is None  # every side seen
    seen = normals[normals @ np.array([0.0, 0.6, -0.8]) < 0.7]
    side = find_open_side(seen)
    assert side is not None and side @ np.array([0.0, 0.6, -0.8]) > np.cos(np.radians(10))


def test_too_few_points_is_bad_input() -> None:
    cloud = PointCloud(points=np.random.default_rng(0).normal(size=(50, 3)))
    with pytest.raises(InputError, match="at least"):
        reconstruct_watertight(cloud)
