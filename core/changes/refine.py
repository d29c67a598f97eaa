"""The pose refined on the stable part of the scan, so the change itself cannot pull the fit.

After a first detection, the scan points that are neither changed nor near a
change are fitted onto the reference again (point-to-plane ICP with a Tukey
kernel); the detection is then repeated in the refined pose.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

#: Fewer stable points (or correspondences) than this: no refinement.
MIN_STABLE_POINTS = 50
#: The stable-part ICP uses at most this many scan points.
REFINE_MAX_POINTS = 10_000


def stable_points(points: np.ndarray, distance: np.ndarray, changed: np.ndarray, radius: float,
                  tree: cKDTree) -> np.ndarray:
    """Points with data that are neither changed nor within ``radius`` of a change."""
    stable = ~np.isnan(distance) & ~changed
    idx = np.flatnonzero(changed)
    if len(idx):
        near = tree.query_ball_point(points[idx], r=radius, workers=-1, return_sorted=False)
        touched = np.unique(np.concatenate([np.asarray(n, dtype=np.int64) for n in near]))
        stable[touched] = False
    return stable


def refine_on_stable(points: np.ndarray, normals: np.ndarray, ref_points: np.ndarray,
                     ref_normals: np.ndarray, *, max_distance: float, kernel: float,
                     seed: int = 0) -> np.ndarray:
    """Point-to-plane ICP of the stable scan points onto the reference.

    Parameters
    ----------
    points, normals : (n, 3) float
        Stable scan points already in the reference frame.
    ref_points, ref_normals : (m, 3) float
    max_distance : float
        Pairs farther apart are not the same surface.
    kernel : float
        Tukey width: residuals beyond it carry no weight.

    Returns
    -------
    step : (4, 4) float64
        The correction to apply after the current pose (identity when there
        are too few stable points to trust a fit).
    """
    import open3d as o3d

    if len(points) < MIN_STABLE_POINTS:
        return np.eye(4)
    if len(points) > REFINE_MAX_POINTS:
        keep = np.random.default_rng(seed).choice(len(points), REFINE_MAX_POINTS, replace=False)
        points, normals = points[keep], normals[keep]
    reg = o3d.pipelines.registration
    source = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    source.normals = o3d.utility.Vector3dVector(normals)
    target = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(ref_points))
    target.normals = o3d.utility.Vector3dVector(ref_normals)
    result = reg.registration_icp(
        source, target, float(max_distance), np.eye(4),
        reg.TransformationEstimationPointToPlane(reg.TukeyLoss(k=float(kernel))),
        reg.ICPConvergenceCriteria(relative_fitness=1e-8, relative_rmse=1e-8, max_iteration=30))
    if len(result.correspondence_set) < MIN_STABLE_POINTS:
        return np.eye(4)
    return np.asarray(result.transformation, dtype=np.float64)


def largest_motion(step: np.ndarray, points: np.ndarray) -> float:
    """Largest displacement ``step`` (4, 4) gives any of ``points`` (n, 3)."""
    moved = points @ step[:3, :3].T + step[:3, 3] - points
    return float(np.sqrt(np.max(np.einsum("ij,ij->i", moved, moved))))
