"""Correspondences that respect which way the surfaces face.

Two sides of a thin wall (a bracket's upright, a channel's flange) lie a
wall's thickness apart and face opposite ways. Nearest-point pairing sees
only the distance, so a scan whose pose is off by about the thickness
pairs one face with the *other* face of the wall and ICP settles there:
the pose slides along the part by the wall's thickness, or a plate
flipped over fits its top onto its bottom. A scan from the station and a
sampled model both carry outward normals, and an outward normal tells the
two faces apart at once: a point of the scan and its partner on the same
surface face the same way, a point and the wall's other face opposite
ways. That is the normal-compatibility test of the ICP literature
(Rusinkiewicz and Levoy, "Efficient variants of the ICP algorithm", 2001:
rejecting pairs whose normals disagree), applied here to the search
itself: each source point is paired with its nearest *compatible* target
point, not merely rejected when its nearest one faces away, so the right
face pulls even when the wrong one is nearer.

Normals that were estimated without orientation (a cloud read without
normals) have an arbitrary sign per patch; then the test cannot be used
and the pairing is by distance alone (:func:`normals_oriented` decides).
"""

from __future__ import annotations

import logging
from typing import TYPE_CHECKING

import numpy as np

from core.points.kdtree import KDTree

if TYPE_CHECKING:
    import open3d as o3d  # imported where used: ~0.6 s in a fresh process

logger = logging.getLogger(__name__)

#: Two normals are of the same surface only when their cosine is at least
#: this (60°). Noise tilts a scan's normals by a few degrees, a voxel that
#: straddles an edge averages two faces (45° off each at a right-angled
#: edge), and the coarse search starts up to a few tens of degrees off the
#: final rotation: all pass. The other face of a wall (cosine -1) and a
#: face at right angles (0), which a nearest-point search would happily
#: pair, do not.
COMPATIBLE_COSINE = 0.5
#: In the search for the nearest compatible point, a normal counts as a
#: position this many search radii long: points are compared by
#: ``|Δp|² + (w r)² |Δn|²``. At 1.5, a point of the right face anywhere
#: within the radius ``r`` (normal within 30°) is nearer than any point
#: whose normal fails :data:`COMPATIBLE_COSINE`, even one at distance 0.
NORMAL_WEIGHT = 1.5
#: A cloud's normals are consistently oriented when at most this share of
#: neighbouring points' normals point against each other (cosine below
#: ``-COMPATIBLE_COSINE``). Oriented normals oppose only across walls thinner
#: than the neighbour gap (a few per cent at most); normals of arbitrary
#: sign oppose for about half the pairs.
MAX_OPPOSED_SHARE = 0.15
#: Points the orientation test looks at (a random subset) and neighbours of each.
ORIENTATION_POINTS = 2000
ORIENTATION_NEIGHBOURS = 6


def normals_oriented(points: np.ndarray, normals: np.ndarray | None, *, seed: int = 0) -> bool:
    """Whether ``(n, 3)`` unit ``normals`` of ``points`` share one orientation (see :data:`MAX_OPPOSED_SHARE`)."""
    if normals is None or len(normals) != len(points) or len(points) < ORIENTATION_NEIGHBOURS + 1:
        return False
    rng = np.random.default_rng(seed)
    pick = rng.choice(len(points), size=min(ORIENTATION_POINTS, len(points)), replace=False)
    tree = KDTree(points)
    _, near = tree.query(points[pick], k=ORIENTATION_NEIGHBOURS + 1)
    near = near[:, 1:]
    cos = np.einsum("ij,ikj->ik", normals[pick], normals[np.minimum(near, len(points) - 1)])
    opposed = float(np.mean(cos < -COMPATIBLE_COSINE))
    logger.debug("normals: %.1f%% of neighbour pairs opposed", 100 * opposed)
    return opposed <= MAX_OPPOSED_SHARE


class Matcher:
    """Nearest target point to each query point whose normal agrees with the query's.

    Parameters
    ----------
    points, normals : (m, 3) float
        Target points and their unit outward normals.
    tree : KDTree, optional
        Over ``points``, to reuse.

    Notes
    -----
    One 3-D query finds every point's nearest target point; only the points
    whose nearest one faces away (a small share near the right pose) are
    searched again, in the 6-D space of position and weighted normal
    (:data:`NORMAL_WEIGHT`), whose tree is built once per search radius.
    """

    def __init__(self, points: np.ndarray, normals: np.ndarray, tree: KDTree | None = None) -> None:
        self.points = np.asarray(points, dtype=np.float64)
        self.normals = np.asarray(normals, dtype=np.float64)
        self.tree = tree if tree is not None else KDTree(self.points)
        self._by_weight: dict[float, o3d.core.nns.NearestNeighborSearch] = {}

    def nearest(self, query: np.ndarray, query_normals: np.ndarray | None,
                max_distance: float) -> tuple[np.ndarray, np.ndarray]:
        """Nearest compatible target point of each ``(n, 3)`` query point within ``max_distance``.

        Parameters
        ----------
        query : (n, 3) float
        query_normals : (n, 3) float or None
            The query points' unit normals in the target's frame; None pairs
            by distance alone.
        max_distance : float

        Returns
        -------
        distance : (n,) float64
            To the paired point; ``inf`` where there is none.
        index : (n,) int64
            Into the target points; ``m`` where there is none.
        """
        distance, index = self.tree.query(query, k=1, distance_upper_bound=float(max_distance))
        if query_normals is None:
            return distance, index
        m = len(self.points)
        found = np.flatnonzero(index < m)
        cos = np.einsum("ij,ij->i", self.normals[index[found]], query_normals[found])
        wrong = found[cos < COMPATIBLE_COSINE]
        distance[wrong], index[wrong] = np.inf, m
        # Points whose nearest target point faces away may have a compatible one
        # farther off (the other face of the wall, a fillet's far side), and
        # points with none in reach of a plain search have none here either.
        if wrong.size:
            d_again, i_again = self._search6(query[wrong], query_normals[wrong], float(max_distance))
            distance[wrong], index[wrong] = d_again, i_again
        return distance, index

    def _search6(self, query: np.ndarray, query_normals: np.ndarray,
                 max_distance: float) -> tuple[np.ndarray, np.ndarray]:
        import open3d as o3d

        weight = NORMAL_WEIGHT * max_distance
        search = self._by_weight.get(weight)
        if search is None:
            search = o3d.core.nns.NearestNeighborSearch(
                _tensor(np.hstack([self.points, weight * self.normals])))
            if not search.knn_index():
                raise RuntimeError(f"could not build a kd-tree over {len(self.points)} points")
            self._by_weight[weight] = search
        found, _ = search.knn_search(_tensor(np.hstack([query, weight * query_normals])), 1)
        index = found.numpy()[:, 0].astype(np.int64)
        distance = np.linalg.norm(query - self.points[index], axis=1)
        cos = np.einsum("ij,ij->i", self.normals[index], query_normals)
        bad = (distance > max_distance) | (cos < COMPATIBLE_COSINE)
        distance[bad], index[bad] = np.inf, len(self.points)
        return distance, index


def rotated_normals(normals: np.ndarray | None, rotation: np.ndarray) -> np.ndarray | None:
    """``(n, 3)`` normals turned by a ``(3, 3)`` rotation (None stays None)."""
    return None if normals is None else normals @ np.asarray(rotation).T


def _tensor(points: np.ndarray) -> o3d.core.Tensor:
    import open3d as o3d

    return o3d.core.Tensor(np.ascontiguousarray(points, dtype=np.float64), o3d.core.float64,
                           o3d.core.Device("CPU:0"))
