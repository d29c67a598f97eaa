"""Surface normals for point clouds, oriented consistently.

Change detection and point-to-plane ICP need normals; change detection
also needs them to face *outward*, so that "in front of the surface"
means "material added". A scan has no faces, so orientation is
propagated over a neighbour graph and then flipped as a whole so that
most normals point away from the centroid.
"""

from __future__ import annotations

import logging

import numpy as np

from core.points.kdtree import KDTree

logger = logging.getLogger(__name__)

#: Minimum-spanning-tree orientation costs O(n log n) but with a big
#: constant in Open3D (1.6 s at 40k points here), so it runs on at most
#: this many points and the rest copy their nearest oriented neighbour.
ORIENT_MAX_POINTS = 4000


def estimate_normals(points: np.ndarray, *, k: int = 16,
                     viewpoint: np.ndarray | None = None) -> np.ndarray:
    """Unit normals from the ``k`` nearest neighbours, consistently oriented.

    Parameters
    ----------
    points : (n, 3) float
    k : int
        Neighbours used for each local plane fit.
    viewpoint : (3,) float, optional
        Scanner position: when given, every normal is turned to face it
        (the side a scanner sees is the outside). Otherwise orientation is
        propagated across the cloud and the whole field flipped to point
        away from the centroid where most of it can.

    Returns
    -------
    normals : (n, 3) float64
    """
    import open3d as o3d

    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must be (n, 3), got {points.shape}")
    n = len(points)
    if n < 3:
        raise ValueError(f"need at least 3 points for normals, got {n}")
    k = int(min(max(k, 3), n))
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(k))
    normals = np.asarray(pcd.normals, dtype=np.float64).copy()
    if viewpoint is not None:
        toward = np.asarray(viewpoint, dtype=np.float64).reshape(3) - points
        flip = np.einsum("ij,ij->i", normals, toward) < 0
        normals[flip] *= -1
        return normals
    return orient_outward(points, normals, k=k)


def orient_outward(points: np.ndarray, normals: np.ndarray, *, k: int = 16,
                   seed: int = 0) -> np.ndarray:
    """Flip ``normals`` so neighbours agree and the field faces outward.

    Parameters
    ----------
    points, normals : (n, 3) float

    Returns
    -------
    normals : (n, 3) float64, a flipped copy
    """
    import open3d as o3d

    from core.io.files import quiet_open3d

    points = np.asarray(points, dtype=np.float64)
    normals = np.asarray(normals, dtype=np.float64).copy()
    n = len(points)
    rng = np.random.default_rng(seed)
    pick = np.arange(n) if n <= ORIENT_MAX_POINTS else np.sort(
        rng.choice(n, ORIENT_MAX_POINTS, replace=False))
    sub = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points[pick]))
    sub.normals = o3d.utility.Vector3dVector(normals[pick])
    try:
        with quiet_open3d():
            sub.orient_normals_consistent_tangent_plane(int(min(k, len(pick) - 1)))
        oriented = np.asarray(sub.normals, dtype=np.float64)
    except RuntimeError as exc:  # disconnected or degenerate graphs: fall back to radial
        logger.debug("tangent-plane orientation failed (%s); orienting radially", exc)
        oriented = normals[pick]
        oriented[np.einsum("ij,ij->i", oriented, points[pick] - points.mean(axis=0)) < 0] *= -1
    # Every point takes the sign of its nearest oriented sample.
    _, nearest = KDTree(points[pick]).query(points, k=1)
    flip = np.einsum("ij,ij->i", normals, oriented[nearest]) < 0
    normals[flip] *= -1
    # The graph fixes signs only up to one global flip: choose the one
    # where most normals point away from the centroid (outward on any
    # object that is not mostly concave).
    radial = np.einsum("ij,ij->i", normals, points - points.mean(axis=0))
    if np.count_nonzero(radial > 0) < np.count_nonzero(radial < 0):
        normals *= -1
    return normals
