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



@pytest.fixture(scope="module")
def case():
    part = bored_part(SEED)
    rng = np.random.default_rng([SEED, 2])
    old_pose = rest_pose(part.mesh, rng)
    old = scan(part.mesh, old_pose, profile=PROFILE, seed=int(rng.integers(1 << 30)), points=POINTS)
    assert old.sensor_positions() is not None
    return part, rng, old_pose, old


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
    for k in range(10):
        change = make_change(part, SEED + k, kind="added", depth_mm=(1.5, 3.0))
        if (old_pose[:3, :3] @ change.normal)[2] > FACING_TABLE_Z:
            break
    new_pose = rest_pose(change.mesh, rng, show=change.normal)
    new = scan(change.mesh, new_pose, profile=PROFILE, seed=int(rng.integers(1 << 30)), points=POINTS)
    result = detect_changes(Geometry(path=None, cloud=old), new, transform=old_pose @ np.linalg.inv(new_pose))
    truth = point_truth(to_model(new.points, new_pose), Surface(part.mesh), Surface(change.mesh),
                        (SIGMA_MM, 3 * SIGMA_MM))
    old_model = to_model(old.points, old_pose)
    seen = seen_by(old_model, coverage_radius(old_model, rng), truth.foot) & ~truth.ambiguous
    changed = truth.changed & seen
    if changed.sum() < 30:
        pytest.skip(f"seed {SEED}: the old scan did not see where the addition stands ({change.description})")
    detected = (result.region >= 0) & seen
    iou = float((detected & changed).sum() / (detected | changed).sum())
    kinds = [r.kind for r in result.regions]
    # Found as added and nothing else; a handle may come out as one region or as
    # its two feet (CI seed 48213977: IoU 0.959 in two regions), so the count is not held.
    assert iou >= ADDED_IOU and kinds and set(kinds) == {"added"}, \
        f"seed {SEED} ({part.name}, {change.description}): IoU {iou:.3f}, regions {kinds}"
