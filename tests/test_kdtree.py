"""core.points.kdtree answers like scipy's cKDTree (the conventions the registration code relies on)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from core.points.kdtree import KDTree


@pytest.fixture(scope="module")
def clouds() -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(1)
    return rng.normal(size=(5000, 3)), rng.normal(size=(2000, 3)) * 1.5


def test_nearest_neighbour_matches_scipy(clouds) -> None:
    data, query = clouds
    dist, idx = KDTree(data).query(query)
    ref_dist, ref_idx = cKDTree(data).query(query)
    assert dist.shape == (2000,) and idx.dtype == np.int64
    np.testing.assert_allclose(dist, ref_dist, rtol=1e-9, atol=1e-12)
    assert np.array_equal(idx, ref_idx)


def test_k_neighbours_and_distance_bound_match_scipy(clouds) -> None:
    data, query = clouds
    tree = KDTree(data)
    dist, idx = tree.query(query, k=6, distance_upper_bound=0.3)
    ref_dist, ref_idx = cKDTree(data).query(query, k=6, distance_upper_bound=0.3)
    assert dist.shape == (2000, 6)
    assert np.array_equal(np.isinf(dist), np.isinf(ref_dist))
    assert (idx[np.isinf(dist)] == len(tree)).all()
    found = np.isfinite(dist)
    np.testing.assert_allclose(dist[found], ref_dist[found], rtol=1e-9, atol=1e-12)
    assert np.array_equal(idx[found], ref_idx[found])


def test_more_neighbours_than_points_and_an_empty_tree() -> None:
    points = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    dist, idx = KDTree(points).query(np.array([[0.1, 0.0, 0.0]]), k=3)
    np.testing.assert_allclose(dist[0, :2], [0.1, 0.9])
    assert np.isinf(dist[0, 2]) and list(idx[0]) == [0, 1, 2]
    empty = KDTree(np.zeros((0, 3)))
    dist, idx = empty.query(np.ones((4, 3)))
    assert np.isinf(dist).all() and (idx == 0).all() and len(empty) == 0
    assert np.array_equal(KDTree(points).data, points)
