"""Scan-to-scan comparison (M3C2 cylinders) on parts with bores, bosses and sharp edges.

Issue 15: an unchanged bored bracket compared scan-to-scan gave regions of
hundreds of mm³ inside the bore and on the boss. With the true pose the
cylinders did so at sharp edges: just below a rim the cylinder reaches the
adjacent face, whose normals lean across the edge far enough to pass as
compatible (:func:`core.changes.m3c2._not_crossed`). Here the scans carry no
sensor positions, so the M3C2 comparison alone is measured.

The part is a procedural block with at least one bore, counterbore or boss
(:mod:`bench.generate.parts`), its seed drawn from ``SEED`` (fixed, drawn
at random once) or ``SCAN_STATION_TEST_SEED`` to draw another; the
unchanged pair is also run on ``DIAGNOSED_SEED``, the channel block whose
rims showed the cause (without the edge test: a 10 mm³ region unchanged,
an 85 mm³ false "added" region beside a drilled hole).
"""

from __future__ import annotations

import numpy as np
import pytest
from bored_parts import POINTS, PROFILE, SEED, SIGMA_MM, bored_part

from bench.generate.changes import make_change
from bench.generate.scans import coverage_radius, point_truth, rest_pose, scan, seen_by, to_model
from bench.generate.surface import Surface
from core.changes.detect import detect_changes
from core.types import SENSOR_FIELDS, Geometry, PointCloud

DIAGNOSED_SEED = 73391261
#: The carve must come out at least this well (IoU over the points both scans saw).
CARVE_IOU = 0.5



def without_sensors(cloud: PointCloud) -> PointCloud:
    fields = {k: v for k, v in cloud.fields.items() if k not in SENSOR_FIELDS}
    return PointCloud(points=cloud.points, normals=cloud.normals, fields=fields, source=cloud.source)


def make_case(seed: int):
    part = bored_part(seed)
    rng = np.random.default_rng([seed, 1])
    old_pose, new_pose = rest_pose(part.mesh, rng), rest_pose(part.mesh, rng)
    old = scan(part.mesh, old_pose, profile=PROFILE, seed=int(rng.integers(1 << 30)), points=POINTS)
    again = scan(part.mesh, new_pose, profile=PROFILE, seed=int(rng.integers(1 << 30)), points=POINTS)
    return part, rng, old_pose, new_pose, without_sensors(old), without_sensors(again)


@pytest.fixture(scope="module")
def case():
    return make_case(SEED)


@pytest.mark.parametrize("seed", [SEED, DIAGNOSED_SEED])
def test_unchanged_bored_part_scan_to_scan_gives_no_region(case, seed: int) -> None:
    part, _, old_pose, new_pose, old, again = case if seed == SEED else make_case(seed)
    result = detect_changes(Geometry(path=None, cloud=old), again, transform=old_pose @ np.linalg.inv(new_pose))
    volumes = [round(r.volume) for r in result.regions]
    assert not result.regions, f"seed {seed} ({part.name}): regions of {volumes} mm³"


def test_removed_carve_on_the_bored_part_is_still_found(case) -> None:
    part, rng, old_pose, _, old, _ = case
    change = make_change(part, SEED, kind="removed", depth_mm=(1.5, 3.0))
    new_pose = rest_pose(change.mesh, rng, show=change.normal)
    new = scan(change.mesh, new_pose, profile=PROFILE, seed=int(rng.integers(1 << 30)), points=POINTS)
    result = detect_changes(Geometry(path=None, cloud=old), without_sensors(new),
                            transform=old_pose @ np.linalg.inv(new_pose))
    truth = point_truth(to_model(new.points, new_pose), Surface(part.mesh), Surface(change.mesh),
                        (SIGMA_MM, 3 * SIGMA_MM))
    old_model = to_model(old.points, old_pose)
    seen = seen_by(old_model, coverage_radius(old_model, rng), truth.foot) & ~truth.ambiguous
    changed = truth.changed & seen
    if changed.sum() < 30:
        pytest.skip(f"seed {SEED}: the old scan did not see the carve ({change.description})")
    detected = (result.region >= 0) & seen
    iou = float((detected & changed).sum() / (detected | changed).sum())
    kinds = {r.kind for r in result.regions}
    assert iou >= CARVE_IOU and kinds == {"removed"}, \
        f"seed {SEED} ({part.name}, {change.description}): IoU {iou:.3f}, regions {kinds}"
