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
from core.registration.spin import part_axis
from core.registration.turn_evidence import (
    STEP_DEG,
    QuietTurns,
    least_contradicted_turns,
    most_overlapping_turn,
)
from simulators.physics import resting_pose

POINTS = 40_000
PROFILE = "nextengine-macro"
#: An offered turn is the middle of a run of equally quiet steps, which a
#: hole's mouth spreads over several: within a few steps of the truth, and
#: the spin search's refit (ICP) takes it the rest of the way.
TURN_TOLERANCE_DEG = 2.5 * STEP_DEG


def shaft_with_a_blind_cross_hole(rng: np.random.Generator) -> tuple[trimesh.Trimesh, float]:
    """A shaft along z with one blind hole into its side along +y; its radius."""
    r, h = float(rng.uniform(14.0, 22.0)), float(rng.uniform(60.0, 100.0))
    body = s.cylinder_z(r, h, z0=-0.5 * h, x=0.0, y=0.0)
    # Wide enough that both scans' lines of sight resolve its mouth on the
    # evidence grid (cells of 1 % of the part's diagonal, about a millimetre).
    hole_r = float(rng.uniform(0.25, 0.3) * r)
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
    target_pose = resting_pose(mesh, lying(float(rng.uniform(-30, 30)), float(rng.uniform(0, 360))))
    source_pose = resting_pose(mesh, lying(float(rng.uniform(-30, 30)), float(rng.uniform(0, 360))))
    target = scan(mesh, target_pose, profile=PROFILE, seed=int(rng.integers(1 << 30)), points=POINTS)
    source = scan(mesh, source_pose, profile=PROFILE, seed=int(rng.integers(1 << 30)), points=POINTS)
    axis = part_axis(target.points, target.normals)
    assert axis is not None
    truth = target_pose @ np.linalg.inv(source_pose)
    free = (seen_through(lines_of(source)), seen_through(lines_of(target)))
    # Each hole turned onto surface the other scan saw (not onto its unseen
    # underside, where nothing could tell the turn from the truth).
    wrong = float(rng.choice([-1.0, 1.0]) * rng.uniform(20.0, 60.0))
    found = least_contradicted_turns(axis.turn, source.points, target.points, axis.turn(wrong) @ truth, free)
    # One of the turns offered is the truth. Another may tie with it: the
    # turn that lays each scan's hole on the other's unseen underside is as
    # consistent with both scans' lines of sight (change detection decides).
    assert any(_apart(t, -wrong) < TURN_TOLERANCE_DEG for t in found.turns_deg), (wrong, found)
    assert all(found.beats(t, 0.0, 6) for t in found.turns_deg)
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


def test_a_turn_that_only_hides_a_change_does_not_beat_the_pose() -> None:
    """Scan to scan a turn must clear both sides: a change is one-sided, a feature out of place two-sided.

    The counts are the bench's (a pawn's pocket turned onto unseen surface:
    4 and 142 points against 3 and 7; an unchanged shaft's cross hole put
    right: 27 and 13 against 0 and 0), drawn about them at random.
    """
    rng = np.random.default_rng([run_seed(), 175])
    steps = round(360.0 / STEP_DEG)
    for _ in range(20):
        profile = rng.integers(20, 80, (steps, 2))
        change = int(rng.integers(100, 600))
        profile[0] = (int(rng.integers(0, 5)), change)  # the pose: the change on one side only
        hiding = int(rng.integers(10, steps - 10))
        profile[hiding] = (int(rng.integers(0, 5)), int(rng.integers(0, 10)))
        quiet = QuietTurns(profile=profile, two_sided=True)
        assert not quiet.beats(hiding * STEP_DEG, 0.0, 10)
        # Nor when the other side's noise falls too (a ball carve on a plain shaft: 9 -> 2 and 46 -> 8).
        noisy = profile.copy()
        noisy[0] = (int(rng.integers(8, 12)), change)
        noisy[hiding] = (int(rng.integers(0, 3)), int(rng.integers(0, 10)))
        assert not QuietTurns(profile=noisy, two_sided=True).beats(hiding * STEP_DEG, 0.0, 10)
        # One side only (a model's sample against its scan): the sum speaks, and the turn would beat it.
        assert QuietTurns(profile=profile, two_sided=False).beats(hiding * STEP_DEG, 0.0, 10)
        first = int(rng.integers(15, 60))
        profile[0] = (first, int(first * rng.uniform(0.5, 1.0)))  # a feature out of place: both sides alike
        profile[hiding] = rng.integers(0, 3, 2)
        assert QuietTurns(profile=profile, two_sided=True).beats(hiding * STEP_DEG, 0.0, 10)
