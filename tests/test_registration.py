"""Registration from any pose: known transforms recovered, within stated tolerances.

Every geometric test applies a known rigid transform (or uses the
published Stanford poses) and checks the recovered one. Tolerances are
relative to the object's size, never absolute millimetres.
"""

from __future__ import annotations

import json
from pathlib import Path

import manifold3d
import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation
from stanford_poses import relative_pose

from core.errors import InputError, RegistrationError
from core.io.files import read_cloud, read_mesh
from core.points.sampling import point_spacing, sample_mesh
from core.registration.align import MIN_POINTS, estimate_normals, register, register_geometry
from core.registration.checks import scatter_share
from core.registration.icp import rotation_angle_deg
from core.registration.polish import polish
from core.types import Geometry, PointCloud

# -- helpers -------------------------------------------------------------------

def cloud_of(mesh: trimesh.Trimesh, count: int, seed: int) -> PointCloud:
    sample = sample_mesh(mesh, count=count, seed=seed)
    return PointCloud(points=sample.points, normals=sample.normals)


def random_pose(seed: int, size: float) -> np.ndarray:
    rng = np.random.default_rng(seed)
    pose = np.eye(4)
    pose[:3, :3] = Rotation.random(random_state=seed).as_matrix()
    pose[:3, 3] = rng.normal(0.0, size, 3)
    return pose


def max_displacement(estimate: np.ndarray, truth: np.ndarray, points: np.ndarray) -> float:
    """Largest distance between where the two transforms put any of ``points``:
    bounds the rotation and translation error together, over the whole object."""
    a = points @ estimate[:3, :3].T + estimate[:3, 3]
    b = points @ truth[:3, :3].T + truth[:3, 3]
    return float(np.linalg.norm(a - b, axis=1).max())


def to_trimesh(solid: manifold3d.Manifold) -> trimesh.Trimesh:
    mesh = solid.to_mesh()
    return trimesh.Trimesh(np.asarray(mesh.vert_properties)[:, :3], np.asarray(mesh.tri_verts))


def l_bracket() -> manifold3d.Manifold:
    """An asymmetric part in millimetres: an L with a boss on one arm (60 mm diagonal)."""
    return (manifold3d.Manifold.cube([40.0, 20.0, 10.0])
            + manifold3d.Manifold.cube([10.0, 20.0, 35.0])
            + manifold3d.Manifold.cylinder(30.0, 4.0, 4.0, 32).translate([30.0, 10.0, 10.0]))


@pytest.fixture(scope="module")
def bunny(data_dir: Path) -> trimesh.Trimesh:
    return read_mesh(data_dir / "bun_zipper_res2.ply")


@pytest.fixture(scope="module")
def bracket() -> trimesh.Trimesh:
    return to_trimesh(l_bracket())


# -- recovering known transforms ---------------------------------------------------

@pytest.mark.parametrize("seed", [1, 2, 3])
def test_random_pose_recovered_on_bunny(bunny: trimesh.Trimesh, seed: int) -> None:
    # Two independent samplings of one surface (metres), source moved by a random pose.
    size = float(np.linalg.norm(bunny.extents))
    source, target = cloud_of(bunny, 2500, seed), cloud_of(bunny, 2500, 100 + seed)
    pose = random_pose(seed, size)
    result = register(source.transformed(pose), target, seed=0)
    truth = np.linalg.inv(pose)
    assert rotation_angle_deg(result.transform @ pose, np.eye(4)) < 0.25
    assert max_displacement(result.transform @ pose, np.eye(4), source.points) < 0.005 * size
    assert np.allclose(result.transform[3], [0, 0, 0, 1])
    assert result.fitness > 0.8 and not result.ambiguous
    assert rotation_angle_deg(result.transform, truth) < 0.25


@pytest.mark.parametrize("axis", [[1, 0, 0], [0, 1, 0], [0, 0, 1]])
def test_upside_down_start(bracket: trimesh.Trimesh, axis: list[float]) -> None:
    # Turned over (180° about each axis) plus a small tilt: the paper's sign flips.
    size = float(np.linalg.norm(bracket.extents))
    flip = np.eye(4)
    flip[:3, :3] = (Rotation.from_rotvec(np.pi * np.asarray(axis, float))
                    * Rotation.from_euler("xyz", [7, -4, 11], degrees=True)).as_matrix()
    flip[:3, 3] = [5.0, -3.0, 12.0]
    source, target = cloud_of(bracket, 2500, 1), cloud_of(bracket, 2500, 2)
    result = register(source.transformed(flip), target)
    estimate = result.transform @ flip
    assert rotation_angle_deg(estimate, np.eye(4)) < 0.25
    assert max_displacement(estimate, np.eye(4), source.points) < 0.003 * size


def test_partial_overlap_real_scans(data_dir: Path) -> None:
    # bun045 -> bun000: two real range scans that overlap only in part.
    source = read_cloud(data_dir / "bun045.ply")
    target = read_cloud(data_dir / "bun000.ply")
    truth = relative_pose(data_dir, "bun045.ply", "bun000.ply")
    pose = random_pose(7, 0.1)
    result = register(source.transformed(pose), target, seed=0)
    estimate = result.transform @ pose
    size = float(np.linalg.norm(np.ptp(target.points, axis=0)))
    centre = source.points.mean(axis=0)
    # The published poses themselves carry ~0.1° / 0.3 mm of residual.
    assert rotation_angle_deg(estimate, truth) < 0.3
    assert np.linalg.norm((estimate - truth)[:3, :3] @ centre + (estimate - truth)[:3, 3]) < 0.002 * size
    assert 0.5 < result.fitness < 1.0


def test_carved_region_in_one_cloud_only(bracket: trimesh.Trimesh) -> None:
    # Material removed from one corner: the robust kernel must not let the dent pull the pose.
    carved = to_trimesh(l_bracket() - manifold3d.Manifold.sphere(8.0, 48).translate([40.0, 20.0, 10.0]))
    assert carved.volume < bracket.volume - 100.0
    size = float(np.linalg.norm(bracket.extents))
    source, target = cloud_of(carved, 3000, 3), cloud_of(bracket, 3000, 4)
    pose = random_pose(11, size)
    result = register(source.transformed(pose), target)
    estimate = result.transform @ pose
    assert rotation_angle_deg(estimate, np.eye(4)) < 0.1
    assert max_displacement(estimate, np.eye(4), source.points) < 0.002 * size


def test_exclude_source_ignores_masked_points(bracket: trimesh.Trimesh) -> None:
    # A blob of points glued on 3 mm off the surface would bias plain ICP; masked, it cannot.
    size = float(np.linalg.norm(bracket.extents))
    source, target = cloud_of(bracket, 2500, 5), cloud_of(bracket, 2500, 6)
    rng = np.random.default_rng(0)
    blob = rng.normal([20.0, 10.0, 13.0], 3.0, size=(600, 3))
    points = np.vstack([source.points, blob])
    mask = np.r_[np.zeros(len(source), bool), np.ones(len(blob), bool)]
    near = random_pose(3, 1.0)
    near[:3, :3] = Rotation.from_euler("xyz", [3, -2, 2], degrees=True).as_matrix()
    moved = PointCloud(points=points).transformed(near)
    result = register(moved, target, exclude_source=mask, init=np.linalg.inv(near))
    estimate = result.transform @ near
    assert result.candidate == "init"
    assert rotation_angle_deg(estimate, np.eye(4)) < 0.1
    assert max_displacement(estimate, np.eye(4), source.points) < 0.002 * size


def test_units_do_not_matter(bracket: trimesh.Trimesh) -> None:
    # The same part in millimetres and in metres: the same rotation (no hard-coded scales).
    source, target = cloud_of(bracket, 2000, 7), cloud_of(bracket, 2000, 8)
    pose = random_pose(5, 60.0)
    in_mm = register(source.transformed(pose), target)
    metres = np.diag([1e-3, 1e-3, 1e-3, 1.0])
    pose_m = metres @ pose @ np.linalg.inv(metres)
    src_m = PointCloud(points=source.points * 1e-3, normals=source.normals)
    tgt_m = PointCloud(points=target.points * 1e-3, normals=target.normals)
    in_m = register(src_m.transformed(pose_m), tgt_m)
    assert rotation_angle_deg(in_mm.transform, in_m.transform) < 0.05
    assert in_m.inlier_distance == pytest.approx(in_mm.inlier_distance * 1e-3, rel=1e-6)


def test_scan_onto_mesh(data_dir: Path, bunny: trimesh.Trimesh) -> None:
    # A real scan onto the reconstructed model: the model is sampled to match the scan.
    scan = Geometry(path=data_dir / "bun045.ply", cloud=read_cloud(data_dir / "bun045.ply"))
    model = Geometry(path=data_dir / "bun_zipper_res2.ply", mesh=bunny)
    result = register_geometry(scan, model)
    truth = relative_pose(data_dir, "bun045.ply", "bun000.ply")
    assert rotation_angle_deg(result.transform, truth) < 0.5
    assert result.fitness > 0.8


# -- trusting the answer -------------------------------------------------------------

def test_symmetric_part_is_flagged_ambiguous() -> None:
    # A plain 30 x 20 x 10 block looks the same turned 180° about any axis.
    box = trimesh.creation.box([30.0, 20.0, 10.0])
    source, target = cloud_of(box, 2500, 1), cloud_of(box, 2500, 2)
    result = register(source.transformed(random_pose(4, 30.0)), target)
    assert result.ambiguous
    assert result.ambiguity is not None
    assert result.ambiguity["rotation_deg"] == pytest.approx(180.0, abs=5.0)
    assert result.ambiguity["score_ratio"] > 0.9
    assert len(result.alternatives) >= 2
    assert result.fitness > 0.8  # whichever pose won, it lays the block onto itself


@pytest.mark.parametrize("seed", [1, 2])
def test_near_symmetric_plate_right_pose_and_warned(seed: int) -> None:
    # A plate symmetric but for one hole, filed wider in the scan: the right
    # pose must still win (FINDINGS: Open3D flipped it 5 times in 12), and the
    # 180° twin, nearly as good, must be reported.
    plate = manifold3d.Manifold.cube([60.0, 40.0, 6.0], center=True)

    def hole(radius: float) -> manifold3d.Manifold:
        return manifold3d.Manifold.cylinder(10.0, radius, radius, 48).translate([18.0, 8.0, -5.0])

    before, after = to_trimesh(plate - hole(5.0)), to_trimesh(plate - hole(7.0))
    pose = random_pose(seed, 50.0)
    result = register(cloud_of(after, 3000, seed).transformed(pose), cloud_of(before, 3000, 50 + seed))
    assert rotation_angle_deg(result.transform @ pose, np.eye(4)) < 0.25
    assert result.ambiguous and result.ambiguity is not None
    assert result.ambiguity["rotation_deg"] == pytest.approx(180.0, abs=5.0)
    assert result.alternatives[0]["score"] > result.alternatives[1]["score"]


def test_asymmetric_part_is_not_ambiguous(bracket: trimesh.Trimesh) -> None:
    source, target = cloud_of(bracket, 2000, 3), cloud_of(bracket, 2000, 4)
    result = register(source.transformed(random_pose(8, 60.0)), target)
    assert not result.ambiguous and result.ambiguity is None


def test_deterministic_for_a_seed(data_dir: Path) -> None:
    source = read_cloud(data_dir / "bun090.ply")
    target = read_cloud(data_dir / "bun045.ply")
    moved = source.transformed(random_pose(2, 0.1))
    first = register(moved, target, seed=3)
    second = register(moved, target, seed=3)
    assert np.array_equal(first.transform, second.transform)
    assert first.candidate == second.candidate and first.rmse == second.rmse


@pytest.mark.parametrize("other", ["sphere", "knight"])
def test_different_object_is_refused(bunny: trimesh.Trimesh, data_dir: Path, other: str) -> None:
    size = float(np.linalg.norm(bunny.extents))
    if other == "sphere":
        mesh = trimesh.creation.icosphere(3, radius=0.4 * size)
    else:  # the knight scaled to the bunny's size, so only its shape differs
        mesh = read_mesh(data_dir / "knight.stl")
        mesh.apply_scale(size / float(np.linalg.norm(mesh.extents)))
    with pytest.raises(RegistrationError, match="same object"):
        register(cloud_of(mesh, 2500, 1), cloud_of(bunny, 2500, 2))


def noisy(cloud: PointCloud, sigma: float, seed: int) -> PointCloud:
    """Gaussian noise of ``sigma`` along the true normals (a range scanner's error)."""
    rng = np.random.default_rng(seed)
    assert cloud.normals is not None
    points = cloud.points + rng.normal(0.0, sigma, len(cloud))[:, None] * cloud.normals
    return PointCloud(points=points)


@pytest.mark.parametrize("seed", [1, 2])
def test_noisy_scan_of_the_right_object_is_accepted(bracket: trimesh.Trimesh, seed: int) -> None:
    # Noise twice the point spacing: neighbour plane fits see only part of it
    # (the neighbours are picked inside it), so the inlier window must follow the
    # residuals. The bench/cad.py holder scans at 0.3-0.5 mm were refused before.
    size = float(np.linalg.norm(bracket.extents))
    source, target = cloud_of(bracket, 6000, seed), cloud_of(bracket, 6000, 10 + seed)
    sigma = 2.0 * point_spacing(source.points)
    pose = random_pose(20 + seed, size)
    result = register(noisy(source, sigma, seed).transformed(pose), target)
    estimate = result.transform @ pose
    assert rotation_angle_deg(estimate, np.eye(4)) < 0.5
    assert max_displacement(estimate, np.eye(4), source.points) < 0.005 * size
    assert result.inlier_distance > 2.0 * result.voxel_size  # widened for the noise
    assert result.fitness > 0.8


@pytest.mark.parametrize("other", ["sphere", "knight"])
def test_noisy_different_object_is_still_refused(bunny: trimesh.Trimesh, data_dir: Path, other: str) -> None:
    # The widened window must not let a different object through: its residuals
    # spread over any window they are given.
    size = float(np.linalg.norm(bunny.extents))
    if other == "sphere":
        mesh = trimesh.creation.icosphere(3, radius=0.4 * size)
    else:
        mesh = read_mesh(data_dir / "knight.stl")
        mesh.apply_scale(size / float(np.linalg.norm(mesh.extents)))
    scan = cloud_of(mesh, 2500, 3)
    with pytest.raises(RegistrationError, match="same object"):
        register(noisy(scan, 2.0 * point_spacing(scan.points), 3), cloud_of(bunny, 2500, 4))


def test_result_to_dict_is_json(bracket: trimesh.Trimesh) -> None:
    source, target = cloud_of(bracket, 1500, 1), cloud_of(bracket, 1500, 2)
    fields = register(source, target).to_dict()
    text = json.dumps(fields, allow_nan=False)
    back = json.loads(text)
    assert np.asarray(back["transform"]).shape == (4, 4)
    for key in ("rmse", "fitness", "seconds", "candidate", "ambiguous", "ambiguity",
                "inlier_distance", "voxel_size", "alternatives", "timings", "polished"):
        assert key in back


# -- the full-resolution polish ------------------------------------------------------

def _overlapping_halves(mesh: trimesh.Trimesh, count: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Two samplings of ``mesh`` that share only its middle third along x, and the target's normals."""
    src, tgt = sample_mesh(mesh, count=count, seed=11), sample_mesh(mesh, count=count, seed=12)
    lo, hi = mesh.bounds[:, 0]
    span = hi - lo
    keep_src = src.points[:, 0] < lo + 2 * span / 3
    keep_tgt = tgt.points[:, 0] > lo + span / 3
    return src.points[keep_src], tgt.points[keep_tgt], tgt.normals[keep_tgt]


def test_polish_tightens_a_near_pose_on_partial_overlap(bunny: trimesh.Trimesh) -> None:
    # The fine stage leaves the pose a fraction of a voxel off; on a curved,
    # partial overlap the polish must close most of that gap, and say so.
    source, target, normals = _overlapping_halves(bunny, 30000)
    size = float(np.linalg.norm(bunny.extents))
    voxel = size / 200
    start = np.eye(4)
    start[:3, :3] = Rotation.from_rotvec([0.0, 0.0015, -0.001]).as_matrix()
    start[:3, 3] = [0.2 * voxel, -0.15 * voxel, 0.1 * voxel]
    before = max_displacement(start, np.eye(4), source)
    assert 0.2 * voxel < before < voxel
    outcome = polish(source, target, normals, start, max_distance=2 * voxel, side_limit=voxel)
    assert outcome.accepted and outcome.score_after > outcome.score_before
    assert max_displacement(outcome.transform, np.eye(4), source) < 0.01 * before
    assert outcome.pairs > 0.3 * len(source)


def test_polish_never_moves_a_point_over_the_side_limit(bunny: trimesh.Trimesh) -> None:
    # Starting three voxels off, the true pose is within reach of the pairs but
    # farther than a fine voxel: a jump that large is sliding, not polishing.
    source, target, normals = _overlapping_halves(bunny, 20000)
    voxel = float(np.linalg.norm(bunny.extents)) / 200
    start = np.eye(4)
    start[:3, 3] = [0.0, 3.0 * voxel, 0.0]
    outcome = polish(source, target, normals, start, max_distance=5 * voxel, side_limit=voxel)
    assert not outcome.accepted
    assert np.array_equal(outcome.transform, start)


def test_polish_needs_pairs(bunny: trimesh.Trimesh) -> None:
    # A source nowhere near the target: no pairs, the pose is returned as it came.
    source, target, normals = _overlapping_halves(bunny, 5000)
    start = np.eye(4)
    start[:3, 3] = [10.0, 0.0, 0.0]  # fifty bunny sizes away
    outcome = polish(source, target, normals, start, max_distance=0.002, side_limit=0.001)
    assert not outcome.accepted and outcome.pairs == 0
    assert np.array_equal(outcome.transform, start)


def test_registration_is_polished_on_real_scans(data_dir: Path) -> None:
    # The polish runs on real scans and the pose it returns is the published one (bun.conf,
    # metres) within the poses' own ~0.1° / 0.3 mm residual. Measured at seed 0: 0.07° and
    # 0.07 mm at the centroid polished, 0.04° and 0.21 mm without: both inside that noise,
    # so accuracy alone cannot tell them apart; the flag says which one this is.
    source = read_cloud(data_dir / "bun090.ply")
    target = read_cloud(data_dir / "bun045.ply")
    result = register(source, target, seed=0)
    assert result.polished
    assert "polish" in result.timings
    truth = relative_pose(data_dir, "bun090.ply", "bun045.ply")
    error = result.transform - truth
    size = float(np.linalg.norm(np.ptp(target.points, axis=0)))
    assert rotation_angle_deg(result.transform, truth) < 0.3
    assert np.linalg.norm(error[:3, :3] @ source.points.mean(axis=0) + error[:3, 3]) < 0.002 * size
    assert max_displacement(result.transform, truth, source.points) < 0.005 * size


# -- bad input -----------------------------------------------------------------------

def test_too_few_points() -> None:
    few = PointCloud(points=np.random.default_rng(0).random((MIN_POINTS - 1, 3)), source=Path("few.xyz"))
    many = PointCloud(points=np.random.default_rng(1).random((500, 3)))
    with pytest.raises(InputError, match=r"few\.xyz.*registration needs at least"):
        register(few, many)


def test_non_finite_points() -> None:
    points = np.random.default_rng(0).random((500, 3))
    points[17, 1] = np.nan
    with pytest.raises(InputError, match="NaN"):
        register(PointCloud(points=points), PointCloud(points=np.random.default_rng(1).random((500, 3))))


@pytest.mark.parametrize("bad", ["inf", "empty", "shape", "coincident"])
def test_malformed_clouds(bad: str) -> None:
    good = PointCloud(points=np.random.default_rng(1).random((500, 3)))
    points = np.random.default_rng(0).random((500, 3))
    if bad == "inf":
        points[3, 0] = -np.inf
        match = "NaN or infinite"
    elif bad == "empty":
        points = np.zeros((0, 3))
        match = "registration needs at least"
    elif bad == "shape":
        points = points.reshape(-1, 2)[:600]
        match = r"must be \(n, 3\)"
    else:
        points = np.ones((500, 3))
        match = "coincide"
    for source, target in ((PointCloud(points=points), good), (good, PointCloud(points=points))):
        with pytest.raises(InputError, match=match):
            register(source, target)


def test_bad_mask_and_init() -> None:
    cloud = PointCloud(points=np.random.default_rng(0).random((500, 3)))
    with pytest.raises(InputError, match="exclude_source"):
        register(cloud, cloud, exclude_source=np.zeros(3, bool))
    with pytest.raises(InputError, match="init"):
        register(cloud, cloud, init=np.eye(3))


# -- normals -------------------------------------------------------------------------

def test_normals_face_outward_on_closed_shapes(bracket: trimesh.Trimesh) -> None:
    sphere = trimesh.creation.icosphere(3, radius=10.0)
    points = sample_mesh(sphere, count=3000, seed=0).points
    normals = estimate_normals(points, k=12)
    assert np.allclose(np.linalg.norm(normals, axis=1), 1.0)
    radial = points / np.linalg.norm(points, axis=1, keepdims=True)
    assert np.einsum("ij,ij->i", normals, radial).min() > 0.9
    # A non-convex part: compare with the true (outward) face normals.
    sample = sample_mesh(bracket, count=4000, seed=1)
    agree = np.einsum("ij,ij->i", estimate_normals(sample.points, k=12), sample.normals)
    assert np.mean(agree > 0) > 0.97


def test_normals_face_the_viewpoint() -> None:
    rng = np.random.default_rng(0)
    points = np.c_[rng.random((800, 2)), 0.01 * rng.random(800)]  # a noisy plane z ~ 0
    normals = estimate_normals(points, k=10, viewpoint=np.array([0.5, 0.5, -5.0]))
    assert (normals[:, 2] < -0.9).all()


# -- degenerate and noise clouds (issue 16) -------------------------------------------

def scatter(mesh: trimesh.Trimesh, count: int, seed: int) -> np.ndarray:
    """``count`` uniform random points in the mesh's bounding box."""
    lo, hi = mesh.bounds
    return lo + np.random.default_rng(seed).random((count, 3)) * (hi - lo)


@pytest.mark.parametrize("noise_is", ["target", "source"])
def test_a_cloud_that_is_mostly_noise_is_refused(bracket: trimesh.Trimesh, noise_is: str) -> None:
    # Any source "fits" points scattered densely through its bounding box
    # (every source point has one nearby: fitness 1); the points near the
    # aligned source fill the band around it evenly instead of lying on it.
    part = cloud_of(bracket, 2000, 1)
    noise = PointCloud(points=scatter(bracket, 100_000, 2), source=Path("noise.ply"))
    source, target = (part, noise) if noise_is == "target" else (noise, part)
    # Noise as the source already fails the residual check; as the target,
    # only the surface check sees it (fitness and residual look perfect).
    match = r"noise\.ply: .*target mostly noise" if noise_is == "target" else "no trustworthy alignment"
    with pytest.raises(RegistrationError, match=match):
        register(source, target)


@pytest.mark.parametrize("wall_mm", [2.0, 2.8])
def test_a_thin_walled_tube_is_a_surface_not_scatter(wall_mm: float) -> None:
    # Both faces of a wall one to two test radii thick (the radius is 1/30 of
    # the diagonal: 1.9 mm here) fall in the wider ball, one in the narrower:
    # counted alone, that is volume. Found on a channel block's model.
    import manifold3d as mf

    outer = mf.Manifold.cube([36.0, 36.0, 28.0], True)
    inner = mf.Manifold.cube([36.0 - 2 * wall_mm, 36.0 - 2 * wall_mm, 40.0], True)
    solid = (outer - inner).to_mesh()
    tube = trimesh.Trimesh(solid.vert_properties[:, :3], solid.tri_verts)
    part = cloud_of(tube, 20000, 11)
    assert scatter_share(part.points, np.random.default_rng(0)) < 0.1
    pose = random_pose(12, float(np.linalg.norm(tube.extents)))
    target = cloud_of(tube, 20000, 13)
    result = register(part.transformed(pose), target)
    # The tube is symmetric (quarter turns, flips): any pose that lays it on itself is right.
    from scipy.spatial import cKDTree

    tree = cKDTree(target.points)
    gap, _ = tree.query(part.transformed(result.transform @ pose).points)
    ideal, _ = tree.query(part.points)  # two samplings of one surface, in the true pose
    assert np.median(gap) < 1.1 * np.median(ideal), (np.median(gap), np.median(ideal))


def test_a_scan_with_some_scattered_outliers_is_still_aligned(bracket: trimesh.Trimesh) -> None:
    # A tenth of the points strays through the box (a scanner's outliers): the
    # points near the source are still mostly on it, and the pose is found.
    size = float(np.linalg.norm(bracket.extents))
    part = cloud_of(bracket, 5000, 3)
    target = PointCloud(points=np.concatenate([cloud_of(bracket, 5000, 4).points, scatter(bracket, 500, 5)]))
    pose = random_pose(6, size)
    result = register(part.transformed(pose), target)
    estimate = result.transform @ pose
    assert rotation_angle_deg(estimate, np.eye(4)) < 0.5
    assert max_displacement(estimate, np.eye(4), part.points) < 0.005 * size


@pytest.mark.parametrize(("layout", "problem"), [("plane", "lie in a plane"), ("line", "lie on a line"),
                                                 ("noisy plane", "lie in a plane")])
def test_flat_clouds_are_refused_naming_the_file(bracket: trimesh.Trimesh, layout: str, problem: str) -> None:
    rng = np.random.default_rng(7)
    rotation = Rotation.random(random_state=8).as_matrix()
    if layout == "line":
        local = np.column_stack([rng.random(800) * 50.0, np.zeros(800), np.zeros(800)])
    else:
        local = np.column_stack([rng.random(800) * 50.0, rng.random(800) * 30.0, np.zeros(800)])
        if layout == "noisy plane":
            local[:, 2] = rng.normal(0.0, 0.2, 800)  # a flat plate seen by a scanner with 0.2 mm noise
    flat = PointCloud(points=local @ rotation.T + [5.0, -3.0, 12.0], source=Path("flat.xyz"))
    part = cloud_of(bracket, 2000, 9)
    for source, target in ((flat, part), (part, flat)):
        with pytest.raises(InputError, match=rf"flat\.xyz: .*{problem}"):
            register(source, target)


def test_a_thin_plate_is_not_flat() -> None:
    # Both sides of a 2 mm plate, 0.05 mm noise, points 0.5 mm apart: thin,
    # but its sides are 40 noise widths apart, so it is a solid and registers.
    # (Sampled coarser than its thickness, neighbourhoods would span both
    # sides and measure the plate itself as noise.)
    plate = trimesh.creation.box([60.0, 40.0, 2.0]).union(
        trimesh.creation.cylinder(radius=3.0, height=2.0).apply_translation([20.0, 10.0, 2.0]))
    source = noisy(cloud_of(plate, 20000, 1), 0.05, 1)
    target = cloud_of(plate, 20000, 2)
    pose = random_pose(3, 30.0)
    result = register(source.transformed(pose), target)
    assert rotation_angle_deg(result.transform @ pose, np.eye(4)) < 1.0


def test_coordinates_past_physical_size_are_refused() -> None:
    points = np.random.default_rng(0).random((500, 3)) * 1e30
    with pytest.raises(InputError, match=r"huge\.xyz: .*beyond any physical size"):
        register(PointCloud(points=points, source=Path("huge.xyz")),
                 PointCloud(points=np.random.default_rng(1).random((500, 3))))
