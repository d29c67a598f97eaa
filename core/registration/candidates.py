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
    """

    name: str
    transform: np.ndarray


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


def fpfh_candidate(source: o3d.geometry.PointCloud, target: o3d.geometry.PointCloud, voxel: float, *,
                   seed: int = 0, max_iterations: int = 100_000) -> Candidate | None:
    """Open3D's FPFH feature matching with RANSAC, seeded for repeatability.

    Parameters
    ----------
    source, target : open3d.geometry.PointCloud
        Downsampled at ``voxel`` with normals.
    voxel : float
        Grid size the clouds were downsampled at (data units).

    Returns
    -------
    Candidate or None
        None when there are too few points or matches for RANSAC.
    """
    import open3d as o3d

    reg = o3d.pipelines.registration
    if min(len(source.points), len(target.points)) < 10:
        return None
    # Radii as in Open3D's global registration tutorial: normals from
    # ~2 voxels, features from ~5 voxels of neighbourhood.
    param = o3d.geometry.KDTreeSearchParamHybrid(radius=5.0 * voxel, max_nn=100)
    # Open3D's stubs drop the default of ``indices`` (None: every point).
    fs = reg.compute_fpfh_feature(source, param)  # type: ignore[call-arg]
    ft = reg.compute_fpfh_feature(target, param)  # type: ignore[call-arg]
    distance = 1.5 * voxel
    o3d.utility.random.seed(int(seed))
    result = reg.registration_ransac_based_on_feature_matching(
        source, target, fs, ft, True, distance,
        reg.TransformationEstimationPointToPoint(False), 3,
        [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9),
         reg.CorrespondenceCheckerBasedOnDistance(distance)],
        reg.RANSACConvergenceCriteria(max_iterations, 0.999))
    if len(result.correspondence_set) < 3:
        return None
    return Candidate("fpfh-ransac", np.asarray(result.transformation, dtype=np.float64))
