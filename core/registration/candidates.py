"""Initial alignments for registration: PCA frames with flips, and FPFH + RANSAC.

The paper's candidates are the principal axes of both clouds matched by
their spread, with axis signs flipped (scans come back upside down). Two
partial scans of one object rarely share principal axes in the same
order, and near-symmetric objects have near-equal spreads, so every
axis permutation is tried too (24 proper rotations in all): each is
cheap to score on a coarse grid. Feature matching (FPFH + RANSAC) adds a
candidate that does not depend on the axes at all.
"""

from __future__ import annotations

import itertools
import logging
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    import open3d as o3d  # imported where used: ~0.6 s in a fresh process

logger = logging.getLogger(__name__)

AXES = "xyz"


@dataclass(frozen=True)
class Candidate:
    """A named initial pose of the source in the target's frame.

    Attributes
    ----------
    name : str
        ``"pca+x-y-z"`` (source axes 1, 2, 3 go to the target's signed axes)
        or ``"fpfh-ransac"``.
    transform : (4, 4) float64
    overruled : bool
        A pose the registration's own evidence turned away from (the pose
        ICP left a turned part in, before its features turned it): offered
        to change detection, which takes it only when it is clearly better.
    sighted : bool
        A turn of a turned part offered because the lines of sight
        contradict it clearly less than the winner
        (:mod:`core.registration.turn_evidence`): change detection judges it
        before the other runners-up.
    won_by_sight : str
        The name of a pose that fit about as well and that the lines of
        sight contradicted clearly more (empty: none).
    """

    name: str
    transform: np.ndarray
    overruled: bool = False
    sighted: bool = False
    won_by_sight: str = ""


def principal_frame(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Centroid and principal axes of ``(n, 3)`` points.

    Returns
    -------
    centre : (3,) float64
    axes : (3, 3) float64
        Columns are unit axes by decreasing spread, forming a right-handed frame.
    """
    centre = points.mean(axis=0)
    cov = np.cov((points - centre).T)
    values, vectors = np.linalg.eigh(cov)
    axes = vectors[:, np.argsort(values)[::-1]]
    if np.linalg.det(axes) < 0:
        axes[:, 2] *= -1
    return centre, axes


def pca_candidates(source: np.ndarray, target: np.ndarray) -> list[Candidate]:
    """The 24 proper rotations mapping the source's principal frame onto the target's.

    Parameters
    ----------
    source, target : (n, 3) float

    Returns
    -------
    list of Candidate
        The paper's four sign flips (identity permutation) come first.
    """
    cs, es = principal_frame(source)
    ct, et = principal_frame(target)
    out: list[Candidate] = []
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((1.0, -1.0), repeat=3):
            mapping = np.zeros((3, 3))
            for i, (j, s) in enumerate(zip(perm, signs, strict=True)):
                mapping[j, i] = s
            if np.linalg.det(mapping) < 0:
                continue
            rotation = et @ mapping @ es.T
            transform = np.eye(4)
            transform[:3, :3] = rotation
            transform[:3, 3] = ct - rotation @ cs
            name = "pca" + "".join(("+" if s > 0 else "-") + AXES[j]
                                   for j, s in zip(perm, signs, strict=True))
            out.append(Candidate(name, transform))
    return out


#: Poses the feature matching offers (sequential RANSAC, :func:`fpfh_candidates`).
FEATURE_POSES = 3
#: Fewer feature pairs than this left over: no further pose.
MIN_FEATURE_PAIRS = 12
#: RANSAC's hypotheses are drawn and scored this many at a time.
RANSAC_BATCH = 512
#: Stop once this confident that a better sample would have been drawn (as Open3D's criteria).
RANSAC_CONFIDENCE = 0.999
#: Corresponding edges of a sampled triangle differ by at most this ratio
#: (Open3D's ``CorrespondenceCheckerBasedOnEdgeLength(0.9)``).
EDGE_RATIO = 0.9


def fpfh_candidate(source: o3d.geometry.PointCloud, target: o3d.geometry.PointCloud, voxel: float, *,
                   seed: int = 0, max_iterations: int = 100_000) -> Candidate | None:
    """The best of :func:`fpfh_candidates`, or None."""
    found = fpfh_candidates(source, target, voxel, seed=seed, max_iterations=max_iterations, poses=1)
    return found[0] if found else None


def fpfh_candidates(source: o3d.geometry.PointCloud, target: o3d.geometry.PointCloud, voxel: float, *,
                    seed: int = 0, max_iterations: int = 100_000,
                    poses: int = FEATURE_POSES) -> list[Candidate]:
    """FPFH feature matching with RANSAC, the same poses for the same inputs and seed.

    Open3D computes the features; the RANSAC is ours. Open3D's
    ``registration_ransac_based_on_feature_matching`` runs its hypotheses on
    several threads that each draw their own samples, so the same clouds and
    seed give different poses from run to run (isl-org/Open3D#7475; seen
    here: 2.1 mm apart on one pair), and a registration that is right on
    one run and 180° off on the next.

    Up to ``poses`` poses, by sequential RANSAC: the pairs the best pose
    explains are set aside and the search runs again on the rest. On a
    near-symmetric part the true pose and its flip both gather many
    feature matches, and the one with more need not be the true one; the
    coarse search scores every pose returned.

    Parameters
    ----------
    source, target : open3d.geometry.PointCloud
        Downsampled at ``voxel`` with normals.
    voxel : float
        Grid size the clouds were downsampled at (data units).
    seed : int
        Seeds the samples.
    max_iterations : int
        Hypotheses drawn at most, per pose.

    Returns
    -------
    list of Candidate
        ``"fpfh-ransac"``, then ``"fpfh-ransac-2"``, ...; empty when there
        are too few points or matches for RANSAC.
    """
    import open3d as o3d

    reg = o3d.pipelines.registration
    if min(len(source.points), len(target.points)) < 10:
        return []
    # Radii as in Open3D's global registration tutorial: normals from
    # ~2 voxels, features from ~5 voxels of neighbourhood.
    param = o3d.geometry.KDTreeSearchParamHybrid(radius=5.0 * voxel, max_nn=100)
    # Open3D's stubs drop the default of ``indices`` (None: every point).
    fs = np.asarray(reg.compute_fpfh_feature(source, param).data).T  # type: ignore[call-arg]
    ft = np.asarray(reg.compute_fpfh_feature(target, param).data).T  # type: ignore[call-arg]
    pairs = feature_pairs(fs, ft)
    a, b = np.asarray(source.points)[pairs[:, 0]], np.asarray(target.points)[pairs[:, 1]]
    distance = 1.5 * voxel
    out: list[Candidate] = []
    left = np.ones(len(pairs), dtype=bool)
    for k in range(poses):
        if left.sum() < MIN_FEATURE_PAIRS:
            break
        transform = ransac_pose(a[left], b[left], distance, seed=seed + k, max_iterations=max_iterations)
        if transform is None:
            break
        out.append(Candidate("fpfh-ransac" if k == 0 else f"fpfh-ransac-{k + 1}", transform))
        moved = a @ transform[:3, :3].T + transform[:3, 3]
        left &= np.linalg.norm(moved - b, axis=1) > distance
    return out


def feature_pairs(source_features: np.ndarray, target_features: np.ndarray) -> np.ndarray:
    """Mutual nearest neighbours in feature space: ``(k, 2)`` int64 (source index, target index).

    Every source point's nearest target feature when fewer than three pairs
    are mutual (Open3D's ``mutual_filter`` falls back the same way).
    """
    from scipy.spatial import cKDTree

    forward = cKDTree(target_features).query(source_features, k=1)[1]
    backward = cKDTree(source_features).query(target_features, k=1)[1]
    ids = np.arange(len(source_features))
    mutual = backward[forward] == ids
    keep = ids[mutual] if mutual.sum() >= 3 else ids
    return np.stack([keep, forward[keep]], axis=1).astype(np.int64)


def ransac_pose(source: np.ndarray, target: np.ndarray, distance: float, *, seed: int = 0,
                max_iterations: int = 100_000) -> np.ndarray | None:
    """The rigid pose most of the pairs ``source[i] -> target[i]`` agree with, by seeded RANSAC.

    Parameters
    ----------
    source, target : (k, 3) float
        Corresponding points.
    distance : float
        A pair is an inlier when the pose puts its source within this of its target.

    Returns
    -------
    (4, 4) float64 or None
        Refitted on the best hypothesis's inliers; None when no sample of
        three pairs passed the edge-length check.
    """
    rng = np.random.default_rng(seed)
    k = len(source)
    best_count, best = 0, None
    drawn, needed = 0, max_iterations
    while drawn < min(needed, max_iterations):
        batch = min(RANSAC_BATCH, max_iterations - drawn)
        drawn += batch
        picks = rng.integers(0, k, size=(batch, 3))
        a, b = source[picks], target[picks]  # (batch, 3 points, 3)
        edges_a = np.linalg.norm(a - np.roll(a, 1, axis=1), axis=2)
        edges_b = np.linalg.norm(b - np.roll(b, 1, axis=1), axis=2)
        ok = (np.minimum(edges_a, edges_b) >= EDGE_RATIO * np.maximum(edges_a, edges_b)).all(axis=1)
        ok &= edges_a.min(axis=1) > 0
        if not ok.any():
            continue
        rotations, shifts = _kabsch(a[ok], b[ok])
        residual = np.einsum("hij,kj->hki", rotations, source) + shifts[:, None, :] - target
        inliers = np.einsum("hki,hki->hk", residual, residual) <= distance * distance
        counts = inliers.sum(axis=1)
        top = int(np.argmax(counts))
        if counts[top] > best_count:
            best_count, best = int(counts[top]), inliers[top]
            # Hypotheses needed to draw an all-inlier sample with this confidence.
            share = best_count / k
            miss = 1.0 - share**3
            needed = drawn if miss <= 0 else int(np.ceil(np.log(1 - RANSAC_CONFIDENCE) / np.log(miss)))
    if best is None or best_count < 3:
        return None
    rotation, shift = _kabsch(source[best][None], target[best][None])
    transform = np.eye(4)
    transform[:3, :3], transform[:3, 3] = rotation[0], shift[0]
    return transform


def _kabsch(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares rotations and shifts taking each ``a[h]`` onto ``b[h]`` ((h, n, 3) each)."""
    ca, cb = a.mean(axis=1), b.mean(axis=1)
    cov = np.einsum("hni,hnj->hij", a - ca[:, None], b - cb[:, None])
    u, _, vt = np.linalg.svd(cov)
    d = np.sign(np.linalg.det(np.einsum("hij,hjk->hik", u, vt)))
    fix = np.ones_like(ca)
    fix[:, 2] = d
    rotations = np.einsum("hji,hj,hkj->hik", vt, fix, u)
    return rotations, cb - np.einsum("hij,hj->hi", rotations, ca)
