"""Scan-to-scan change detection with lines of sight (scans that carry sensor positions).

The station's scans say where the sensor saw each point from; between two
of them :func:`core.changes.detect.detect_changes` uses that evidence
(:mod:`core.changes.evidence`). On a procedural bored block (seed as in
``tests/test_m3c2_bores.py``): the unchanged pair gives no region, and a
glued-on addition is found as one added region.
"""

from __future__ import annotations

import numpy as np
import pytest
from bored_parts import POINTS, PROFILE, SEED, SIGMA_MM, bored_part

from bench.generate.changes import make_change
from bench.generate.scans import (
    FACING_TABLE_Z,
    coverage_radius,
    point_truth,
    rest_pose,
    scan,
    seen_by,
    to_model,
)
from bench.generate.surface import Surface
from core.changes.detect import detect_changes
from core.types import Geometry

#: The addition must come out at least this well (IoU over the points both scans saw).
ADDED_IOU = 0.7
#: An addition under the old part is drawn at least this big (a blob r 1.9 mm,
#: 1.6 mm high covers about the regions' minimum area: too close to call).
MIN_TABLE_MM3 = 40.0



@pytest.fixture(scope="module")
def case():
    part = bored_part(SEED)
    rng = np.random.default_rng([SEED, 2])
    old_pose = rest_pose(part.mesh, rng)
    old = scan(part.mesh, old_pose, profile=PROFILE, seed=int(rng.integers(1 << 30)), points=POINTS)
    assert old.sensor_positions() is not None
    return part, rng, old_pose, old


def _off_the_table(part, old_pose, first_seed: int, draws: int, **kind):
    """The first change drawn (seeds from ``first_seed``) whose spot did not face the old table, else the last."""
    for k in range(draws):
        change = make_change(part, first_seed + k, **kind)
        if (old_pose[:3, :3] @ change.normal)[2] > FACING_TABLE_Z:
            break
    return change


def _compared(part, rng, old_pose, old, change):
    """``change`` scanned in a new rest pose showing it, compared with the old scan at the true pose.

    Returns the result, the new points whose old surface the old scan saw
    (out of the 1-3 sigma band) and those of them truly changed.
    """
    new_pose = rest_pose(change.mesh, rng, show=change.normal)
    new = scan(change.mesh, new_pose, profile=PROFILE, seed=int(rng.integers(1 << 30)), points=POINTS)
    result = detect_changes(Geometry(path=None, cloud=old), new, transform=old_pose @ np.linalg.inv(new_pose))
    truth = point_truth(to_model(new.points, new_pose), Surface(part.mesh), Surface(change.mesh),
                        (SIGMA_MM, 3 * SIGMA_MM))
    old_model = to_model(old.points, old_pose)
    seen = seen_by(old_model, coverage_radius(old_model, rng), truth.foot) & ~truth.ambiguous
    return result, seen, truth.changed & seen


def _iou(result, seen: np.ndarray, changed: np.ndarray) -> float:
    """Points in a region against the truly changed, over the points scored (``seen``)."""
    detected = (result.region >= 0) & seen
    return float((detected & changed).sum() / (detected | changed).sum())


def test_unchanged_pair_with_lines_of_sight_gives_no_region(case) -> None:
    part, rng, old_pose, old = case
    new_pose = rest_pose(part.mesh, rng)
    again = scan(part.mesh, new_pose, profile=PROFILE, seed=int(rng.integers(1 << 30)), points=POINTS)
    result = detect_changes(Geometry(path=None, cloud=old), again, transform=old_pose @ np.linalg.inv(new_pose))
    assert not result.regions, f"seed {SEED} ({part.name}): {[round(r.volume) for r in result.regions]} mm³"


def test_addition_found_by_lines_of_sight(case) -> None:
    part, rng, old_pose, old = case
    # The first addition drawn whose spot the old scan did not have on the
    # table (where it never looked there is no evidence, by design).
    change = _off_the_table(part, old_pose, SEED, 10, kind="added", depth_mm=(1.5, 3.0))
    result, seen, changed = _compared(part, rng, old_pose, old, change)
    if changed.sum() < 30:
        pytest.skip(f"seed {SEED}: the old scan did not see where the addition stands ({change.description})")
    iou = _iou(result, seen, changed)
    kinds = [r.kind for r in result.regions]
    # Found as added and nothing else; a handle may come out as one region or as
    # its two feet (CI seed 48213977: IoU 0.959 in two regions), so the count is not held.
    assert iou >= ADDED_IOU and kinds and set(kinds) == {"added"}, \
        f"seed {SEED} ({part.name}, {change.description}): IoU {iou:.3f}, regions {kinds}"


#: A handle must come out at least this well: its rod, standing before the
#: background in most old views, is proven only over the old surface.
HANDLE_IOU = 0.75


def test_a_glued_handle_is_found_whole_not_only_where_old_lines_crossed_it(case) -> None:
    """Most of a handle's rod is unmeasured and unwitnessed: it grows from the proven part."""
    part, rng, old_pose, old = case
    change = _off_the_table(part, old_pose, SEED + 200, 20, kind="added", tool="handle", depth_mm=(3.0, 6.0))
    result, seen, changed = _compared(part, rng, old_pose, old, change)
    if changed.sum() < 30:
        pytest.skip(f"seed {SEED}: the old scan did not see where the handle stands ({change.description})")
    iou = _iou(result, seen, changed)
    assert iou >= HANDLE_IOU and {r.kind for r in result.regions} == {"added"}, \
        f"seed {SEED} ({part.name}, {change.description}): IoU {iou:.3f}, regions {[r.kind for r in result.regions]}"


#: A ball carve must come out at least this well, over the points whose old surface the old scan saw.
CARVE_IOU = 0.8
MIN_CARVE_POINTS = 100


def test_a_ball_carve_is_found_whole_walls_included(case) -> None:
    """The carve's steep walls, unmeasured and unproven, grow from its proven floor."""
    part, _, old_pose, old = case
    rng = np.random.default_rng([SEED, 3])  # its own draws: the module's are shared in file order
    old_model = to_model(old.points, old_pose)
    radius = coverage_radius(old_model, rng)
    for k in range(8):
        # A carve the old scan saw, big enough for the regions' minimum at this
        # scan's density (a 42-point carve is below it: too close to call).
        change = make_change(part, SEED + 300 + k, kind="removed", tool="ball", depth_mm=(2.0, 3.0))
        if (old_pose[:3, :3] @ change.normal)[2] <= FACING_TABLE_Z:
            continue
        new_pose = rest_pose(change.mesh, rng, show=change.normal)
        new = scan(change.mesh, new_pose, profile=PROFILE, seed=int(rng.integers(1 << 30)), points=POINTS)
        truth = point_truth(to_model(new.points, new_pose), Surface(part.mesh), Surface(change.mesh),
                            (SIGMA_MM, 3 * SIGMA_MM))
        seen = seen_by(old_model, radius, truth.foot) & ~truth.ambiguous
        changed = truth.changed & seen
        if changed.sum() >= MIN_CARVE_POINTS:
            break
    else:
        pytest.skip(f"seed {SEED} ({part.name}): no ball carve of {MIN_CARVE_POINTS} seen points in 8 draws")
    result = detect_changes(Geometry(path=None, cloud=old), new, transform=old_pose @ np.linalg.inv(new_pose))
    iou = _iou(result, seen, changed)
    assert iou >= CARVE_IOU and {r.kind for r in result.regions} == {"removed"}, \
        f"seed {SEED} ({part.name}, {change.description}): IoU {iou:.3f}, regions {[r.kind for r in result.regions]}"


def test_addition_on_the_face_that_stood_on_the_table(case) -> None:
    """Glued on where the old part met the table: no old line of sight, but that space was the table's."""
    part, rng, old_pose, old = case
    for k in range(40):
        change = make_change(part, SEED + 100 + k, kind="added", depth_mm=(1.5, 3.0))
        # On the table: facing down, and where the old part met it (z = 0);
        # big enough to clear the regions' minimum area at any spot.
        spot_z = (old_pose[:3, :3] @ change.where + old_pose[:3, 3])[2]
        if (old_pose[:3, :3] @ change.normal)[2] < -0.9 and spot_z < 0.5 and change.volume_mm3 >= MIN_TABLE_MM3:
            break
    else:
        pytest.skip(f"seed {SEED} ({part.name}): no addition drawn on the face that stood on the table")
    new_pose = rest_pose(change.mesh, rng, show=change.normal)
    new = scan(change.mesh, new_pose, profile=PROFILE, seed=int(rng.integers(1 << 30)), points=POINTS)
    pose = old_pose @ np.linalg.inv(new_pose)
    result = detect_changes(Geometry(path=None, cloud=old), new, transform=pose)
    truth = point_truth(to_model(new.points, new_pose), Surface(part.mesh), Surface(change.mesh),
                        (SIGMA_MM, 3 * SIGMA_MM))
    # In the old scan's frame the table top is z = 0; what stands 0.5 mm below it is the addition.
    height = (new.points @ pose[:3, :3].T + pose[:3, 3])[:, 2]
    below = truth.changed & ~truth.ambiguous & (height < -0.5)
    assert below.sum() >= 30, f"seed {SEED}: {change.description} shows {below.sum()} points below the table"
    added_ids = [r.id for r in result.regions if r.kind == "added"]
    found = np.isin(result.region, added_ids)
    assert found[below].mean() >= ADDED_IOU, \
        f"seed {SEED} ({part.name}, {change.description}): {found[below].mean():.2f} of it found"
    # The old bottom round the addition, first seen now, may ride along at its rim,
    # matched to old surface beyond the part's material (seed 4242: 45 of 212
    # points, all within 0.2 mm of the table; 5150: 110 of 362).
    false = found & ~truth.changed & ~truth.ambiguous
    assert false.sum() <= found.sum() / 3, f"seed {SEED}: {false.sum()} of {found.sum()} found points unchanged"
    assert not any(r.kind == "removed" for r in result.regions), [r.kind for r in result.regions]
    volume = sum(r.volume for r in result.regions if r.kind == "added")
    # Not much more than the boolean's volume (what stands below the table is part of it;
    # the rim riding along adds a little: seed 4242, 83 of 68 mm³).
    assert 0.0 < volume <= 1.5 * change.volume_mm3, (volume, change.volume_mm3)


def test_table_height_only_for_a_cloud_resting_on_the_turntable(case) -> None:
    from core.changes.table import table_height

    _, _, _, old = case
    points, sensors = np.asarray(old.points), old.sensor_positions()
    assert table_height(points, sensors, 2 * SIGMA_MM) == 0.0
    lifted = points + np.array([0.0, 0.0, 2.0 * np.ptp(points[:, 2])])
    assert table_height(lifted, sensors, 2 * SIGMA_MM) is None
    sunk = points - np.array([0.0, 0.0, 2.0])
    assert table_height(sunk, sensors, 2 * SIGMA_MM) is None
    assert table_height(points, sensors * (1.0, 1.0, -1.0), 2 * SIGMA_MM) is None
