"""Robust point-to-plane ICP, coarse to fine, and the scores that compare poses.

Vectorised numpy ICP (many poses stepped together) and Open3D's voxel grid
and normals behind typed helpers: :mod:`core.registration.align` calls these with
distances derived from the data's own scale; :mod:`core.registration.polish` reuses the
kernel and the SE(3) step.
"""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from core.points.kdtree import KDTree
from core.registration.pairs import Matcher

if TYPE_CHECKING:
    import open3d as o3d  # imported where used: ~0.6 s in a fresh process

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


@contextlib.contextmanager
def open3d_errors_only() -> Iterator[None]:
    """Silence Open3D's warnings (printed from C++ on stdout) while the body runs.

    Only the verbosity level changes: unlike redirecting ``sys.stdout`` this
    is safe while other threads print.
    """
    import open3d as o3d

    previous = o3d.utility.get_verbosity_level()
    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    try:
        yield
    finally:
        o3d.utility.set_verbosity_level(previous)


def to_o3d(points: np.ndarray, normals: np.ndarray | None = None) -> o3d.geometry.PointCloud:
    """An ``open3d.geometry.PointCloud`` from ``(n, 3)`` points and normals."""
    import open3d as o3d

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, dtype=np.float64)))
    if normals is not None:
        pcd.normals = o3d.utility.Vector3dVector(np.asarray(normals, dtype=np.float64))
    return pcd


def downsample(points: np.ndarray, normals: np.ndarray | None, voxel: float,
               *, normal_k: int = 20, estimate: bool = True,
               gridded: bool = False) -> o3d.geometry.PointCloud:
    """Voxel-grid downsample and make sure every point has a normal.

    Parameters
    ----------
    points : (n, 3) float
    normals : (n, 3) float or None
        Kept (averaged per voxel) when given; estimated otherwise.
    voxel : float
        Voxel edge length in data units.
    estimate : bool
        Estimate missing normals (False leaves a cloud without normals as it is).
    gridded : bool
        The points are already on this grid: only the normals are seen to.

    Returns
    -------
    open3d.geometry.PointCloud
    """
    import open3d as o3d

    pcd = to_o3d(points, normals)
    if not gridded:
        pcd = pcd.voxel_down_sample(float(voxel))
    if pcd.has_normals():
        pcd.normalize_normals()
    elif estimate:
        pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2.5 * voxel, max_nn=normal_k))
    return pcd


def grid(points: np.ndarray, normals: np.ndarray | None,
         voxel: float) -> tuple[np.ndarray, np.ndarray | None]:
    """Voxel centroids of ``(n, 3)`` points (and mean normals when given), as arrays.

    The finest grid is made once from the full cloud and every coarser one
    from it: binning a few tens of thousands of centroids instead of the
    whole scan again.
    """
    pcd = to_o3d(points, normals).voxel_down_sample(float(voxel))
    out_normals = np.asarray(pcd.normals, dtype=np.float64) if pcd.has_normals() else None
    return np.asarray(pcd.points, dtype=np.float64), out_normals


@dataclass(frozen=True)
class Level:
    """One resolution of a cloud: voxel-downsampled points, normals, a kd-tree.

    Attributes
    ----------
    points, normals : (m, 3) float64
        Voxel centroids and their normals (empty normals when not estimated).
    tree : KDTree
        Over ``points``.
    pcd : open3d.geometry.PointCloud
        The same points, for Open3D's feature matching.
    sample : (k, 3) float64
        At most ``limit`` of ``points``, a seeded random subset.
    sample_normals : (k, 3) float64 or None
        Their normals (None when the level has none).
    matcher : Matcher
        Pairs query points with ``points`` by position and normal (:mod:`core.registration.pairs`).
    """

    points: np.ndarray
    normals: np.ndarray
    tree: KDTree
    pcd: o3d.geometry.PointCloud  # the same points, for FPFH
    #: At most ``limit`` of ``points``: what a source sends through ICP.
    sample: np.ndarray
    sample_normals: np.ndarray | None
    matcher: Matcher

    @classmethod
    def of(cls, points: np.ndarray, normals: np.ndarray | None, voxel: float, *,
           limit: int, seed: int, need_normals: bool = True, gridded: bool = False) -> Level:
        pcd = downsample(points, normals, voxel, estimate=need_normals, gridded=gridded)
        pts = np.asarray(pcd.points, dtype=np.float64)
        nrm = np.asarray(pcd.normals, dtype=np.float64).reshape(-1, 3)
        pick = np.arange(len(pts))
        if len(pts) > limit:
            # A random subset of the moving cloud constrains a rigid pose as well
            # as all of it (the target keeps every point for correspondences).
            rng = np.random.default_rng(seed)
            pick = np.sort(rng.choice(len(pts), limit, replace=False))
        tree = KDTree(pts)
        return cls(points=pts, normals=nrm, tree=tree, pcd=pcd, sample=pts[pick],
                   sample_normals=nrm[pick] if len(nrm) == len(pts) else None,
                   matcher=Matcher(pts, nrm, tree))


def robust_icp(source_points: np.ndarray, target_points: np.ndarray, target_normals: np.ndarray,
               inits: np.ndarray, stages: Sequence[IcpStage], *,
               target_tree: KDTree | None = None, source_normals: np.ndarray | None = None,
               matcher: Matcher | None = None) -> np.ndarray:
    """Point-to-plane ICP with a Tukey kernel, for many starting poses at once.

    All poses are stepped together, so one kd-tree query per iteration
    serves every candidate (the coarse search refines 25 poses this way
    in about the time Open3D needs for two).

    Parameters
    ----------
    source_points : (n, 3) float
    target_points, target_normals : (m, 3) float
        Target surface samples and their unit normals (sign irrelevant
        unless ``source_normals`` are given).
    inits : (k, 4, 4) or (4, 4) float
        Starting poses of the source in the target's frame.
    stages : sequence of IcpStage
        Correspondences beyond ``max_distance`` are dropped; residuals are
        weighted by Tukey's biweight of width ``kernel_scale``.
    target_tree : KDTree, optional
        A tree over ``target_points`` to reuse.
    source_normals : (n, 3) float, optional
        Outward unit normals of the source points, with the target's normals
        outward too: each point is paired with its nearest target point that
        faces the same way (:class:`core.registration.pairs.Matcher`), never
        with the other face of a thin wall.
    matcher : Matcher, optional
        Over the target points and normals, to reuse.

    Returns
    -------
    transforms : (k, 4, 4) float64, or (4, 4) when ``inits`` was one pose
    """
    single = np.ndim(inits) == 2
    poses = np.array(inits, dtype=np.float64).reshape(-1, 4, 4)
    src = np.asarray(source_points, dtype=np.float64)
    tgt = np.asarray(target_points, dtype=np.float64)
    nrm = np.asarray(target_normals, dtype=np.float64)
    tree = target_tree if target_tree is not None else KDTree(tgt)
    src_nrm = None if source_normals is None else np.asarray(source_normals, dtype=np.float64)
    if src_nrm is not None and matcher is None:
        matcher = Matcher(tgt, nrm, tree)
    k, n = len(poses), len(src)
    active = np.ones(k, dtype=bool)
    for stage in stages:
        active[:] = True
        for _ in range(int(stage.iterations)):
            idx_active = np.flatnonzero(active)
            if idx_active.size == 0:
                break
            rot, trans = poses[idx_active, :3, :3], poses[idx_active, :3, 3]
            moved = np.matmul(src, rot.transpose(0, 2, 1)) + trans[:, None, :]  # (k, n, 3)
            if src_nrm is None or matcher is None:
                dist, nearest = tree.query(moved.reshape(-1, 3), k=1,
                                           distance_upper_bound=float(stage.max_distance))
            else:
                turned = np.matmul(src_nrm, rot.transpose(0, 2, 1)).reshape(-1, 3)
                dist, nearest = matcher.nearest(moved.reshape(-1, 3), turned, float(stage.max_distance))
            valid = np.isfinite(dist).reshape(len(idx_active), n)
            nearest = np.where(np.isfinite(dist), nearest, 0).reshape(len(idx_active), n)
            q, qn = tgt[nearest], nrm[nearest]
            residual = ((moved - q) * qn).sum(axis=2)
            weight = tukey(residual, float(stage.kernel_scale)) * valid
            # Linearised point-to-plane step: r + (x × n)·ω + n·τ = 0, weighted.
            jac = np.concatenate([np.cross(moved, qn), qn], axis=2)  # (k, n, 6)
            wj = jac * weight[..., None]
            hessian = np.matmul(wj.transpose(0, 2, 1), jac)  # (k, 6, 6)
            gradient = np.matmul(wj.transpose(0, 2, 1), residual[..., None])[..., 0]
            enough = np.count_nonzero(weight > 0, axis=1) >= 6
            # A little damping keeps a degenerate (planar, few-pair) system solvable.
            damping = 1e-9 * np.trace(hessian, axis1=1, axis2=2)[:, None, None] + 1e-30
            step = -np.linalg.solve(hessian + damping * np.eye(6), gradient[..., None])[..., 0]
            step[~enough] = 0.0
            delta = se3_exp(step)
            poses[idx_active] = delta @ poses[idx_active]
            # Converged: steps far below the stage's resolution.
            small = (np.linalg.norm(step[:, :3], axis=1) < 1e-4) & (
                np.linalg.norm(step[:, 3:], axis=1) < 1e-3 * stage.max_distance)
            active[idx_active[small | ~enough]] = False
    return poses[0] if single else poses


def tukey(residual: np.ndarray, scale: float) -> np.ndarray:
    """Tukey's biweight: (1 - (r/c)^2)^2 inside ``|r| < c``, 0 outside."""
    u = (residual / scale) ** 2
    return np.where(u < 1.0, (1.0 - u) ** 2, 0.0)


def se3_exp(step: np.ndarray) -> np.ndarray:
    """(k, 6) [rotation vector, translation] -> (k, 4, 4) rigid transforms (Rodrigues)."""
    omega, tau = step[:, :3], step[:, 3:]
    angle = np.linalg.norm(omega, axis=1)
    axis = omega / np.maximum(angle, 1e-300)[:, None]
    kx = np.zeros((len(step), 3, 3))
    kx[:, 0, 1], kx[:, 0, 2], kx[:, 1, 2] = -axis[:, 2], axis[:, 1], -axis[:, 0]
    kx -= kx.transpose(0, 2, 1)
    sin, cos = np.sin(angle)[:, None, None], np.cos(angle)[:, None, None]
    out = np.tile(np.eye(4), (len(step), 1, 1))
    out[:, :3, :3] = np.eye(3) + sin * kx + (1.0 - cos) * (kx @ kx)
    out[:, :3, 3] = tau
    return out


@dataclass(frozen=True)
class PoseScore:
    """How well a pose lays the source onto the target.

    Attributes
    ----------
    score : float
        Mean over all source points of Tukey's biweight of the
        point-to-plane residual (width ``tau / 2``; 0 for points with no
        target point within ``tau``): rewards overlap and closeness, and
        unlike point-to-point distance does not grow with sample spacing.
    fitness : float
        Fraction of source points with a target point within ``tau``.
    rmse : float
        Root mean square point-to-plane residual of those inliers.
    """

    score: float
    fitness: float
    rmse: float


def score_pose(source_points: np.ndarray, target_tree: KDTree, target_normals: np.ndarray,
               transform: np.ndarray, tau: float, *, source_normals: np.ndarray | None = None,
               matcher: Matcher | None = None) -> PoseScore:
    """Score ``transform`` on ``(n, 3)`` source points against a target kd-tree and its normals.

    With ``source_normals`` (outward, as the target's) and a ``matcher`` over
    the target, a source point counts only when paired with a target point
    facing its way: a pose that lays a face onto the other face of a wall,
    or a part upside down onto itself, scores the pairs it really has.
    """
    moved = source_points @ transform[:3, :3].T + transform[:3, 3]
    dist, nearest = _pairs(moved, target_tree, transform, tau, source_normals, matcher)
    inlier = np.isfinite(dist)
    if not inlier.any():
        return PoseScore(0.0, 0.0, float("inf"))
    idx = nearest[inlier]
    residual = np.abs(((moved[inlier] - target_tree.data[idx]) * target_normals[idx]).sum(axis=1))
    weight = tukey(residual, 0.5 * tau)
    return PoseScore(score=float(weight.sum() / len(source_points)), fitness=float(inlier.mean()),
                     rmse=float(np.sqrt(np.mean(residual**2))))


def residual_sigma(source_points: np.ndarray, target_tree: KDTree, target_normals: np.ndarray,
                   transform: np.ndarray, window: float, *, source_normals: np.ndarray | None = None,
                   matcher: Matcher | None = None) -> float:
    """Robust standard deviation of the point-to-plane residuals at a pose.

    Parameters
    ----------
    source_points : (n, 3) float
    target_tree : KDTree
        Over the target points; ``target_normals`` (m, 3) are theirs.
    transform : (4, 4) float
    window : float
        Only source points with a target point this close count (data units).
    source_normals, matcher : as for :func:`score_pose`.

    Returns
    -------
    sigma : float
        1.4826 times the median absolute residual (the normal
        distribution's sigma, robust to the few points off the overlap);
        ``inf`` when no point is within ``window``.
    """
    moved = source_points @ transform[:3, :3].T + transform[:3, 3]
    dist, nearest = _pairs(moved, target_tree, transform, window, source_normals, matcher)
    inlier = np.isfinite(dist)
    if not inlier.any():
        return float("inf")
    idx = nearest[inlier]
    residual = ((moved[inlier] - target_tree.data[idx]) * target_normals[idx]).sum(axis=1)
    return float(1.4826 * np.median(np.abs(residual)))


def _pairs(moved: np.ndarray, tree: KDTree, transform: np.ndarray, reach: float,
           source_normals: np.ndarray | None, matcher: Matcher | None) -> tuple[np.ndarray, np.ndarray]:
    """Nearest (compatible, when normals are given) target point of each moved source point."""
    if source_normals is None or matcher is None:
        return tree.query(moved, k=1, distance_upper_bound=reach)
    return matcher.nearest(moved, source_normals @ transform[:3, :3].T, reach)


def rotation_angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    """Angle of the rotation taking ``a[:3, :3]`` to ``b[:3, :3]``, in degrees."""
    relative = np.asarray(a)[:3, :3].T @ np.asarray(b)[:3, :3]
    cos = np.clip((np.trace(relative) - 1.0) / 2.0, -1.0, 1.0)
    return float(np.degrees(np.arccos(cos)))
