"""Open3D's documented global registration pipeline, importing only numpy and Open3D.

FPFH + RANSAC on a voxel grid (voxel = bounding diagonal / 60, as in
FINDINGS), then point-to-plane ICP on the full clouds, as in Open3D's
global registration tutorial. ``bench.registration`` calls
:func:`open3d_pipeline` in-process; run as a module it reads two files and
prints the 4x4 transform, so the whole-process time of ``station register``
can be compared with Open3D's own whole-process time (Python start-up and
imports included on both sides)::

    python -m bench.registration_open3d SOURCE.ply TARGET.ply [--seed S]
"""

from __future__ import annotations

import sys

import numpy as np


def open3d_pipeline(source_points: np.ndarray, target_points: np.ndarray, seed: int) -> np.ndarray:
    """(4, 4) transform laying ``(n, 3)`` source points onto ``(m, 3)`` target points."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    voxel = float(np.linalg.norm(target_points.max(axis=0) - target_points.min(axis=0))) / 60.0
    src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(source_points, dtype=np.float64)))
    tgt = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(target_points, dtype=np.float64)))

    def prepare(pcd):
        down = pcd.voxel_down_sample(voxel)
        down.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2 * voxel, max_nn=30))
        feature = reg.compute_fpfh_feature(down, o3d.geometry.KDTreeSearchParamHybrid(radius=5 * voxel, max_nn=100))
        return down, feature

    (sd, sf), (td, tf) = prepare(src), prepare(tgt)
    o3d.utility.random.seed(seed)
    coarse = reg.registration_ransac_based_on_feature_matching(
        sd, td, sf, tf, True, 1.5 * voxel, reg.TransformationEstimationPointToPoint(False), 3,
        [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9), reg.CorrespondenceCheckerBasedOnDistance(1.5 * voxel)],
        reg.RANSACConvergenceCriteria(100000, 0.999))
    for pcd in (src, tgt):
        pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2 * voxel, max_nn=30))
    fine = reg.registration_icp(src, tgt, 0.4 * voxel, coarse.transformation,
                                reg.TransformationEstimationPointToPlane())
    return np.asarray(fine.transformation)


def main(argv: list[str]) -> int:
    import open3d as o3d

    seed = int(argv[argv.index("--seed") + 1]) if "--seed" in argv else 0
    paths = [a for i, a in enumerate(argv) if a != "--seed" and (i == 0 or argv[i - 1] != "--seed")]
    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    clouds = [np.asarray(o3d.io.read_point_cloud(p).points) for p in paths[:2]]
    print(np.array2string(open3d_pipeline(clouds[0], clouds[1], seed), precision=6))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
