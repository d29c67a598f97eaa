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


def test_a_proven_fragment_beyond_the_rim_joins_the_change_and_an_unproven_one_does_not() -> None:
    rng = np.random.default_rng(SEED)
    radius = 0.5
    spacing = 0.3
    # The hole's mouth: a changed patch 4 x 4 mm, 1 mm down, ringed by quiet (unchanged) surface.
    grid = np.stack(np.meshgrid(np.arange(-4, 4, spacing), np.arange(-4, 4, spacing)), -1).reshape(-1, 2)
    inner = (np.abs(grid) < 2.0).all(axis=1)
    surface = np.column_stack([grid, np.where(inner, -1.0, 0.0)])
    # Wall fragments deeper down, beyond the link radius from the mouth, within the bridge
    # radius, with unchanged measured points between (a ledge the bridge's quiet test sees).
    depth = rng.uniform(2.0, 2.4)
    ys = np.arange(0.0, 5 * spacing, spacing)
    fragment = np.column_stack([np.full(5, 2.3), ys, np.full(5, -depth)])
    stray = fragment * np.array([-1.0, 1.0, 1.0])  # the same on the other side, unproven
    ledge = np.vstack([np.column_stack([np.full(5, x), ys, np.full(5, -(1.0 + depth) / 2)]) for x in (2.1, -2.1)])
    points = np.vstack([surface, fragment, stray, ledge])
    points = points + rng.normal(0.0, 0.005, points.shape)
    n_surface = len(surface)
    distance = np.concatenate([surface[:, 2], np.full(10, -depth), np.zeros(len(ledge))])
    changed = np.concatenate([inner, np.ones(10, dtype=bool), np.zeros(len(ledge), dtype=bool)])
    footprint = np.concatenate([np.full(n_surface, spacing**2), np.zeros(10 + len(ledge))])
    proven = np.zeros(len(points))
    proven[n_surface:n_surface + 5] = 4 * spacing**2  # the lines of sight prove the first fragment
    strong = np.abs(distance) > 0.5
    kwargs = dict(link_radius=radius, min_area=4.0 * np.pi * radius**2, min_points=12,
                  bridge_radius=4.0 * radius, strong=strong, min_strong_area=1.5 * np.pi * radius**2,
                  proven_area=proven)
    labels, regions = group_regions(points, distance, changed, footprint, distance, **kwargs)
    mouth = labels[:n_surface][inner]
    assert len(set(mouth)) == 1 and mouth[0] >= 0, f"seed {SEED}: {regions}"
    assert (labels[n_surface:n_surface + 5] == mouth[0]).all(), f"seed {SEED}: the proven fragment stayed apart"
    assert (labels[n_surface + 5:] < 0).all(), f"seed {SEED}: an unproven fragment joined or stood alone"
