"""Robust point-to-plane ICP, coarse to fine, and the scores that compare poses.

Thin, typed wrappers over Open3D's ICP: the core of :mod:`core.registration`
calls these with distances derived from the data's own scale.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class IcpStage:
    """One stage of a coarse-to-fine schedule.

    Attributes
    ----------
    max_distance : float
        Correspondences farther apart than this are ignored (data units).
    kernel_scale : float
        Tukey kernel width: residuals beyond it get zero weight, so a
        carved region or an area only one scan saw cannot pull the pose.
    iterations : int
    """

    max_distance: float
    kernel_scale: float
    iterations: int


def to_o3d(points: np.ndarray, normals: np.ndarray | None = None):
    """An ``open3d.geometry.PointCloud`` from ``(n, 3)`` points and normals."""
    import open3d as o3d

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, dtype=np.float64)))
    if normals is not None:
        pcd.normals = o3d.utility.Vector3dVector(np.asarray(normals, dtype=np.float64))
    return pcd


def downsample(points: np.ndarray, normals: np.ndarray | None, voxel: float,
               *, normal_k: int = 20):
    """Voxel-grid downsample and make sure every point has a normal.

    Parameters
    ----------
    points : (n, 3) float
    normals : (n, 3) float or None
        Kept (averaged per voxel) when given; estimated otherwise.
    voxel : float
        Voxel edge length in data units.

    Returns
    -------
    open3d.geometry.PointCloud
    """
    import open3d as o3d

    pcd = to_o3d(points, normals).voxel_down_sample(float(voxel))
    if not pcd.has_normals() or len(pcd.normals) != len(pcd.points):
        pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2.5 * voxel, max_nn=normal_k))
    else:
        pcd.normalize_normals()
    return pcd


def robust_icp(source, target, init: np.ndarray, stages: Sequence[IcpStage]) -> np.ndarray:
    """Point-to-plane ICP with a Tukey kernel through ``stages``.

    Parameters
    ----------
    source, target : open3d.geometry.PointCloud
        ``target`` must have normals.
    init : (4, 4) float
        Starting pose of ``source`` in ``target``'s frame.

    Returns
    -------
    transform : (4, 4) float64
    """
    import open3d as o3d

    reg = o3d.pipelines.registration
    transform = np.asarray(init, dtype=np.float64)
    for stage in stages:
        loss = reg.TukeyLoss(k=float(stage.kernel_scale))
        result = reg.registration_icp(
            source, target, float(stage.max_distance), transform,
            reg.TransformationEstimationPointToPlane(loss),
            reg.ICPConvergenceCriteria(relative_fitness=1e-7, relative_rmse=1e-7,
                                       max_iteration=int(stage.iterations)))
        if len(result.correspondence_set) < 3:
            # Too few pairs at this distance: the previous pose is all we have.
            break
        transform = np.asarray(result.transformation, dtype=np.float64)
    return transform


@dataclass(frozen=True)
class PoseScore:
    """How well a pose lays the source onto the target.

    Attributes
    ----------
    score : float
        Mean Tukey biweight ``(1 - (d/tau)^2)^2`` over all source points
        (0 beyond ``tau``): rewards both overlap and closeness.
    fitness : float
        Fraction of source points within ``tau`` of the target.
    rmse : float
        Root mean square distance of those inliers.
    """

    score: float
    fitness: float
    rmse: float


def score_pose(source_points: np.ndarray, target_tree: cKDTree, transform: np.ndarray,
               tau: float) -> PoseScore:
    """Score ``transform`` on ``(n, 3)`` source points against a target kd-tree."""
    moved = source_points @ transform[:3, :3].T + transform[:3, 3]
    dist, _ = target_tree.query(moved, k=1, distance_upper_bound=tau, workers=-1)
    inlier = np.isfinite(dist)
    if not inlier.any():
        return PoseScore(0.0, 0.0, float("inf"))
    d = dist[inlier]
    weight = (1.0 - (d / tau) ** 2) ** 2
    n = len(source_points)
    return PoseScore(score=float(weight.sum() / n), fitness=float(inlier.mean()),
                     rmse=float(np.sqrt(np.mean(d**2))))


def rotation_angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    """Angle of the rotation taking ``a[:3, :3]`` to ``b[:3, :3]``, in degrees."""
    relative = np.asarray(a)[:3, :3].T @ np.asarray(b)[:3, :3]
    cos = np.clip((np.trace(relative) - 1.0) / 2.0, -1.0, 1.0)
    return float(np.degrees(np.arccos(cos)))
