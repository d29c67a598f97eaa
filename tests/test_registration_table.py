"""The table as evidence against a pose (core.registration.evidence, issue 15).

A carved plate scanned twice on the turntable, in two rest poses: the
right pose contradicts the lines of sight only where the carve is (the new
scan looks into the pit where the old one saw surface). A wrong pose that
turns the plate over and sinks it half its thickness into the table
overlaps the other scan's sides and leaves its faces in space no line of
sight reached; before the table counted, it contradicted *less* than the
right pose and won (changes benchmark case 85288354, a 0.38 fit over 0.93).
The part, the carve and the poses are drawn from the run's seed
(:func:`conftest.run_seed`) and scanned by the simulator's ray caster.
"""

from __future__ import annotations

import numpy as np
import trimesh
from conftest import run_seed

from bench.generate import solids as s
from bench.generate.scans import scan
from core.registration.evidence import lines_of, seen_through, weigh
from simulators.physics import resting_pose

POINTS = 30_000
PROFILE = "nextengine-macro"  # 0.1 mm


def _rz(angle_rad: float) -> np.ndarray:
    c, si = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[c, -si, 0.0], [si, c, 0.0], [0.0, 0.0, 1.0]])


def _plate(rng: np.random.Generator) -> tuple[trimesh.Trimesh, trimesh.Trimesh, float]:
    """A chamfered plate, the same plate with a ball carved into its top, and its thickness (mm)."""
    w, d = float(rng.uniform(35.0, 60.0)), float(rng.uniform(30.0, 55.0))
    h = float(rng.uniform(8.0, 15.0))
    body = s.chamfered_box(np.array([w, d, h]), float(rng.uniform(0.5, 0.2 * h)))
    r = float(rng.uniform(3.0, 5.0))
    centre = np.array([float(rng.uniform(0.3, 0.7) * w), float(rng.uniform(0.3, 0.7) * d), h + 0.5 * r])
    carved = body - s.ball(centre, r)
    return (s.mesh_of(s.checked(body, "plate")), s.mesh_of(s.checked(carved, "carved plate")), h)


def _sunk_flip(points: np.ndarray, thickness_mm: float) -> np.ndarray:
    """Half a turn about x through the middle of the box of ``(n, 3)`` points, then half the thickness down."""
    centre = 0.5 * (points.min(axis=0) + points.max(axis=0))
    pose = np.eye(4)
    pose[:3, :3] = np.diag([1.0, -1.0, -1.0])
    pose[:3, 3] = centre - pose[:3, :3] @ centre - (0.0, 0.0, 0.5 * thickness_mm)
    return pose


def test_points_below_the_table_are_contradicted_and_the_sunk_flip_is_ruled_out() -> None:
    rng = np.random.default_rng([run_seed(), 171])
    plate, carved, thickness = _plate(rng)
    target_pose = resting_pose(plate, _rz(rng.uniform(0, 2 * np.pi)))
    source_pose = resting_pose(carved, _rz(rng.uniform(0, 2 * np.pi)))
    target = scan(plate, target_pose, profile=PROFILE, seed=int(rng.integers(1 << 30)), points=POINTS)
    source = scan(carved, source_pose, profile=PROFILE, seed=int(rng.integers(1 << 30)), points=POINTS)
    truth = target_pose @ np.linalg.inv(source_pose)

    target_lines, source_lines = lines_of(target), lines_of(source)
    assert target_lines is not None and source_lines is not None
    free = seen_through(target_lines)
    assert free is not None and free.table == 0.0
    own = np.asarray(target.points)
    assert free.share_inside(own) < 0.005
    # Sunk by half the thickness, at least the lower half of the sides stands in the table.
    sunk = own - (0.0, 0.0, 0.5 * thickness)
    below = float(np.mean(sunk[:, 2] < -2 * free.cell))
    assert below > 0.1
    assert free.share_inside(sunk) >= below

    # The source in the right pose, then turned over in the target's frame and sunk.
    wrong = _sunk_flip(np.asarray(source.points) @ truth[:3, :3].T + truth[:3, 3], thickness) @ truth
    weighed = weigh([("truth", truth, 0.9), ("sunk flip", wrong, 0.4)], np.asarray(source.points),
                    own, source_lines, target_lines, seed=run_seed() % 1000)
    assert weighed.ruled_out == ["sunk flip"], {n: e.seen_through for n, e in weighed.evidence.items()}
    assert weighed.evidence["sunk flip"].seen_through > 0.1


def test_a_cloud_not_in_a_turntable_frame_has_no_table() -> None:
    rng = np.random.default_rng([run_seed(), 172])
    plate, _, thickness = _plate(rng)
    pose = resting_pose(plate, _rz(rng.uniform(0, 2 * np.pi)))
    cloud = scan(plate, pose, profile=PROFILE, seed=int(rng.integers(1 << 30)), points=POINTS)
    lifted = cloud.transformed(np.array([[1.0, 0, 0, 0], [0, 1.0, 0, 0], [0, 0, 1.0, 3.0 * thickness],
                                         [0, 0, 0, 1.0]]))
    lines = lines_of(lifted)
    assert lines is not None
    free = seen_through(lines)
    assert free is not None and free.table is None
    # Without a table only crossed space speaks: the lifted cloud's own points lowered are not all hit.
    assert free.share_inside(np.asarray(lifted.points) - (0.0, 0.0, 0.5 * thickness)) < 0.5
