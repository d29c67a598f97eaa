"""Sparse points deep in a change join it; lone outliers and the other sign do not (core.changes.strays)."""

from __future__ import annotations

import numpy as np
from conftest import run_seed
from scipy.spatial import cKDTree

from core.changes.strays import STRAY_LINK_RADII, join_strays

SEED = run_seed()


def test_a_holes_sparse_wall_joins_the_change_at_its_mouth() -> None:
    rng = np.random.default_rng(SEED)
    radius = rng.uniform(0.5, 1.0)
    spacing = radius / 3.0
    # The carve's floor round the hole's mouth: densely measured, changed (removed).
    grid = np.stack(np.meshgrid(np.arange(-3, 3, spacing), np.arange(-3, 3, spacing)), -1).reshape(-1, 2)
    floor = np.column_stack([grid, np.full(len(grid), -0.5)])
    # The wall below it, seen at a grazing angle: points 1-1.8 radii apart, going down.
    depth = rng.uniform(4.0, 8.0)
    steps = np.cumsum(rng.uniform(1.0, 0.9 * STRAY_LINK_RADII, 40) * radius)
    steps = steps[steps < depth]
    wall = np.column_stack([np.full(len(steps), 1.0), np.zeros(len(steps)), -0.5 - steps])
    # A lone outlier far from any change, and one beside the floor but on the other side of the old surface.
    lone = np.array([[10.0, 10.0, -3.0]])
    above = np.array([[-2.0, -2.0, 1.5]])
    points = np.vstack([floor, wall, lone, above])
    tree = cKDTree(points)
    n_floor, n_wall = len(floor), len(wall)
    distance = np.full(len(points), np.nan)
    distance[:n_floor] = -0.5
    changed = np.zeros(len(points), dtype=bool)
    changed[:n_floor] = True
    truth = points[:, 2].copy()  # the old surface is z = 0: a point's own signed distance is its z

    def raw(indices: np.ndarray) -> np.ndarray:
        return truth[indices] + rng.normal(0.0, 0.02, len(indices))

    got, flags, links = join_strays(tree, distance, changed, raw, radius=radius, floor=0.3)
    wall_idx = np.arange(n_floor, n_floor + n_wall)
    assert flags[wall_idx].all(), f"seed {SEED}: {flags[wall_idx].sum()} of {n_wall} wall points joined"
    assert np.allclose(got[wall_idx], truth[wall_idx], atol=0.1)
    assert not flags[-2] and np.isnan(got[-2]), "a lone outlier stays unmeasured"
    assert not flags[-1] and np.isnan(got[-1]), "the other side of the old surface does not join a removal"
    # Every joined stray is linked to a point of the change (or to a stray already joined).
    assert set(links[:, 0]) == set(wall_idx) and flags[links[:, 1]].all()
    # Nothing changed, nothing joins.
    _, none, no_links = join_strays(tree, distance, np.zeros(len(points), dtype=bool), raw,
                                    radius=radius, floor=0.3)
    assert not none.any() and len(no_links) == 0
