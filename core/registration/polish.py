"""The last registration step: robust point-to-plane ICP at full resolution, on the mutual overlap.

Why a separate stage. The coarse-to-fine ICP of :mod:`core.registration.align`
runs on voxel centroids. A centroid's tangent plane stands in for the
surface up to half a voxel away, and on a curved surface that plane lies
outside it by ``d² / 2R`` (``d`` the sideways offset, ``R`` the radius of
curvature): always the same sign, so on a partial overlap it shifts the
pose by a fraction of a voxel. Open3D's documented pipeline, which ends
with point-to-plane ICP on the full clouds, had the better median
translation on every benchmark case because of that.

Here the source's raw points are matched to the target's raw points
(spacing, not voxel, apart, so the plane error shrinks by the square of
the ratio). Each target point's normal is that of its fine-grid voxel:
fitted over a few noise widths, so the noise does not tilt it, which is
what spoiled a plain full-resolution polish with per-point normals on the
simulated parts. Correspondences are kept only on the *mutual* overlap:

- the nearest target point is within ``max_distance`` (the final inlier
  distance), and
- it lies at most ``side_limit`` (a fine voxel) *sideways* of the source
  point: farther means the source point hangs over the target's border or
  a hole in it, where the nearest point is an edge point and its plane
  says nothing about this one;
- with outward normals on both sides, the two face the same way
  (:data:`core.registration.pairs.COMPATIBLE_COSINE`): near a wall thinner
  than ``max_distance`` the nearest point may be on its other face. Such a
  pair is dropped, not searched again as in the coarse-to-fine ICP
  (:class:`core.registration.pairs.Matcher`): the polish starts within a
  fine voxel of the pose, where the right face is the nearest one wherever
  the target saw it.

Residuals are weighted with Tukey's biweight at 4.685 robust sigmas (the
usual 95 %-efficiency tuning), the sigma re-measured every iteration, so
a carved region or an area one scan missed still counts as outliers.

The result is only taken when it is better by a measure that does not
need the truth (:func:`polish`): the mean biweight of all source samples
at a fixed width, the objective a redescending M-estimator maximises, and
when it moves no source point by more than a fine voxel (the fine stage is
good to within its voxel; a bigger move is sliding, not refining).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from core.points.kdtree import KDTree
from core.registration.icp import se3_exp, tukey
from core.registration.pairs import COMPATIBLE_COSINE

logger = logging.getLogger(__name__)

#: Tukey's biweight width in robust sigmas (95 % efficiency on Gaussian residuals).
TUKEY_SIGMAS = 4.685
#: Correspondence searches at most; each is followed by ``STEPS_PER_SEARCH``
#: Gauss-Newton steps on the same pairs. More steps per search did not
#: converge faster (measured): what is left after the fine stage is sliding
#: along the surface, which only new pairs resolve.
MAX_SEARCHES = 10
STEPS_PER_SEARCH = 1
#: Acceleration (:func:`_geometric_tail`) only for steps this well aligned...
ACCELERATE_COSINE = 0.95
#: ...and shrinking at least this fast (a jump of at most 4 more steps).
ACCELERATE_MAX_RATIO = 0.8
#: Converged when a search round moves no point by more than this fraction of ``side_limit``.
CONVERGED_FRACTION = 5e-3
#: Fewest kept correspondences for a rigid pose to be worth fitting.
MIN_PAIRS = 30


@dataclass(frozen=True)
class Polish:
    """Outcome of :func:`polish`.

    Attributes
    ----------
    transform : (4, 4) float64
        The polished pose, or the starting pose when it was not accepted.
    accepted : bool
    score_before, score_after : float
        Mean biweight (fixed width) of the source samples at the start and
        at the polished pose; higher is better.
    pairs : int
        Correspondences on the mutual overlap at the polished pose.
    searches : int
        Correspondence searches run.
    """

    transform: np.ndarray
    accepted: bool
    score_before: float
    score_after: float
    pairs: int
    searches: int


@dataclass(frozen=True)
class _Pairs:
    """Source points on the mutual overlap and the target points and normals they are matched to."""

    source: np.ndarray  # (p,) indices into the source points
    target: np.ndarray  # (p, 3)
    normals: np.ndarray  # (p, 3)
    residual: np.ndarray  # (p,) at the pose they were found at


class SiteNormals:
    """Normals of target points taken from their nearest *site* (a fine-grid centroid), on demand.

    Only the target points some source point is matched to need a normal:
    a few tens of thousands, where looking up every raw target point (the
    whole scan) cost more than the polish's own searches.

    Parameters
    ----------
    points : (m, 3) float
        The raw target points the normals are for.
    sites : KDTree
        Over the sites; ``site_normals`` (s, 3) are their unit normals.
    """

    def __init__(self, points: np.ndarray, sites: KDTree, site_normals: np.ndarray) -> None:
        self.points, self.sites = points, sites
        self.site_normals = np.asarray(site_normals, dtype=np.float64)
        self.known = np.zeros(len(points), dtype=bool)
        self.normals = np.zeros((len(points), 3))

    def __getitem__(self, index: np.ndarray) -> np.ndarray:
        missing = np.unique(index[~self.known[index]])
        if missing.size:
            _, site = self.sites.query(self.points[missing], k=1)
            self.normals[missing] = self.site_normals[site]
            self.known[missing] = True
        return self.normals[index]


def _pairs(source: np.ndarray, pose: np.ndarray, tree: KDTree, normals: np.ndarray | SiteNormals,
           max_distance: float, side_limit: float, source_normals: np.ndarray | None = None) -> _Pairs:
    moved = source @ pose[:3, :3].T + pose[:3, 3]
    dist, nearest = tree.query(moved, k=1, distance_upper_bound=max_distance)
    found = np.flatnonzero(np.isfinite(dist))
    nearest = nearest[found]
    target = tree.data[nearest]
    offset = moved[found] - target
    nrm = normals[nearest]
    residual = np.einsum("ij,ij->i", offset, nrm)
    sideways = offset - residual[:, None] * nrm
    keep = np.einsum("ij,ij->i", sideways, sideways) <= side_limit**2
    if source_normals is not None:
        facing = np.einsum("ij,ij->i", source_normals[found] @ pose[:3, :3].T, nrm)
        keep &= facing >= COMPATIBLE_COSINE
    return _Pairs(found[keep], target[keep], nrm[keep], residual[keep])


def _robust_sigma(residual: np.ndarray) -> float:
    return float(1.4826 * np.median(np.abs(residual))) if len(residual) else 0.0


def _score(pairs: _Pairs, count: int, width: float) -> float:
    return float(tukey(pairs.residual, width).sum() / max(count, 1))


def _max_displacement(corners: np.ndarray, before: np.ndarray, after: np.ndarray) -> float:
    """Farthest any point in the box with these ``(8, 3)`` corners moves between two poses.

    The displacement ``|(R2 - R1) x + t2 - t1|`` is convex in ``x``, so its
    maximum over the box is at a corner.
    """
    delta = corners @ (after[:3, :3] - before[:3, :3]).T + (after[:3, 3] - before[:3, 3])
    return float(np.sqrt(np.einsum("ij,ij->i", delta, delta).max()))


def _increment(before: np.ndarray, after: np.ndarray) -> np.ndarray:
    """The small step ``[rotation vector, translation]`` (6,) with ``after = exp(step) @ before``."""
    relative = after @ np.linalg.inv(before)
    skew = 0.5 * (relative[:3, :3] - relative[:3, :3].T)  # sin(angle) * axis: exact enough when small
    return np.array([skew[2, 1], skew[0, 2], skew[1, 0], *relative[:3, 3]])


def _geometric_tail(last: np.ndarray | None, increment: np.ndarray, lever: float) -> np.ndarray | None:
    """Besl and McKay's ICP acceleration: where successive steps shrink along one line, jump ahead.

    ICP creeps along directions the surfaces barely constrain (sliding),
    its steps shrinking by a near-constant ratio ``q``; their remaining sum
    is ``increment * q / (1 - q)``. Taken only when the last two steps point
    the same way (cosine above ``ACCELERATE_COSINE``, rotations weighted by
    the cloud's size so both parts are lengths) and ``q`` is at most
    ``ACCELERATE_MAX_RATIO``.
    """
    if last is None:
        return None
    weight = np.array([lever] * 3 + [1.0] * 3)
    a, b = last * weight, increment * weight
    na, nb = float(np.linalg.norm(a)), float(np.linalg.norm(b))
    if not (na > 0 and nb > 0) or float(a @ b) / (na * nb) < ACCELERATE_COSINE:
        return None
    ratio = nb / na
    if ratio > ACCELERATE_MAX_RATIO:
        return None
    return increment * ratio / (1.0 - ratio)


def _gauss_newton(source: np.ndarray, pairs: _Pairs, pose: np.ndarray, max_distance: float,
                  steps: int) -> np.ndarray:
    """``steps`` robust point-to-plane steps from ``pose`` on fixed pairs (as :func:`core.registration.icp.robust_icp`)."""
    points = source[pairs.source]
    for _ in range(steps):
        moved = points @ pose[:3, :3].T + pose[:3, 3]
        residual = np.einsum("ij,ij->i", moved - pairs.target, pairs.normals)
        kernel = min(TUKEY_SIGMAS * _robust_sigma(residual), max_distance)
        weight = tukey(residual, kernel) if kernel > 0 else np.zeros_like(residual)
        if np.count_nonzero(weight) < MIN_PAIRS:
            break
        jac = np.concatenate([np.cross(moved, pairs.normals), pairs.normals], axis=1)
        wj = jac * weight[:, None]
        hessian = wj.T @ jac
        damping = 1e-9 * np.trace(hessian) + 1e-30
        step = -np.linalg.solve(hessian + damping * np.eye(6), wj.T @ residual)
        pose = se3_exp(step[None])[0] @ pose
    return pose


def polish(source_points: np.ndarray, target_points: np.ndarray,
           target_normals: np.ndarray | SiteNormals, pose: np.ndarray, *, max_distance: float, side_limit: float,
           target_tree: KDTree | None = None, source_normals: np.ndarray | None = None) -> Polish:
    """Refine ``pose`` with robust point-to-plane ICP on full-resolution points.

    Parameters
    ----------
    source_points : (n, 3) float
        Raw source points (or a random subset of them).
    target_points : (m, 3) float
        Raw target points.
    target_normals : (m, 3) float or SiteNormals
        Their unit normals, fitted at the fine-grid scale (or looked up there on demand).
    pose : (4, 4) float
        Source -> target, from the fine stage.
    max_distance : float
        Farthest nearest target point a source point may have (data units).
    side_limit : float
        Farthest a matched target point may lie sideways of the source point's
        projection onto its plane; also the farthest any source point may move.
    target_tree : KDTree, optional
        Over ``target_points``.
    source_normals : (n, 3) float, optional
        Outward unit normals of the source points, the target's outward too:
        pairs whose normals disagree are dropped (see the module docstring).

    Returns
    -------
    Polish
    """
    src = np.asarray(source_points, dtype=np.float64)
    tgt = np.asarray(target_points, dtype=np.float64)
    start = np.asarray(pose, dtype=np.float64)
    tree = target_tree if target_tree is not None else KDTree(tgt)
    nrm = target_normals if isinstance(target_normals, SiteNormals) else np.asarray(
        target_normals, dtype=np.float64)
    src_nrm = None if source_normals is None else np.asarray(source_normals, dtype=np.float64)
    lo, hi = src.min(axis=0), src.max(axis=0)
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])

    first = _pairs(src, start, tree, nrm, max_distance, side_limit, src_nrm)
    width = min(TUKEY_SIGMAS * _robust_sigma(first.residual), max_distance)
    if len(first.residual) < MIN_PAIRS or not width > 0:
        return Polish(start, False, 0.0, 0.0, len(first.residual), 0)
    score_before = _score(first, len(src), width)

    current, pairs, searches = start.copy(), first, 0
    lever = float(np.linalg.norm(hi - lo))
    last: np.ndarray | None = None
    for searches in range(1, MAX_SEARCHES + 1):  # noqa: B007 (reported)
        previous = current
        current = _gauss_newton(src, pairs, current, max_distance, STEPS_PER_SEARCH)
        if _max_displacement(corners, previous, current) < CONVERGED_FRACTION * side_limit:
            pairs = _pairs(src, current, tree, nrm, max_distance, side_limit, src_nrm)
            break
        increment = _increment(previous, current)
        tail = _geometric_tail(last, increment, lever)
        last = increment
        if tail is not None:
            current = se3_exp(tail[None])[0] @ current
        pairs = _pairs(src, current, tree, nrm, max_distance, side_limit, src_nrm)
        if len(pairs.residual) < MIN_PAIRS:
            break

    score_after = _score(pairs, len(src), width)
    moved_by = _max_displacement(corners, start, current)
    accepted = score_after >= score_before and moved_by <= side_limit
    logger.debug("polish: %d pairs, %d searches, score %.5f -> %.5f, moved %.3g (limit %.3g): %s",
                 len(pairs.residual), searches, score_before, score_after, moved_by, side_limit,
                 "accepted" if accepted else "kept the fine pose")
    return Polish(current if accepted else start, accepted, score_before, score_after,
                  len(pairs.residual), searches)
