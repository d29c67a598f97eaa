"""Small changes and their outlines: a carve a few averaging discs across is
found and outlined, an arch's air is not counted as material, and unchanged
scans stay unchanged (fresh cases each run, seed in the test id)."""

from __future__ import annotations

import manifold3d as mf
import numpy as np
import pytest
import trimesh
from conftest import run_seed
from test_changes import POSE_NEW, block, detect, trimesh_of, turntable_scan

from core.changes.detect import detect_changes
from core.changes.grid import grid_measure
from core.types import Geometry

SEED = run_seed()
rng = np.random.default_rng([SEED, 7])
#: Small ball carves on the block's top face: (x, y, radius, depth) mm,
#: drawn fresh. A cap of ~3 mm radius holds a few dozen scan points.
CARVES = [(float(rng.uniform(-10, 6)), float(rng.uniform(-8, 4)), float(rng.uniform(3.0, 4.0)),
           float(rng.uniform(1.2, 2.0))) for _ in range(3)]
#: Noise, averaging and the outline's finer median leave the recovered
#: volume of a carve this small within this fraction of the boolean's.
SMALL_VOLUME_TOLERANCE = 0.35
#: Changed scan points against truth (points the true carve moved by more
#: than 3 sigma), over the union of both minus the points in the 1-3 sigma band.
MIN_IOU = 0.7
SPARSE_PIXELS = 52


def _carved(x: float, y: float, radius: float, depth: float) -> tuple[trimesh.Trimesh, float, np.ndarray]:
    solid = block()
    top = 16.0
    centre = np.array([x, y, top + radius - depth])
    carved = solid - mf.Manifold.sphere(radius, 96).translate(tuple(centre))
    return trimesh_of(carved), solid.volume() - carved.volume(), centre


@pytest.fixture(scope="module")
def model() -> Geometry:
    return Geometry(path=None, mesh=trimesh_of(block()))


@pytest.mark.parametrize("carve", CARVES, ids=[f"seed{SEED}-{i}" for i in range(len(CARVES))])
def test_small_deep_carve_is_one_region_with_its_outline(model, carve):
    _, _, radius, depth = carve
    mesh, volume, centre = _carved(*carve)
    # A sparse scan (a third of the other tests' rays): the carve holds a
    # few dozen points, fewer than the area minimum asks of a faint change.
    scan = turntable_scan(mesh, POSE_NEW, seed=SEED % 1000, pixels=SPARSE_PIXELS)
    result = detect_changes(model, scan, transform=np.linalg.inv(POSE_NEW))
    removed = [r for r in result.regions if r.kind == "removed"]
    assert len(result.regions) == 1 and len(removed) == 1, result.regions
    assert abs(removed[0].volume - volume) <= SMALL_VOLUME_TOLERANCE * volume, (removed[0].volume, volume)
    # Truth per point from its aligned position: the depth of the carve's
    # sphere below the old top face at the point's place across it.
    pts = result.aligned_points
    across = np.linalg.norm(pts[:, :2] - centre[:2], axis=1)
    on_top = pts[:, 2] > 16.0 - depth - 1.0
    sphere_z = centre[2] - np.sqrt(np.maximum(radius**2 - across**2, 0.0))
    true_depth = np.where(on_top & (across < radius), np.maximum(16.0 - sphere_z, 0.0), 0.0)
    changed_true = true_depth >= 0.3
    quiet_true = true_depth <= 0.1
    labelled = result.region >= 0
    scored = changed_true | quiet_true
    iou = (labelled & changed_true).sum() / ((labelled | changed_true) & scored).sum()
    assert iou >= MIN_IOU, (iou, int(changed_true.sum()), int(labelled.sum()))


def test_unchanged_block_with_fresh_noise_gives_no_region(model):
    for seed in (SEED % 997, SEED % 991 + 1):
        result = detect(model, model.mesh, seed=seed, pose=POSE_NEW)
        assert result.regions == (), (seed, result.regions)


def test_arch_counts_material_not_the_air_under_it():
    """A slab 1 mm thick held 3 mm above the old surface (a bridge's deck):
    its top and underside are both seen, so the cell holds 1 mm, not 4."""
    g = np.random.default_rng([SEED, 8])
    n = 4000
    xy = g.uniform(0, 10, size=(n, 2))
    top = np.column_stack([xy, np.full(n, 4.0)])
    under = np.column_stack([g.uniform(0, 10, size=(n, 2)), np.full(n, 3.0)])
    points = np.concatenate([top, under])
    normals = np.tile([0.0, 0.0, 1.0], (2 * n, 1))  # the old surface's normal, z = 0 plane
    depth = points[:, 2].copy()
    facing_back = np.r_[np.zeros(n, bool), np.ones(n, bool)]
    with_under = grid_measure(points, normals, depth, 0.25, sign=-1.0, facing_back=facing_back)
    without = grid_measure(points, normals, depth, 0.25, sign=-1.0)
    assert with_under is not None and without is not None
    assert with_under.volume == pytest.approx(100.0, rel=0.08)
    assert without.volume == pytest.approx(400.0, rel=0.08)



def test_region_round_a_curved_surface_is_measured_patch_by_patch():
    """Material 1 mm deep removed over half a cylinder's round (r 10 mm,
    10 mm long): no one plane lies under it, so the height grid is taken
    patch by patch of like normals; the volume is the shell's."""
    from core.changes.regions import area_per_point, group_regions

    g = np.random.default_rng([SEED, 10])
    n, radius_mm, depth_mm, length_mm = 6000, 10.0, 1.0, 10.0
    angle = g.uniform(0.0, np.pi, n)
    z = g.uniform(0.0, length_mm, n)
    radial = np.column_stack([np.cos(angle), np.sin(angle), np.zeros(n)])
    points = radial * (radius_mm - depth_mm) + np.column_stack([np.zeros((n, 2)), z])
    distance = np.full(n, -depth_mm)
    footprint = area_per_point(points)
    _, regions = group_regions(points, distance, np.ones(n, bool), footprint, distance,
                               link_radius=0.6, min_area=2.0, min_points=12,
                               reference_normals=radial, cell=0.3)
    shell = 0.5 * np.pi * (radius_mm**2 - (radius_mm - depth_mm) ** 2) * length_mm
    assert grid_measure(points, radial, distance, 0.3) is None  # one plane refuses it
    assert len(regions) == 1 and regions[0].kind == "removed"
    assert regions[0].volume == pytest.approx(shell, rel=0.12), (regions[0].volume, shell)
