"""A scan far denser than its change is wide still reflects: the delta grid's cell is coarsened to fit.

The delta's grid cell derives from the scan's point spacing; a 1-million-point
scan of the knight made a region's grid of 2-spacing cells larger than
``MAX_GRID_POINTS`` and ``station reflect`` failed with "delta grid (42, 100,
96) exceeds 400000 points". Here a small box is scanned densely (sampled
over its surface, ~40k points at 0.03 mm spacing, 0.005 mm noise) after a
ball burr took 2 mm out of its top, and the test first shows that the grid
at the scan's own cell would pass the cap, then that the carve is carried
into the model within the volume tolerance of issue 5.
"""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from core.changes.detect import detect_changes
from core.changes.result import ChangeResult
from core.mesh.checks import mesh_checks
from core.points.sampling import density_for_spacing, point_spacing, sample_mesh
from core.reflect.delta import MAX_GRID_POINTS
from core.reflect.field import ModelField
from core.reflect.footprint import CELL_SPACINGS, delta_inputs
from core.reflect.mesh import reflect_mesh
from core.types import Geometry, PointCloud
from simulators.workpiece import Workpiece

#: The scan's nearest-neighbour spacing, mm: fine against a 6 mm carve.
SPACING_MM = 0.03
NOISE_MM = 0.005
#: Volume of the change recovered within this fraction (issue 5's target).
VOLUME_CHANGE_REL = 0.10


DenseCarve = tuple[Workpiece, Workpiece, PointCloud, ChangeResult]


@pytest.fixture(scope="module")
def dense_carve() -> DenseCarve:
    block = Workpiece.from_mesh(trimesh.creation.box(extents=(8.0, 8.0, 3.0)))
    # A 3 mm ball burr 2 mm deep into the top (z = 1.5): a dimple ~5.7 mm across.
    after = block.carve_sphere(np.array([0.3, -0.2, 1.5 + 1.0]), 3.0)
    count = int(after.mesh.area * density_for_spacing(SPACING_MM))
    sample = sample_mesh(after.mesh, count=count, seed=11)
    noise = np.random.default_rng(12).normal(0.0, NOISE_MM, (count, 1))
    scan = PointCloud(points=sample.points + noise * sample.normals, normals=sample.normals)
    return block, after, scan, detect_changes(Geometry(path=None, mesh=block.mesh), scan, transform=np.eye(4))


def test_the_scan_is_dense_enough_that_its_own_cell_would_overflow_the_grid(dense_carve: DenseCarve) -> None:
    block, _, scan, changes = dense_carve
    removed = [r for r in changes.regions if r.kind == "removed"]
    assert removed, "the carve was not detected"
    spacing = point_spacing(np.asarray(scan.points))
    mask = changes.region == removed[0].id
    points = np.asarray(changes.aligned_points)
    spec, _, _ = delta_inputs("removed", mask, points, np.asarray(changes.aligned_normals),
                              np.isfinite(points).all(axis=1), ModelField(block.mesh), spacing)
    # The grid at the scan's own cell, boxed and padded as core.reflect.footprint
    # and core.reflect.delta do it, is over the cap...
    cell = CELL_SPACINGS * spacing
    both = np.vstack([points[mask], spec.region_feet])
    margin = spec.full_radius + spec.band + 2.0 * cell
    own = [np.arange(lo - margin - cell, hi + margin + 2 * cell, cell)
           for lo, hi in zip(both.min(axis=0), both.max(axis=0), strict=True)]
    assert int(np.prod([len(a) for a in own])) > MAX_GRID_POINTS
    # ...so the cell was coarsened until it fits.
    assert spec.cell > cell
    axes = [np.arange(lo - spec.cell, hi + 2 * spec.cell, spec.cell)
            for lo, hi in zip(spec.lower, spec.upper, strict=True)]
    assert int(np.prod([len(a) for a in axes])) <= MAX_GRID_POINTS


def test_a_dense_scans_carve_is_reflected_within_the_volume_tolerance(dense_carve: DenseCarve) -> None:
    block, after, scan, changes = dense_carve
    result = reflect_mesh(block.mesh, scan, changes=changes)
    checks = mesh_checks(result.mesh)
    assert checks.closed_volume, checks
    assert [r.kind for r in result.regions if r.action != "skipped"] == ["removed"]
    true_change = after.volume - block.volume
    measured = checks.volume - block.volume
    assert true_change < -10.0
    print(f"dense carve: reflected {measured:.3f} mm³, true {true_change:.3f} mm³")
    assert abs(measured - true_change) <= VOLUME_CHANGE_REL * abs(true_change), (measured, true_change)
