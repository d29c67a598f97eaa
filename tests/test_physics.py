"""Turntable scanner physics: what the simulated sensor sees and how noisy it is."""

from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest
import trimesh

from simulators.clock import Clock, FakeClock, SystemClock
from simulators.physics import (
    NOISE_PROFILES,
    NoiseModel,
    SensorGeometry,
    TurntableBench,
    random_rest_pose,
    simulate_scan,
)

# A small sensor keeps the tests fast: 160 x 120 rays per view.
SMALL = SensorGeometry(width_px=160, height_px=120)


def _signed_distance(mesh: trimesh.Trimesh, points: np.ndarray) -> np.ndarray:
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(mesh.vertices.astype(np.float32), mesh.faces.astype(np.uint32))
    return scene.compute_signed_distance(points.astype(np.float32)).numpy().astype(np.float64)


def _robust_sigma(values: np.ndarray) -> float:
    return float(1.4826 * np.median(np.abs(values - np.median(values))))


@pytest.fixture(scope="module")
def ball() -> trimesh.Trimesh:
    """A 40 mm ball resting on the table."""
    return trimesh.creation.icosphere(subdivisions=5, radius=20.0).apply_translation([0, 0, 20])


@pytest.fixture(scope="module")
def block() -> trimesh.Trimesh:
    return trimesh.creation.box(bounds=[[-15, -10, 0], [15, 10, 25]])


def test_random_rest_pose_rests_on_the_table_centred_on_the_axis(block: trimesh.Trimesh) -> None:
    upside_down = 0
    for seed in range(20):
        pose = random_rest_pose(block, np.random.default_rng(seed))
        rot = pose[:3, :3]
        np.testing.assert_allclose(rot @ rot.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(rot) == pytest.approx(1.0)
        placed = block.copy().apply_transform(pose)
        assert placed.bounds[0, 2] == pytest.approx(0.0, abs=1e-9)
        np.testing.assert_allclose(placed.bounds[:, :2].mean(axis=0), 0.0, atol=1e-9)
        upside_down += rot[2, 2] < 0  # the model's up now points down
    assert upside_down > 0
    again = random_rest_pose(block, np.random.default_rng(7))
    np.testing.assert_array_equal(again, random_rest_pose(block, np.random.default_rng(7)))


def test_ideal_view_lies_on_the_surface_and_only_on_visible_faces(block: trimesh.Trimesh) -> None:
    bench = TurntableBench(block, noise="ideal", sensor=SMALL)
    view = bench.capture_view(30.0)
    assert len(view.points) > 500
    distance = _signed_distance(block, view.points)
    assert np.abs(distance).max() < 1e-3  # float32 ray casting at ~200 mm
    # Every point is on a face that faces the camera (occlusion, no back faces).
    _, _, face = trimesh.proximity.closest_point(block, view.points)
    facing = np.einsum("ij,ij->i", block.face_normals[face], view.camera_mm - view.points)
    assert (facing > 0).all()
    # The range image agrees with the points.
    rows, cols = view.pixels.T
    np.testing.assert_allclose(np.linalg.norm(view.points - view.camera_mm, axis=1),
                               view.range_mm[rows, cols])
    # Nearly every return gets a normal (only isolated pixels have no neighbourhood).
    returns = int(np.isfinite(view.range_mm).sum())
    assert len(view.points) <= returns and len(view.points) > 0.99 * returns


def test_table_and_hidden_bottom_give_no_points(block: trimesh.Trimesh) -> None:
    # A wide flat sensor angle sees lots of table around the block.
    cloud = TurntableBench(block, noise="nextengine-wide", sensor=SMALL, seed=3).scan(views=4)
    assert cloud.points[:, 2].min() > SMALL.table_mask_mm
    # The bottom face (z = 0) is on the table: nothing reports a downward normal there.
    assert (cloud.normals[:, 2] > -0.5).all()


def test_scan_merges_views_in_the_turntable_frame(ball: trimesh.Trimesh) -> None:
    cloud = TurntableBench(ball, noise="ideal", sensor=SMALL).scan(views=6)
    view = cloud.fields["view"]
    assert view.dtype == np.int32
    assert set(np.unique(view)) == set(range(6))
    assert np.abs(_signed_distance(ball, cloud.points)).max() < 1e-3
    # Six views all round: points on every side of the axis.
    azimuth = np.degrees(np.arctan2(cloud.points[:, 1], cloud.points[:, 0]))
    assert np.histogram(azimuth, bins=12, range=(-180, 180))[0].min() > 0


def test_estimated_normals_follow_the_surface(ball: trimesh.Trimesh) -> None:
    view = TurntableBench(ball, noise="nextengine-macro", sensor=SMALL, seed=1).capture_view(0.0)
    true = view.points - [0, 0, 20]
    true /= np.linalg.norm(true, axis=1, keepdims=True)
    angle = np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", true, view.normals), -1, 1)))
    assert np.median(angle) < 10.0
    # They face the camera, as a scanner's normals do.
    assert (np.einsum("ij,ij->i", view.normals, view.camera_mm - view.points) > 0).all()


@pytest.mark.parametrize("profile", ["nextengine-macro", "nextengine-wide", "digitizer"])
def test_noise_matches_the_profile(ball: trimesh.Trimesh, profile: str) -> None:
    sigma = NOISE_PROFILES[profile].range_sigma_mm
    cloud = TurntableBench(ball, noise=profile, sensor=SMALL, seed=5).scan(views=4)
    residual = _signed_distance(ball, cloud.points)
    # Perpendicular to the surface the noise is σ, a little more at grazing angles.
    assert _robust_sigma(residual) == pytest.approx(sigma, rel=0.3)


def test_seeded_and_repeatable(ball: trimesh.Trimesh) -> None:
    a = TurntableBench(ball, sensor=SMALL, seed=11).capture_view(45.0)
    b = TurntableBench(ball, sensor=SMALL, seed=11).capture_view(45.0)
    c = TurntableBench(ball, sensor=SMALL, seed=12).capture_view(45.0)
    np.testing.assert_array_equal(a.points, b.points)
    assert not np.array_equal(a.range_mm, c.range_mm, equal_nan=True)


def test_grazing_dropout_outliers_and_quantisation(ball: trimesh.Trimesh) -> None:
    model = NoiseModel(range_sigma_mm=0.0, grazing_sigma_gain=0.0, grazing_dropout_deg=45.0,
                       dropout_ramp_deg=0.0, outlier_fraction=0.05, outlier_range_mm=3.0,
                       quantisation_mm=0.25)
    view = TurntableBench(ball, noise=model, sensor=SMALL, seed=2).capture_view(0.0)
    rows, cols = view.pixels.T
    ranges = view.range_mm[rows, cols]
    np.testing.assert_allclose(ranges / 0.25, np.round(ranges / 0.25), atol=1e-6)
    residual = _signed_distance(ball, view.points)
    far = np.abs(residual) > 0.3  # beyond half a quantisation step along the ray
    assert 0.02 < far.mean() < 0.08
    # Points that are not outliers were all seen within 45° of head on.
    normal = view.points[~far] - [0, 0, 20]
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    ray = view.points[~far] - view.camera_mm
    ray /= np.linalg.norm(ray, axis=1, keepdims=True)
    incidence = np.degrees(np.arccos(-np.einsum("ij,ij->i", normal, ray)))
    assert incidence.max() < 46.0


def test_laser_shadow_hides_part_of_a_hole() -> None:
    # A deep narrow slot across the laser's offset: the camera alone would see more of its
    # walls and floor than camera and laser together.
    import manifold3d

    from core.mesh.solid import from_manifold

    solid = manifold3d.Manifold.cube([40, 40, 20], center=False).translate([-20, -20, 0])
    slot = manifold3d.Manifold.cube([40, 4, 15], center=False).translate([-20, -2, 5.01])
    part = from_manifold(solid - slot)
    lit = TurntableBench(part, noise="ideal", sensor=SMALL).capture_view(0.0)
    unlit = TurntableBench(part, noise="ideal",
                           sensor=SensorGeometry(width_px=160, height_px=120, laser_baseline_mm=0.0)
                           ).capture_view(0.0)
    assert len(lit.points) < len(unlit.points)


def test_simulate_scan_returns_the_pose(block: trimesh.Trimesh) -> None:
    cloud, pose = simulate_scan(block, views=4, profile="ideal", seed=3,
                                sensor=None)
    placed = block.copy().apply_transform(pose)
    assert np.abs(_signed_distance(placed, cloud.points)).max() < 1e-3
    again, pose2 = simulate_scan(block, views=4, profile="ideal", seed=3)
    np.testing.assert_array_equal(pose, pose2)
    np.testing.assert_array_equal(cloud.points, again.points)


def test_fitting_sensor_scales_with_the_part() -> None:
    small = trimesh.creation.icosphere(subdivisions=4, radius=5.0).apply_translation([0, 0, 5])
    large = small.copy().apply_scale(10.0)
    n_small = len(TurntableBench(small, noise="ideal",
                                 sensor=SensorGeometry.fitting(small, width_px=160, height_px=120)
                                 ).capture_view(0).points)
    n_large = len(TurntableBench(large, noise="ideal",
                                 sensor=SensorGeometry.fitting(large, width_px=160, height_px=120)
                                 ).capture_view(0).points)
    assert n_small == pytest.approx(n_large, rel=0.05)


def test_bad_settings_are_refused(ball: trimesh.Trimesh) -> None:
    with pytest.raises(ValueError, match="unknown noise profile"):
        TurntableBench(ball, noise="laser-pointer")
    with pytest.raises(ValueError, match="outlier_fraction"):
        NoiseModel(outlier_fraction=1.5)
    with pytest.raises(ValueError, match="elevation_deg"):
        SensorGeometry(elevation_deg=95)


def test_fake_clock() -> None:
    clock = FakeClock(start_s=10.0)
    assert isinstance(clock, Clock) and isinstance(SystemClock(), Clock)
    clock.sleep(2.5)
    clock.advance(1.0)
    assert clock.monotonic() == pytest.approx(13.5)
    assert clock.slept_s == pytest.approx(2.5)
    with pytest.raises(ValueError):
        clock.sleep(-1)
