"""A turned part with one feature off its axis, scanned twice turned about
that axis: registration must find the turn (issue 15).

Its principal axes across the round are undetermined, so the PCA frames
alone land the feature anywhere round the axis, and a robust ICP from there
treats the feature as a change and keeps the wrong turn. Fresh shafts from
the run's seed (:func:`conftest.run_seed`), scanned by the simulator's ray
caster (:func:`bench.generate.scans.scan`, 0.1 mm noise).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import trimesh
from conftest import run_seed

from bench.generate import solids as s
from bench.generate.scans import rest_pose, scan
from core.registration.align import register
from core.registration.icp import rotation_angle_deg
from core.registration.spin import AXIS_GAP, REVOLUTION_SHARE, axis_of_revolution
from simulators.physics import resting_pose

POINTS = 30_000
PROFILE = "nextengine-macro"
ROTATION_TOLERANCE_DEG = 1.0


def shaft_with_boss(rng: np.random.Generator) -> trimesh.Trimesh:
    """A shaft standing on its end with a boss on its side and a bore in its top."""
    r, h = float(rng.uniform(8.0, 14.0)), float(rng.uniform(40.0, 70.0))
    body = s.cylinder_z(r, h, z0=0.0, x=0.0, y=0.0)
    boss_r = float(rng.uniform(0.2, 0.35) * r)
    body += s.cylinder_along(np.array([0.0, 0.0, float(rng.uniform(0.3, 0.7) * h)]),
                             np.array([1.0, 0.0, 0.0]), boss_r, r + float(rng.uniform(3.0, 6.0)))
    body -= s.cylinder_z(float(rng.uniform(0.2, 0.4) * r), 0.3 * h, z0=0.75 * h, x=0.0, y=0.0)
    return s.mesh_of(s.checked(body, "shaft"))


def _rz(angle_rad: float) -> np.ndarray:
    c, si = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[c, -si, 0.0], [si, c, 0.0], [0.0, 0.0, 1.0]])


def _assert_turn_found(mesh: trimesh.Trimesh, rng: np.random.Generator) -> None:
    """Scan ``mesh`` standing, turned about the vertical by two fresh angles; registration finds the turn."""
    target_pose = resting_pose(mesh, _rz(rng.uniform(0, 2 * np.pi)))
    source_pose = resting_pose(mesh, _rz(rng.uniform(0, 2 * np.pi)))
    target = scan(mesh, target_pose, profile=PROFILE, seed=int(rng.integers(1 << 30)), points=POINTS)
    source = scan(mesh, source_pose, profile=PROFILE, seed=int(rng.integers(1 << 30)), points=POINTS)
    truth = target_pose @ np.linalg.inv(source_pose)
    result = register(source, target, seed=run_seed() % 1000)
    error_deg = rotation_angle_deg(result.transform, truth)
    assert error_deg < ROTATION_TOLERANCE_DEG, (error_deg, result.reason)


def test_shaft_turned_about_its_axis_is_registered() -> None:
    rng = np.random.default_rng([run_seed(), 161])
    mesh = shaft_with_boss(rng)
    _assert_turn_found(mesh, rng)


def shaft_with_flat(rng: np.random.Generator) -> trimesh.Trimesh:
    """A shaft standing on its end whose only marks off its axis are a shallow flat and a cross hole.

    They are 1-3 % of its surface: point-to-plane ICP feels no torque from
    the round and drifts about the axis; the features must decide the turn.
    """
    r, h = float(rng.uniform(8.0, 14.0)), float(rng.uniform(40.0, 70.0))
    body = s.cylinder_z(r, h, z0=0.0, x=0.0, y=0.0)
    depth = float(rng.uniform(0.1, 0.2) * r)
    length = float(rng.uniform(0.3, 0.5) * h)
    z0 = float(rng.uniform(0.1, 0.9 * h - length))
    body -= s.box(np.array([2.0 * r, 2.0 * r, length]), np.array([r - depth, -r, z0]))
    hole_z = float(rng.uniform(0.2, 0.8) * h)
    body -= s.cylinder_along(np.array([0.0, -2.0 * r, hole_z]), np.array([0.0, 1.0, 0.0]),
                             float(rng.uniform(0.15, 0.25) * r), 4.0 * r)
    return s.mesh_of(s.checked(body, "shaft with a flat"))


def test_shaft_with_a_flat_turned_about_its_axis_is_registered() -> None:
    rng = np.random.default_rng([run_seed(), 162])
    mesh = shaft_with_flat(rng)
    _assert_turn_found(mesh, rng)


def test_axis_of_revolution_is_found_and_a_box_has_none() -> None:
    rng = np.random.default_rng([run_seed(), 163])
    r, h = float(rng.uniform(5.0, 20.0)), float(rng.uniform(20.0, 80.0))
    turn = trimesh.transformations.random_rotation_matrix(rng.random(3))
    turn[:3, 3] = rng.uniform(-50.0, 50.0, 3)
    shaft = s.mesh_of(s.cylinder_z(r, h, z0=0.0, x=0.0, y=0.0)).apply_transform(turn)
    points, faces = trimesh.sample.sample_surface(shaft, 20_000, seed=int(rng.integers(1 << 30)))
    axis = axis_of_revolution(np.asarray(points), shaft.face_normals[faces])
    assert axis is not None and axis.share > 0.99 and axis.gap < 0.01
    direction = turn[:3, 2]
    assert np.degrees(np.arccos(min(1.0, abs(float(axis.direction @ direction))))) < 0.5
    # The found point lies on the true axis (within 0.05 mm).
    offset = axis.point - turn[:3, 3]
    assert np.linalg.norm(offset - (offset @ direction) * direction) < 0.05
    size = rng.uniform(10.0, 60.0, 3)
    block = s.mesh_of(s.box(size)).apply_transform(turn)
    points, faces = trimesh.sample.sample_surface(block, 20_000, seed=int(rng.integers(1 << 30)))
    axis = axis_of_revolution(np.asarray(points), block.face_normals[faces])
    assert axis is None or axis.share < REVOLUTION_SHARE or axis.gap > AXIS_GAP



def shaft_repeating_under_half_a_turn(rng: np.random.Generator) -> trimesh.Trimesh:
    """A shaft standing on its end with two through cross holes (the same under half a turn) and
    one small blind hole on one side, the only mark that tells the halves apart."""
    r, h = float(rng.uniform(9.0, 14.0)), float(rng.uniform(45.0, 70.0))
    body = s.cylinder_z(r, h, z0=0.0, x=0.0, y=0.0)
    for z in (0.3 * h, 0.7 * h):
        body -= s.cylinder_along(np.array([0.0, -2.0 * r, z]), np.array([0.0, 1.0, 0.0]),
                                 float(rng.uniform(0.15, 0.25) * r), 4.0 * r)
    mark_r = float(rng.uniform(1.5, 2.5))
    # Off mid-height: end over end, it would be the same part again.
    body -= s.cylinder_along(np.array([r - float(rng.uniform(3.0, 5.0)), 0.0, float(rng.uniform(0.38, 0.45)) * h]),
                             np.array([1.0, 0.0, 0.0]), mark_r, 2.0 * r)
    return s.mesh_of(s.checked(body, "shaft repeating under half a turn"))


def test_a_half_turn_the_features_cannot_tell_is_decided_by_the_changes() -> None:
    """The registration offers the half turn as a rival; change detection keeps the pose with no change.

    The cross holes put features on features at both halves alike, so the
    spin search cannot choose; the blind hole, a few hundred points, is a
    change of its own size at the wrong half (loop seed 64708961: a flanged
    shaft stayed 180 deg off from step 2 on).
    """
    from core.changes.detect import detect_changes
    from core.types import Geometry

    rng = np.random.default_rng([run_seed(), 164])
    mesh = shaft_repeating_under_half_a_turn(rng)
    # The blind hole must not face the table: unseen, nothing tells the halves apart.
    pose = rest_pose(mesh, rng, show=np.array([1.0, 0.0, 0.0]))
    cloud = scan(mesh, pose, profile=PROFILE, seed=int(rng.integers(1 << 30)), points=60_000)
    truth = np.linalg.inv(pose)
    changes = detect_changes(Geometry(path=None, mesh=mesh), cloud, seed=run_seed() % 1000)
    registration = changes.registration
    assert registration is not None
    turns = [float(alt["rotation_deg"]) for alt in registration.alternatives[1:]]
    assert registration.ambiguous and any(abs(t - 180.0) < 5.0 for t in turns), turns
    assert rotation_angle_deg(changes.transform, truth) < ROTATION_TOLERANCE_DEG, registration.reason
    assert len(changes.regions) == 0, [(r.kind, r.volume) for r in changes.regions]
    # Had the registration put the wrong half first, the changes decide.
    alternatives = registration.alternatives
    wrong = next(i for i, alt in enumerate(alternatives)
                 if rotation_angle_deg(np.asarray(alt["transform"]), truth) > 170.0)
    right = next(i for i, alt in enumerate(alternatives)
                 if rotation_angle_deg(np.asarray(alt["transform"]), truth) < ROTATION_TOLERANCE_DEG)
    first = alternatives[wrong]
    swapped = dataclasses.replace(
        registration, transform=np.asarray(first["transform"]), candidate=first["candidate"],
        alternatives=(first, alternatives[right],
                      *[alt for i, alt in enumerate(alternatives) if i not in (wrong, right)]))
    decided = detect_changes(Geometry(path=None, mesh=mesh), cloud, registration=swapped)
    assert decided.registration is not None and decided.registration.decided_by == "changes"
    assert rotation_angle_deg(decided.transform, truth) < ROTATION_TOLERANCE_DEG, decided.registration.reason
    assert len(decided.regions) == 0, [(r.kind, r.volume) for r in decided.regions]



def test_a_flanged_shaft_the_features_would_turn_wrong_is_kept_right() -> None:
    """A regression case from the change benchmark (its master seed 777106178, case 616055910).

    A shaft 88 x Ø31 with cross holes and a flange of bolt holes, a file
    stroke on it, scanned in a new rest pose and compared with its model
    by ``station diff``'s own code path (:func:`bench.changes.run_case`).
    The winner came into the spin 0.24° off; its features agreed best at a
    turn of 166° (12.1 against 0.6) and the turned pose made two false
    added regions at the bolt holes. The unturned pose stays a rival, and
    change detection keeps it.
    """
    from bench.changes import run_case

    rows = {row.reference: row for row in run_case(616055910, points=45_000)}
    model = rows["model"]
    assert model.false_regions == 0 and model.iou is not None and model.iou >= 0.85, \
        (model.iou, model.false_regions, model.regions)


def test_an_unchanged_shaft_whose_cross_hole_walls_went_unseen_is_registered_both_ways() -> None:
    """A regression case from the change benchmark (its master seed 198459961, case 534166028).

    A shaft 109 x Ø49 with one through cross hole and a groove, unchanged,
    scanned in two rest poses. The hole's walls gave no features; ICP left
    it 9° off against its model (an "added" region of 79 mm³ where the
    scan's skin lay over the model's hole), and scan to scan 82° off, where
    grazing normals in the groove agreed: three false regions. The lines
    of sight into the hole's mouths now offer the turns that put the mouths
    together, and a turn quieter on both scans' sides overrules the
    features' (core.registration.turn_evidence); against the model the
    scan's side alone speaks.
    """
    from bench.changes import run_case

    rows = {row.reference: row for row in run_case(534166028, points=45_000)}
    for reference in ("model", "scan"):
        assert rows[reference].exit == 0 and rows[reference].regions == 0, (reference, rows[reference].regions)


def test_a_block_turned_over_whose_right_pose_settled_off_is_slid_back() -> None:
    """A regression case from the change benchmark (its master seed 454383463, case 768488831).

    A filleted block 85 x 34 x 26 with a pocket, a blind bore and a slot,
    a handle glued on, scanned turned over. Its right rotation came out of
    the middle ICP 2.3 mm off vertically (its two scans share only their
    sides), fitting worse than two flips and ruled out by nothing: the
    flip won, five regions of 6,654 mm³ against the handle's 358. The lines
    of sight slide it back (core.registration.evidence.slid_by_sight),
    which rules the flips out.
    """
    from bench.changes import run_case

    scan = next(row for row in run_case(768488831, points=45_000) if row.reference == "scan")
    assert scan.exit == 0 and scan.false_regions == 0 and scan.iou is not None and scan.iou >= 0.85, \
        (scan.iou, scan.false_regions, scan.regions)


def test_a_half_turn_that_fits_as_well_loses_to_the_lines_of_sight() -> None:
    """A regression case from the change benchmark (its master seed 806749199, case 579558579).

    A channel block 87 x 32 x 15 with a slot and a rib, unchanged, at
    0.5 mm noise. The half turn fit 0.496 and the right pose 0.484; the lines
    of sight said 2.5 % + 3.8 % against 1.4 % + 2.1 %, and distances took the
    half turn: a 2,539 mm³ "addition". Near ties now go to the pose the
    lines of sight contradict clearly less (core.registration.align._sighted_tie).
    """
    from bench.changes import run_case

    scan = next(row for row in run_case(579558579, points=45_000) if row.reference == "scan")
    assert scan.exit == 0 and scan.regions == 0, (scan.regions, scan.region_volume_mm3)


def test_distances_do_not_take_a_half_turn_the_lines_of_sight_contradict() -> None:
    """A regression case from the change benchmark (its master seed 213077148, case 444384714).

    A chamfered block 90 x 63 x 24 with a slot and a blind bore, a ball
    carved into it. The registration found the right pose (0.016 % of its
    points seen through); change detection took the half turn, whose
    distances past the LoD were 81 against 105 but whose lines of sight said
    0.32 %: four false regions, IoU 0.14. Such a pose must now leave half
    as much (core.changes.detect.SEEN_THROUGH_FACTOR).
    """
    from bench.changes import run_case

    scan = next(row for row in run_case(444384714, points=45_000) if row.reference == "scan")
    assert scan.exit == 0 and scan.false_regions == 0 and scan.iou is not None and scan.iou >= 0.85, \
        (scan.iou, scan.false_regions, scan.regions)


def test_a_near_tie_inside_the_grid_noise_is_left_to_the_score() -> None:
    """A regression case from the change benchmark (its master seed 901388416, case 565163453).

    A turned shaft 91 x Ø36 with a cross hole and a flat, a block glued
    on. The right pose fit 0.898 with 0.9 % + 0.4 % of its points seen
    through (the block's, and cells at edges); a wrong one fit 0.820 with
    0.4 % + 0.1 %, and the lines of sight gave it the tie: three regions,
    IoU 0.21. A tie now needs the displaced pose contradicted past the
    floor a right pose shows (core.registration.evidence.CONTRADICTION_FLOOR).
    """
    from bench.changes import run_case

    scan = next(row for row in run_case(565163453, points=45_000) if row.reference == "scan")
    assert scan.exit == 0 and scan.false_regions == 0 and scan.iou is not None and scan.iou >= 0.85, \
        (scan.iou, scan.false_regions, scan.regions)
