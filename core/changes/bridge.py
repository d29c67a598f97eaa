"""Components of one sign joined across gaps no view saw (a slot's walls and floor are one change)."""

from __future__ import annotations

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree


def bridge_components(points: np.ndarray, idx: np.ndarray, comp: np.ndarray, bridge_radius: float,
                      link_radius: float, quiet_tree: cKDTree | None,
                      joinable: np.ndarray | None = None) -> tuple[int, np.ndarray]:
    """Join components across gaps that hold no measured unchanged point.

    For each pair of components with points closer than ``bridge_radius``,
    their closest pair is looked at: when no unchanged point with data lies
    within ``link_radius`` of its midpoint or of the points a third and two
    thirds of the way, the gap is surface nobody saw (or air, across a
    slot), not stable surface between two changes, and they are joined.

    Parameters
    ----------
    points : (n, 3) float
    idx : (m,) int
        The changed points of one sign (indices into ``points``).
    comp : (m,) int
        Their component labels.
    bridge_radius, link_radius : float
    quiet_tree : cKDTree or None
        Over the unchanged points with data.
    joinable : (count,) bool, optional
        Components every join must take in one of (default all).

    Returns
    -------
    count, comp : int, (m,) int64
        Relabelled components.
    """
    pts = points[idx]
    pairs = cKDTree(pts).query_pairs(bridge_radius, output_type="ndarray")
    if len(pairs) == 0:
        return int(comp.max()) + 1, comp
    pairs = pairs[comp[pairs[:, 0]] != comp[pairs[:, 1]]]
    if joinable is not None:
        pairs = pairs[joinable[comp[pairs[:, 0]]] | joinable[comp[pairs[:, 1]]]]
    if len(pairs) == 0:
        return int(comp.max()) + 1, comp
    gap = np.linalg.norm(pts[pairs[:, 0]] - pts[pairs[:, 1]], axis=1)
    key = np.sort(comp[pairs], axis=1)
    order = np.lexsort((gap, key[:, 1], key[:, 0]))
    key, pairs = key[order], pairs[order]
    first = np.ones(len(key), dtype=bool)
    first[1:] = (key[1:] != key[:-1]).any(axis=1)
    key, pairs = key[first], pairs[first]
    a, b = pts[pairs[:, 0]], pts[pairs[:, 1]]
    open_gap = np.ones(len(pairs), dtype=bool)
    if quiet_tree is not None:
        for t in (1.0 / 3.0, 0.5, 2.0 / 3.0):
            probe = a + t * (b - a)
            d, _ = quiet_tree.query(probe, distance_upper_bound=link_radius, workers=-1)
            open_gap &= ~np.isfinite(d)
    key = key[open_gap]
    n_comp = int(comp.max()) + 1
    if len(key) == 0:
        return n_comp, comp
    graph = coo_matrix((np.ones(len(key)), (key[:, 0], key[:, 1])), shape=(n_comp, n_comp))
    count, joined = connected_components(graph, directed=False)
    return int(count), joined[comp].astype(np.int64)
