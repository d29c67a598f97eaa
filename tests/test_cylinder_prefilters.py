"""The change kernels' shortcuts answer exactly what the slow way does.

``Reach`` lets the M3C2 walk skip segments with no point in reach: it must
never skip one that a kd-tree query would find a point for. ``Cells.along``
reads the cells of samples along lines: the same cells as ``lookup`` of the
sample points.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from core.changes import cylinders
from core.changes.cylinders import Reach
from core.changes.sightlines import Cells


def _plate(rng: np.random.Generator, n: int) -> np.ndarray:
    """A thin noisy plate with a bump: most of space is empty, as round a scan."""
    xy = rng.uniform(0.0, 40.0, size=(n, 2))
    z = 0.05 * rng.standard_normal(n) + 3.0 * np.exp(-((xy - 20.0) ** 2).sum(axis=1) / 20.0)
    return np.column_stack([xy, z])


@pytest.mark.parametrize("dense", [True, False])
def test_reach_never_misses_a_point_within_reach(dense: bool, monkeypatch: pytest.MonkeyPatch) -> None:
    rng = np.random.default_rng(7)
    points = _plate(rng, 20_000)
    reach = 0.47
    if not dense:
        monkeypatch.setattr(cylinders, "MAX_REACH_CELLS", 0)
    near = Reach(points, reach)
    assert (near.table is not None) == dense
    # Queries all over and beyond the plate, and some at exactly the reach from a point.
    direction = rng.standard_normal((5_000, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    queries = np.concatenate([rng.uniform([-5.0, -5.0, -3.0], [45.0, 45.0, 6.0], size=(100_000, 3)),
                              points[:5_000] + reach * direction])
    distance, _ = cKDTree(points).query(queries, distance_upper_bound=reach * (1.0 + 1e-12))
    found = np.isfinite(distance)
    said = near.near(queries)
    assert not (found & ~said).any()
    # It is a filter worth having: most of the empty space is ruled out.
    assert said.sum() < 0.5 * len(queries)
    assert said.sum() >= found.sum() > 1_000


def test_cells_along_reads_the_cells_lookup_reads() -> None:
    rng = np.random.default_rng(11)
    points = _plate(rng, 20_000)
    normals = np.tile([0.0, 0.0, 1.0], (len(points), 1))
    cells = Cells.of(points, normals, 0.3)
    origins = points[rng.choice(len(points), 3_000)]
    directions = rng.standard_normal((3_000, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    t = np.arange(0.15, 12.0, 0.15)
    samples = origins[:, None, :] + t[None, :, None] * directions[:, None, :]
    expected = cells.lookup(samples)
    assert np.array_equal(cells.along(origins, directions, t), expected)
    assert (expected >= 0).any() and (expected < 0).any()
