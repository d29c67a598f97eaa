"""A change's wall that the lines of sight prove counts its own area (core.changes.regions)."""

from __future__ import annotations

import numpy as np
from conftest import run_seed

from core.changes.regions import area_per_point, group_regions

SEED = run_seed()


def _wall(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A pocket's steep wall seen as a sparse band: points, distances (removed), footprints."""
    spacing = rng.uniform(0.3, 0.5)
    depth = rng.uniform(3.0, 5.0)
    # Two scan lines down the wall (x = 0), a point every ``spacing``, below the old surface z = 0.
    z = -np.arange(0.2, depth, spacing)
    points = np.vstack([np.column_stack([np.zeros(len(z)), np.full(len(z), y), z]) for y in (0.0, spacing)])
    points += rng.normal(0.0, 0.01, points.shape)
    distance = points[:, 2].copy()
    # The wall faces sideways, the old surface up: its footprint on the old surface is nil.
    footprint = np.zeros(len(points))
    return points, distance, footprint


def test_a_proven_wall_is_a_region_and_an_unproven_one_is_not() -> None:
    rng = np.random.default_rng(SEED)
    points, distance, footprint = _wall(rng)
    radius = 0.6
    changed = np.ones(len(points), dtype=bool)
    kwargs = dict(link_radius=radius, min_area=4.0 * np.pi * radius**2, min_points=6)
    labels, regions = group_regions(points, distance, changed, footprint, distance, **kwargs)
    assert not regions and (labels < 0).all(), f"seed {SEED}: a wall nothing proves made {len(regions)} regions"
    area = area_per_point(points)
    labels, regions = group_regions(points, distance, changed, footprint, distance, proven_area=area, **kwargs)
    assert len(regions) == 1 and regions[0].kind == "removed", f"seed {SEED}: {regions}"
    assert (labels == regions[0].id).all()
    # Proof on a few points of it is not enough: the minimums are of proven area.
    few = np.where(np.arange(len(points)) < 2, area, 0.0)
    _, regions = group_regions(points, distance, changed, footprint, distance, proven_area=few, **kwargs)
    assert not regions, f"seed {SEED}: two proven points made a region"
