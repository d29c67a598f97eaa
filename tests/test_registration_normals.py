"""Registration that cannot slide a thin wall or keep a flipped pose (issue 15).

Two failures of scan-to-scan registration on unchanged prismatic parts: a
bracket whose pose slid by the thickness of its upright (one face paired
with the other face of the wall), and a flat block kept upside down (its
bottom laid on its top fits better than the right pose, which shares only
the sides). Both parts here are drawn fresh from the run's seed
(:func:`conftest.run_seed`), built with the benchmark's solids
(:mod:`bench.generate.solids`) and scanned twice by the simulator's ray
caster (:func:`bench.generate.scans.scan`, 0.1 mm noise, sensor positions
on every point) in two known rest poses; the transform between the poses
is what registration must recover.
"""

from __future__ import annotations

import numpy as np
import trimesh
from conftest import run_seed

from bench.generate import solids as s
from bench.generate.scans import scan
from core.registration.align import register
from core.registration.icp import rotation_angle_deg
from core.types import PointCloud
from simulators.physics import resting_pose

#: Scan size and noise (the change benchmark's quick scans, a little smaller).
POINTS = 30_000
PROFILE = "nextengine-macro"  # 0.1 mm
#: Rotation tolerance (degrees); the translation must be within this share of
#: the wall's thickness at the scan's centroid (a slide to the wrong face of the
#: wall is the whole thickness).
ROTATION_TOLERANCE_DEG = 0.5
WALL_TOLERANCE_SHARE = 0.25
#: The flat block's pose: rotation within ROTATION_TOLERANCE_DEG, translation within this (mm).
TRANSLATION_TOLERANCE_MM = 0.3


def _rz(angle_rad: float) -> np.ndarray:
    c, si = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[c, -si, 0.0], [si, c, 0.0], [0.0, 0.0, 1.0]])


def _rest(mesh: trimesh.Trimesh, rotation: np.ndarray) -> np.ndarray:
    """Model -> turntable: ``rotation``, then the lowest point on z = 0, centred on the axis."""
    return resting_pose(mesh, rotation)


def _errors(found: np.ndarray, truth: np.ndarray, points: np.ndarray) -> tuple[float, float]:
    """Rotation error (degrees) and translation error at the centroid of ``points`` (mm)."""
    centre = points.mean(axis=0)
    shift = (found[:3, :3] - truth[:3, :3]) @ centre + found[:3, 3] - truth[:3, 3]
    return rotation_angle_deg(found, truth), float(np.linalg.norm(shift))


def _scans(mesh: trimesh.Trimesh, source_pose: np.ndarray, target_pose: np.ndarray,
           rng: np.random.Generator) -> tuple[PointCloud, PointCloud, np.ndarray]:
    """Both scans (turntable frames, sensor fields kept) and the true source -> target transform."""
    target = scan(mesh, target_pose, profile=PROFILE, seed=int(rng.integers(1 << 30)), points=POINTS)
    source = scan(mesh, source_pose, profile=PROFILE, seed=int(rng.integers(1 << 30)), points=POINTS)
    return source, target, target_pose @ np.linalg.inv(source_pose)


# -- a bracket: a base and an upright wall -----------------------------------------------

def bracket(rng: np.random.Generator) -> tuple[trimesh.Trimesh, float]:
    """An L bracket (base along x, upright wall at x = 0) with a hole in each leg; its wall thickness."""
    w, d, up = rng.uniform(70.0, 110.0), rng.uniform(30.0, 50.0), rng.uniform(25.0, 45.0)
    t = float(rng.uniform(4.0, 8.0))
    body = s.box(np.array([w, d, t])) + s.box(np.array([t, d, up]))
    r = float(rng.uniform(3.0, 6.0))
    body -= s.cylinder_z(r, t + 2, z0=-1, x=float(rng.uniform(0.4, 0.8) * w), y=float(rng.uniform(0.3, 0.7) * d))
    hole_z = float(rng.uniform(0.5, 0.8) * up)
    body -= s.cylinder_along(np.array([-1.0, float(rng.uniform(0.3, 0.7) * d), hole_z]),
                             np.array([1.0, 0.0, 0.0]), r, t + 2)
    return s.mesh_of(s.checked(body, "bracket")), t


def test_bracket_is_not_slid_onto_the_other_face_of_its_wall() -> None:
    rng = np.random.default_rng([run_seed(), 151])
    mesh, t = bracket(rng)
    # The reference stands on its base; the new scan lies on the back of its
    # upright (model +x up), as bench case 682227110's bracket did, whose pose
    # slid by the upright's thickness.
    on_its_back = np.array([[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]])
    target_pose = _rest(mesh, _rz(rng.uniform(0, 2 * np.pi)))
    source_pose = _rest(mesh, _rz(rng.uniform(0, 2 * np.pi)) @ on_its_back)
    source, target, truth = _scans(mesh, source_pose, target_pose, rng)
    result = register(source, target, seed=run_seed() % 1000)
    rotation_deg, shift_mm = _errors(result.transform, truth, source.points)
    assert result.normals_used
    assert rotation_deg < ROTATION_TOLERANCE_DEG, (rotation_deg, shift_mm, t, result.reason)
    assert shift_mm < WALL_TOLERANCE_SHARE * t, (rotation_deg, shift_mm, t, result.reason)


# -- a flat block, scanned standing on its bottom and then on its top -------------------

def flat_block(rng: np.random.Generator) -> trimesh.Trimesh:
    """A plate with pockets in its top, a blind bore in its bottom (both faces can rest flat), a cross bore."""
    w = float(rng.uniform(50.0, 80.0))
    d = float(rng.uniform(35.0, 0.8 * w))
    # Flat enough that the flip fits better by distance alone, thick enough that
    # the sides the two scans share pass the overlap check.
    h = float(rng.uniform(0.2, 0.3) * d)
    body = s.chamfered_box(np.array([w, d, h]), float(rng.uniform(0.6, 0.25 * h)))
    for _ in range(2):
        a, b = float(rng.uniform(0.15, 0.25) * w), float(rng.uniform(0.15, 0.3) * d)
        x, y = float(rng.uniform(0.1 * w, 0.9 * w - a)), float(rng.uniform(0.1 * d, 0.9 * d - b))
        depth = float(rng.uniform(0.3, 0.6) * h)
        body -= s.box(np.array([a, b, depth + 1]), np.array([x, y, h - depth]))
    r = float(rng.uniform(3.0, 0.12 * d))
    body -= s.cylinder_z(r, 0.5 * h + 1, z0=-1, x=float(rng.uniform(0.2, 0.8) * w),
                         y=float(rng.uniform(0.25, 0.75) * d))
    # A cross bore off the middle of the long sides, which both scans see: without
    # it the part is symmetric by half a turn about its vertical axis as far as
    # the surface the two scans share can tell.
    body -= s.cylinder_along(np.array([float(rng.uniform(0.2, 0.4) * w), -1.0, 0.5 * h]),
                             np.array([0.0, 1.0, 0.0]), float(rng.uniform(0.2, 0.3) * h), d + 2)
    return s.mesh_of(s.checked(body, "flat block"))


def test_flat_block_turned_over_is_not_kept_upside_down() -> None:
    rng = np.random.default_rng([run_seed(), 152])
    mesh = flat_block(rng)
    upside_down = np.diag([1.0, -1.0, -1.0])  # half a turn about x: resting on its top
    target_pose = _rest(mesh, _rz(rng.uniform(0, 2 * np.pi)))
    source_pose = _rest(mesh, _rz(rng.uniform(0, 2 * np.pi)) @ upside_down)
    source, target, truth = _scans(mesh, source_pose, target_pose, rng)
    result = register(source, target, seed=run_seed() % 1000)
    rotation_deg, shift_mm = _errors(result.transform, truth, source.points)
    assert rotation_deg < ROTATION_TOLERANCE_DEG, (rotation_deg, shift_mm, result.reason)
    assert shift_mm < TRANSLATION_TOLERANCE_MM, (rotation_deg, shift_mm, result.reason)
    # The flip fits better by distance alone; what ruled it out is reported.
    assert result.decided_by == "lines of sight", result.reason
    assert any(a["contradicted"] for a in result.alternatives)
    assert result.to_dict()["decided_by"] == "lines of sight"
