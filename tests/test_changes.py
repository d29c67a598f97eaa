"""Change detection: known carves and additions recovered, coverage never counted as change."""

from __future__ import annotations

import manifold3d as mf
import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from core.changes.detect import ChangeResult, detect_changes
from core.errors import InputError
from core.types import Geometry, PointCloud

NOISE_MM = 0.1
#: Recovered volumes must lie within this fraction of the truth (the issue's bar).
VOLUME_TOLERANCE = 0.20


def turntable_scan(mesh: trimesh.Trimesh, pose: np.ndarray, *, noise: float = NOISE_MM,
                   seed: int = 0, pixels: int = 90, views: int = 6) -> PointCloud:
    """Ray-cast ``mesh`` placed by ``pose`` from cameras circling it, noise along the rays.

    The cameras look down at 25 and 60 degrees, so the face the object rests
    on is never seen, as on a turntable. Returns the cloud in the turntable
    frame without normals (the change detector must estimate them).
    """
    import open3d as o3d

    rng = np.random.default_rng(seed)
    placed = mesh.copy().apply_transform(pose)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(placed.vertices, np.float32)),
                        o3d.core.Tensor(np.asarray(placed.faces, np.uint32)))
    centre = placed.bounds.mean(axis=0)
    size = float(np.linalg.norm(placed.extents))
    clouds = []
    for k in range(views):
        azimuth = 2 * np.pi * (k + 0.5 * (seed % 2)) / views
        for elevation in np.radians([25.0, 60.0]):
            eye = centre + 2.0 * size * np.array([np.cos(azimuth) * np.cos(elevation),
                                                  np.sin(azimuth) * np.cos(elevation), np.sin(elevation)])
            rays = o3d.t.geometry.RaycastingScene.create_rays_pinhole(
                fov_deg=32.0, center=centre.tolist(), eye=eye.tolist(), up=[0, 0, 1],
                width_px=pixels, height_px=pixels)
            ans = scene.cast_rays(rays)
            t = ans["t_hit"].numpy().reshape(-1)
            hit = np.isfinite(t)
            r = rays.numpy().reshape(-1, 6)[hit]
            direction = r[:, 3:] / np.linalg.norm(r[:, 3:], axis=1, keepdims=True)
            points = r[:, :3] + r[:, 3:] * t[hit, None]
            normals = ans["primitive_normals"].numpy().reshape(-1, 3)[hit]
            # Grazing rays return nothing on a real scanner.
            seen = np.abs(np.einsum("ij,ij->i", normals, direction)) > 0.25
            jitter = rng.normal(0.0, noise, int(seen.sum()))[:, None] * direction[seen]
            clouds.append(points[seen] + jitter)
    return PointCloud(points=np.concatenate(clouds))


def normal_noise(mesh: trimesh.Trimesh, pose: np.ndarray, scan: PointCloud) -> float:
    """Robust sigma (1.4826 MAD) of the scan's true distances to ``mesh`` placed by ``pose``."""
    import open3d as o3d

    placed = mesh.copy().apply_transform(pose)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(placed.vertices, np.float32)),
                        o3d.core.Tensor(np.asarray(placed.faces, np.uint32)))
    d = scene.compute_signed_distance(o3d.core.Tensor(scan.points.astype(np.float32))).numpy()
    return float(1.4826 * np.median(np.abs(d - np.median(d))))


def pose_of(euler_deg, shift) -> np.ndarray:
    pose = np.eye(4)
    pose[:3, :3] = Rotation.from_euler("xyz", euler_deg, degrees=True).as_matrix()
    pose[:3, 3] = shift
    return pose


def trimesh_of(solid: mf.Manifold) -> trimesh.Trimesh:
    mesh = solid.to_mesh()
    return trimesh.Trimesh(np.asarray(mesh.vert_properties)[:, :3], np.asarray(mesh.tri_verts))


def block(size=(40.0, 30.0, 16.0)) -> mf.Manifold:
    """A box standing on z = 0, centred in x and y, with a corner notch so its pose is unique."""
    box = mf.Manifold.cube(size, center=True).translate((0.0, 0.0, size[2] / 2))
    notch = mf.Manifold.cube((8.0, 8.0, size[2] + 2.0)).translate(
        (size[0] / 2 - 8.0, size[1] / 2 - 8.0, -1.0))
    return box - notch


def cap_carve(solid: mf.Manifold, top_z: float, depth: float, radius: float,
              xy=(4.0, -3.0)) -> tuple[mf.Manifold, float]:
    """Carve a spherical cap of ``depth`` into the top face; returns (solid, removed volume)."""
    centre = (xy[0], xy[1], top_z + radius - depth)
    carved = solid - mf.Manifold.sphere(radius, 96).translate(centre)
    return carved, solid.volume() - carved.volume()


# The reference poses: the old version sits upright; the new one is scanned
# turned and shifted, so registration-space transforms are non-trivial.
POSE_OLD = np.eye(4)
POSE_NEW = pose_of([0.0, 0.0, 37.0], [6.0, -4.0, 0.0])


def detect(reference: Geometry, new_mesh: trimesh.Trimesh, *, pose=POSE_NEW, seed: int = 1,
           **kwargs) -> ChangeResult:
    scan = turntable_scan(new_mesh, pose, seed=seed)
    return detect_changes(reference, scan, transform=np.linalg.inv(pose), **kwargs)


@pytest.fixture(scope="module")
def box():
    solid = block()
    return solid, trimesh_of(solid)


@pytest.fixture(scope="module")
def box_scan_reference(box):
    _, mesh = box
    return Geometry(path=None, cloud=turntable_scan(mesh, POSE_OLD, seed=0))


@pytest.mark.parametrize("reference_kind", ["mesh", "cloud"])
def test_removed_cap_found_with_volume(box, box_scan_reference, reference_kind):
    solid, mesh = box
    carved, truth = cap_carve(solid, 16.0, depth=3.0, radius=8.0)
    reference = Geometry(path=None, mesh=mesh) if reference_kind == "mesh" else box_scan_reference
    result = detect(reference, trimesh_of(carved))
    assert [r.kind for r in result.regions] == ["removed"]
    region = result.regions[0]
    assert region.volume == pytest.approx(truth, rel=VOLUME_TOLERANCE)
    assert region.max_depth == pytest.approx(3.0, abs=0.3)
    # The centroid lies over the carve, below the old top face.
    assert np.allclose(region.centroid[:2], (4.0, -3.0), atol=1.0)
    assert region.centroid[2] < 16.0
    assert region.mean_distance < 0


@pytest.mark.parametrize("reference_kind", ["mesh", "cloud"])
def test_added_boss_found_with_volume(box, box_scan_reference, reference_kind):
    solid, mesh = box
    boss = mf.Manifold.cube((10.0, 8.0, 2.5), center=True).translate((-8.0, 5.0, 16.0 + 1.25))
    grown = solid + boss
    truth = grown.volume() - solid.volume()
    reference = Geometry(path=None, mesh=mesh) if reference_kind == "mesh" else box_scan_reference
    result = detect(reference, trimesh_of(grown))
    assert [r.kind for r in result.regions] == ["added"]
    region = result.regions[0]
    assert region.volume == pytest.approx(truth, rel=VOLUME_TOLERANCE)
    assert region.max_depth == pytest.approx(2.5, abs=0.3)
    assert region.mean_distance > 0


@pytest.mark.parametrize("reference_kind", ["mesh", "cloud"])
def test_unchanged_pair_in_another_pose_gives_no_region(box, box_scan_reference, reference_kind):
    _, mesh = box
    reference = Geometry(path=None, mesh=mesh) if reference_kind == "mesh" else box_scan_reference
    result = detect(reference, mesh)
    assert result.regions == ()
    assert (result.region == -1).all()
    assert result.level_of_detection > 0


def holed_part() -> mf.Manifold:
    """A plate with a through hole and a blind pocket: interiors only some poses see."""
    plate = mf.Manifold.cube((44.0, 32.0, 10.0), center=True).translate((0.0, 0.0, 5.0))
    through = mf.Manifold.cylinder(14.0, 4.0, 4.0, 48).translate((-10.0, 0.0, -2.0))
    pocket = mf.Manifold.cube((10.0, 10.0, 6.0), center=True).translate((10.0, 0.0, 10.0))
    return plate - through - pocket


def test_coverage_differences_give_no_region():
    mesh = trimesh_of(holed_part())
    # Upright, then on its side and turned: different faces hidden, the
    # hole and the pocket seen from different sides.
    reference = Geometry(path=None, cloud=turntable_scan(mesh, POSE_OLD, seed=0))
    side = pose_of([90.0, 0.0, 25.0], [0.0, 0.0, 16.0])
    result = detect(reference, mesh, pose=side, seed=3)
    assert result.regions == ()
    # The bottom face the reference never saw is "no data", not change.
    p, nz = result.aligned_points, result.aligned_normals[:, 2]
    bottom = (p[:, 2] < 0.5) & (nz < -0.9) & (np.abs(p[:, 0]) < 20.0) & (np.abs(p[:, 1]) < 14.0)
    assert bottom.sum() > 100
    assert np.isnan(result.distance[bottom]).mean() > 0.95


def test_aligned_points_keep_input_order(box):
    _, mesh = box
    scan = turntable_scan(mesh, POSE_NEW, seed=2)
    truth = np.linalg.inv(POSE_NEW)
    result = detect_changes(Geometry(path=None, mesh=mesh), scan, transform=truth)
    expected = scan.points @ truth[:3, :3].T + truth[:3, 3]
    # The stable-part refinement may nudge the pose by a fraction of the noise.
    assert np.abs(result.aligned_points - expected).max() < 0.5 * NOISE_MM
    assert result.distance.shape == result.region.shape == (len(scan),)
    data = result.to_dict()
    assert set(data) >= {"transform", "rmse", "level_of_detection", "units", "regions"}
    assert np.asarray(data["transform"]).shape == (4, 4)


def test_scale_free_in_metres(box):
    """The same carve in metres: same regions, volume scaled by 1e-9."""
    solid, _ = box
    carved, truth = cap_carve(solid, 16.0, depth=3.0, radius=8.0)
    to_m = np.diag([1e-3, 1e-3, 1e-3, 1.0])
    old_m = trimesh_of(solid).apply_transform(to_m)
    new_m = trimesh_of(carved).apply_transform(to_m)
    pose = POSE_NEW.copy()
    pose[:3, 3] *= 1e-3
    scan = turntable_scan(new_m, pose, noise=NOISE_MM * 1e-3, seed=1)
    result = detect_changes(Geometry(path=None, mesh=old_m), scan, transform=np.linalg.inv(pose))
    assert [r.kind for r in result.regions] == ["removed"]
    assert result.regions[0].volume == pytest.approx(truth * 1e-9, rel=VOLUME_TOLERANCE)
    assert result.level_of_detection < 1e-3 * NOISE_MM * 3


def test_tolerance_override(box):
    solid, mesh = box
    carved, _ = cap_carve(solid, 16.0, depth=3.0, radius=8.0)
    # A tolerance deeper than the carve hides it.
    result = detect(Geometry(path=None, mesh=mesh), trimesh_of(carved), tolerance=3.5)
    assert result.regions == ()
    assert result.level_of_detection == 3.5


def test_registration_core_is_used_without_a_transform(box):
    solid, mesh = box
    carved, _ = cap_carve(solid, 16.0, depth=3.0, radius=8.0)
    scan = turntable_scan(trimesh_of(carved), POSE_NEW, seed=4)
    result = detect_changes(Geometry(path=None, mesh=mesh), scan, seed=0)
    rot_err = Rotation.from_matrix(result.transform[:3, :3] @ POSE_NEW[:3, :3]).magnitude()
    assert np.degrees(rot_err) < 0.5
    assert [r.kind for r in result.regions] == ["removed"]
    assert result.registration is not None


def test_bad_inputs_raise_input_error(box):
    _, mesh = box
    reference = Geometry(path=None, mesh=mesh)
    with pytest.raises(InputError, match="at least"):
        detect_changes(reference, PointCloud(points=np.zeros((5, 3))), transform=np.eye(4))
    scan = turntable_scan(mesh, POSE_OLD, seed=0)
    with pytest.raises(InputError, match="tolerance"):
        detect_changes(reference, scan, transform=np.eye(4), tolerance=-1.0)
    with pytest.raises(InputError, match="transform"):
        detect_changes(reference, scan, transform=np.eye(3))
    holed = scan.points.copy()
    holed[7] = np.nan
    with pytest.raises(InputError, match="non-finite"):
        detect_changes(reference, PointCloud(points=holed), transform=np.eye(4))
    with pytest.raises(InputError, match="non-finite"):
        detect_changes(Geometry(path=None, cloud=PointCloud(points=holed)), scan, transform=np.eye(4))
    with pytest.raises(InputError, match="too few"):
        detect_changes(Geometry(path=None, cloud=PointCloud(points=scan.points[:10])), scan,
                       transform=np.eye(4))


@pytest.mark.parametrize("reference_kind", ["mesh", "cloud"])
def test_deep_carve_found_at_half_millimetre_noise(box, reference_kind):
    """0.5 mm noise, several times the point spacing: the carve is still one removed region."""
    solid, mesh = box
    carved, truth = cap_carve(solid, 16.0, depth=4.0, radius=8.0)
    reference = Geometry(path=None, mesh=mesh) if reference_kind == "mesh" else \
        Geometry(path=None, cloud=turntable_scan(mesh, POSE_OLD, noise=0.5, seed=0))
    scan = turntable_scan(trimesh_of(carved), POSE_NEW, noise=0.5, seed=1)
    result = detect_changes(reference, scan, transform=np.linalg.inv(POSE_NEW))
    # The estimated noise is the scanner's normal to the surface (the
    # noise is along the rays), not a fraction of it.
    assert result.noise["sigma_scan"] == pytest.approx(normal_noise(trimesh_of(carved), POSE_NEW, scan),
                                                       rel=0.2)
    assert [r.kind for r in result.regions] == ["removed"]
    assert result.regions[0].volume == pytest.approx(truth, rel=VOLUME_TOLERANCE)


def _plane(rng: np.random.Generator, count: int, half_mm: float, z_mm: float,
           sigma_mm: float = 0.05) -> np.ndarray:
    xy = rng.uniform(-half_mm, half_mm, (count, 2))
    return np.column_stack([xy, z_mm + rng.normal(0.0, sigma_mm, count)])


def test_thin_reference_trace_is_measured_and_flagged():
    """Where a grazing view left the reference a few points per cylinder, the distance is still measured.

    The reference is a plane, one strip of it sampled seventeen times more
    thinly; the scan lies 1 mm above it. Points over the dense part are
    measured normally, points over the thin strip from the thin trace
    (flagged), points where the reference has nothing stay NaN.
    """
    from core.changes.m3c2 import compare_clouds

    rng = np.random.default_rng(7)
    dense = _plane(rng, 40_000, 10.0, 0.0)
    dense = dense[(dense[:, 0] < 2.0) | (dense[:, 0] > 4.0)]
    dense = dense[dense[:, 0] < 8.0]  # nothing at all beyond x = 8
    strip = _plane(rng, 2400, 10.0, 0.0)  # about one point per cylinder
    strip = strip[(strip[:, 0] >= 2.0) & (strip[:, 0] <= 4.0)]
    reference = np.vstack([dense, strip])
    scan = _plane(rng, 40_000, 10.0, 1.0)
    up = np.tile([0.0, 0.0, 1.0], (len(scan), 1))
    out = compare_clouds(scan, up, reference, np.tile([0.0, 0.0, 1.0], (len(reference), 1)),
                         radius=0.25, max_depth=3.0, sigma_scan=0.05, sigma_reference=0.05)
    x = scan[:, 0]
    normal = (x < 1.5) & (x > -9.5)
    over_strip = (x > 2.5) & (x < 3.5)
    beyond = x > 8.5
    assert np.nanmedian(np.abs(out.distance[normal] - 1.0)) < 0.05
    assert not out.thin[normal].any()
    measured = ~np.isnan(out.distance[over_strip])
    assert measured.mean() > 0.5
    assert out.thin[over_strip][measured].mean() > 0.6
    assert np.median(np.abs(out.distance[over_strip][measured] - 1.0)) < 0.1
    assert np.isnan(out.distance[beyond]).all()


def test_thin_traces_alone_make_no_region():
    """Changed points measured only on a thin trace extend regions; on their own they are dropped."""
    from core.changes.regions import group_regions

    rng = np.random.default_rng(3)
    points = _plane(rng, 20_000, 10.0, 0.0, sigma_mm=0.0)
    distance = np.where(np.hypot(points[:, 0] - 4.0, points[:, 1]) < 3.0, 1.0, 0.0)
    changed = distance > 0.5
    footprint = np.full(len(points), (20.0 * 20.0) / len(points))
    args = dict(link_radius=0.4, min_area=2.0, min_points=12)
    _, all_seeds = group_regions(points, distance, changed, footprint, distance, **args)
    _, no_seeds = group_regions(points, distance, changed, footprint, distance,
                                seeds=np.zeros(len(points), dtype=bool), **args)
    half = points[:, 0] < 4.0
    _, half_seeds = group_regions(points, distance, changed, footprint, distance, seeds=half, **args)
    assert len(all_seeds) == 1 and len(no_seeds) == 0
    assert len(half_seeds) == 1 and half_seeds[0].points == all_seeds[0].points
