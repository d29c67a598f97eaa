"""A turned part whose only mark is a cross hole's mouth: the lines of sight find its turn (issue 15).

A shaft lying on the table, one blind cross hole in its side: the hole's
walls are seen at grazing angles or not at all, so the spin search's
features (:mod:`core.registration.spin`) are too few to decide the turn,
and scan to scan ICP turns the part to wherever the two scans' unseen
undersides lie together. The hole's mouth was looked into, though: a
pose that lays the other scan's skin over it puts surface where a line of
sight passed (:mod:`core.registration.turn_evidence`). Fresh shafts and
wrong turns from the run's seed (:func:`conftest.run_seed`), scanned by
the simulator's ray caster at 0.1 mm noise.
"""

from __future__ import annotations

import numpy as np
import trimesh
from conftest import run_seed

from bench.generate import solids as s
from bench.generate.scans import scan
from core.points.sampling import point_spacing
from core.registration.evidence import lines_of, seen_through
from core.registration.spin import feature_points, part_axis
from core.registration.turn_evidence import least_contradicted_turns, most_overlapping_turn
from simulators.physics import resting_pose

POINTS = 40_000
PROFILE = "nextengine-macro"
#: The turns are scored every 2°: the one found is within a step and a half of the truth.
TURN_TOLERANCE_DEG = 3.0


def shaft_with_a_blind_cross_hole(rng: np.random.Generator) -> tuple[trimesh.Trimesh, float]:
    """A shaft along z with one blind hole into its side along +y; its radius."""
    r, h = float(rng.uniform(12.0, 22.0)), float(rng.uniform(60.0, 100.0))
    body = s.cylinder_z(r, h, z0=-0.5 * h, x=0.0, y=0.0)
    hole_r = float(rng.uniform(0.15, 0.22) * r)
    depth = float(rng.uniform(0.5, 0.8) * r)
    body -= s.cylinder_along(np.array([0.0, r - depth, float(rng.uniform(-0.25, 0.25)) * h]),
                             np.array([0.0, 1.0, 0.0]), hole_r, depth + 2.0)
    return s.mesh_of(s.checked(body, "shaft with a blind cross hole")), r


def lying(hole_up_deg: float, table_deg: float) -> np.ndarray:
    """``(3, 3)``: the shaft's axis along the table's x, its hole ``hole_up_deg`` from straight up, turned on the table."""
    a = np.radians(hole_up_deg)
    about_z = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
    # The part's z (its axis) to the table's x; its y (the hole) to the table's z.
    down = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    t = np.radians(table_deg)
    table = np.array([[np.cos(t), -np.sin(t), 0.0], [np.sin(t), np.cos(t), 0.0], [0.0, 0.0, 1.0]])
    return table @ down @ about_z


def _apart(a_deg: float, b_deg: float) -> float:
    return abs((a_deg - b_deg + 180.0) % 360.0 - 180.0)


def test_a_wrong_turn_is_found_by_the_hole_mouth_scan_to_scan() -> None:
    rng = np.random.default_rng([run_seed(), 171])
    mesh, _ = shaft_with_a_blind_cross_hole(rng)
    target_pose = resting_pose(mesh, lying(float(rng.uniform(-50, 50)), float(rng.uniform(0, 360))))
    source_pose = resting_pose(mesh, lying(float(rng.uniform(-50, 50)), float(rng.uniform(0, 360))))
    target = scan(mesh, target_pose, profile=PROFILE, seed=int(rng.integers(1 << 30)), points=POINTS)
    source = scan(mesh, source_pose, profile=PROFILE, seed=int(rng.integers(1 << 30)), points=POINTS)
    axis = part_axis(target.points, target.normals)
    assert axis is not None
    truth = target_pose @ np.linalg.inv(source_pose)
    free = (seen_through(lines_of(source)), seen_through(lines_of(target)))
    wrong = float(rng.choice([-1.0, 1.0]) * rng.uniform(20.0, 160.0))
    found = least_contradicted_turns(axis.turn, source.points, target.points, axis.turn(wrong) @ truth, free)
    # One of the turns offered is the truth. Another may tie with it: the
    # turn that lays each scan's hole on the other's unseen underside is as
    # consistent with both scans' lines of sight (change detection decides).
    assert any(_apart(t, -wrong) < TURN_TOLERANCE_DEG for t in found.turns_deg), (wrong, found)
    assert max(found.counts) <= 0.5 * found.given
    # In the right pose no turn beats it.
    assert least_contradicted_turns(axis.turn, source.points, target.points, truth, free).turns_deg == ()


def test_against_a_model_the_scan_alone_speaks() -> None:
    """The model's sample has no lines of sight; the scan's, against the model's skin, find the turn."""
    rng = np.random.default_rng([run_seed(), 172])
    mesh, _ = shaft_with_a_blind_cross_hole(rng)
    pose = resting_pose(mesh, lying(float(rng.uniform(-50, 50)), float(rng.uniform(0, 360))))
    cloud = scan(mesh, pose, profile=PROFILE, seed=int(rng.integers(1 << 30)), points=POINTS)
    sample, faces = trimesh.sample.sample_surface_even(mesh, POINTS, seed=int(rng.integers(1 << 30)))
    axis = part_axis(np.asarray(sample), mesh.face_normals[faces])
    assert axis is not None
    truth = np.linalg.inv(pose)  # scan -> model
    wrong = float(rng.choice([-1.0, 1.0]) * rng.uniform(10.0, 160.0))
    found = least_contradicted_turns(axis.turn, cloud.points, np.asarray(sample), axis.turn(wrong) @ truth,
                                     (seen_through(lines_of(cloud)), None))
    assert found.turns_deg and _apart(found.turns_deg[0], -wrong) < TURN_TOLERANCE_DEG, (wrong, found)


def test_normals_gone_astray_on_a_round_surface_are_not_features() -> None:
    """Points of a cylinder whose normals are off by 20-50° (a grazing view) make no features; a flat does."""
    rng = np.random.default_rng([run_seed(), 173])
    r, h = float(rng.uniform(10.0, 30.0)), float(rng.uniform(40.0, 80.0))
    body = s.cylinder_z(r, h, z0=0.0, x=0.0, y=0.0)
    depth = float(rng.uniform(0.15, 0.25) * r)
    body -= s.box(np.array([2.0 * r, 2.0 * r, 0.4 * h]), np.array([r - depth, -r, 0.3 * h]))
    mesh = s.mesh_of(s.checked(body, "shaft with a flat"))
    points, faces = trimesh.sample.sample_surface_even(mesh, 30_000, seed=int(rng.integers(1 << 30)))
    points, normals = np.asarray(points), mesh.face_normals[faces].copy()
    axis = part_axis(points, normals)
    assert axis is not None
    radial = np.hypot(points[:, 0], points[:, 1])
    on_round = (radial > r - 0.05) & (points[:, 2] > 0.5) & (points[:, 2] < h - 0.5)
    astray = on_round & (rng.random(len(points)) < 0.05)
    # Tilt those normals about the axis by 20-50°: off the surface of revolution by their normals alone.
    tilt = np.radians(rng.uniform(20.0, 50.0, int(astray.sum())) * rng.choice([-1.0, 1.0], int(astray.sum())))
    nx, ny = normals[astray, 0], normals[astray, 1]
    normals[astray, 0] = np.cos(tilt) * nx - np.sin(tilt) * ny
    normals[astray, 1] = np.sin(tilt) * nx + np.cos(tilt) * ny
    assert axis.off_surface(points[astray], normals[astray]).mean() > 0.9
    feature = feature_points(axis, points, normals)
    assert feature[astray].mean() < 0.05
    # The flat's points that its normals put off the round (all but its
    # middle, where it faces the way the round does) stay features.
    flat = np.abs(points[:, 0] - (r - depth)) < 1e-6
    off = flat & axis.off_surface(points, normals)
    assert off.sum() > 100 and feature[off].mean() > 0.8


def test_with_nothing_to_tell_the_turn_the_most_overlapping_is_found() -> None:
    """A plain shaft lying on the table, scanned twice spun about its axis: the best turn lays the most on the other.

    Each scan misses the strip that lay on the table; any turn is right for
    the part, but the one that lays the two strips together leaves the least
    of either without the other's data.
    """
    rng = np.random.default_rng([run_seed(), 174])
    r, h = float(rng.uniform(12.0, 22.0)), float(rng.uniform(60.0, 100.0))
    mesh = s.mesh_of(s.cylinder_z(r, h, z0=-0.5 * h, x=0.0, y=0.0))
    target_pose = resting_pose(mesh, lying(0.0, float(rng.uniform(0, 360))))
    source_pose = resting_pose(mesh, lying(float(rng.uniform(60, 300)), float(rng.uniform(0, 360))))
    target = scan(mesh, target_pose, profile=PROFILE, seed=int(rng.integers(1 << 30)), points=POINTS)
    source = scan(mesh, source_pose, profile=PROFILE, seed=int(rng.integers(1 << 30)), points=POINTS)
    axis = part_axis(target.points, target.normals)
    assert axis is not None
    truth = target_pose @ np.linalg.inv(source_pose)
    distance = 3.0 * point_spacing(target.points)  # about the registration's inlier distance
    found = most_overlapping_turn(axis.turn, source.points, target.points, truth, distance, seed=1)
    # The strips apart in the true pose: laying them together is a clear gain.
    assert found.share - found.given >= 0.02, found
    # And no other turn does better (within the grid's 2° steps).
    for other in np.arange(-180.0, 180.0, 15.0):
        again = most_overlapping_turn(axis.turn, source.points, target.points, axis.turn(float(other)) @ truth,
                                      distance, seed=1)
        assert again.given <= found.share + 0.005, (other, again, found)
