"""core.capture.triangulation and core.capture.calibration: known geometry in, the same geometry out."""

from __future__ import annotations

import numpy as np
import pytest

from core.capture.calibration import CameraIntrinsics, LaserPlane, ScannerCalibration, TurntableAxis
from core.capture.triangulation import (
    camera_to_turntable,
    fit_axis,
    fit_plane,
    intersect_plane,
    pixel_rays,
    project_points,
    rotation_about,
    stripe_peaks,
    triangulate_view,
)

CAMERA = CameraIntrinsics(fx=800.0, fy=810.0, cx=159.3, cy=120.7, width=320, height=240)


def _calibration(rng: np.random.Generator) -> ScannerCalibration:
    # Camera 300 mm in front of the axis, looking slightly down at it.
    down = np.radians(5.0 + rng.uniform(-1, 1))
    axis_dir = np.array([0.0, -np.cos(down), np.sin(down)])
    axis = TurntableAxis(origin_mm=np.array([1.0, 25.0, 300.0]), direction=axis_dir)
    laser = LaserPlane.through(axis.origin_mm, np.array([np.cos(0.4), 0.0, np.sin(0.4)]))
    return ScannerCalibration(camera=CAMERA, lasers={1: laser}, axis=axis)


def test_stripe_peak_recovers_subpixel_centre() -> None:
    rng = np.random.default_rng(1)
    h, w = 50, 200
    centres = rng.uniform(20, 180, size=h)
    cols = np.arange(w)[None, :]
    sigma_px = 1.2
    image = 150 * np.exp(-0.5 * ((cols - centres[:, None]) / sigma_px) ** 2) + rng.normal(0, 1.0, (h, w))
    image[10] = rng.normal(0, 1.0, w)  # a row without stripe
    rows, found, peak = stripe_peaks(image, threshold=30.0)
    assert 10 not in rows and len(rows) == h - 1
    err = found - centres[rows]
    assert np.max(np.abs(err)) < 0.1, f"sub-pixel error {np.max(np.abs(err)):.3f} px"
    assert np.all(peak > 100)


def test_stripe_peaks_rejects_bad_shape() -> None:
    with pytest.raises(ValueError):
        stripe_peaks(np.zeros(5), threshold=1.0)


def test_ray_plane_intersection_reprojects() -> None:
    rng = np.random.default_rng(2)
    cal = _calibration(rng)
    plane = cal.lasers[1]
    u = rng.uniform(0, 320, 100)
    v = rng.uniform(0, 240, 100)
    pts, ok = intersect_plane(pixel_rays(u, v, CAMERA), plane)
    assert ok.all()
    np.testing.assert_allclose(pts @ plane.normal, plane.distance_mm, atol=1e-9)
    np.testing.assert_allclose(project_points(pts, CAMERA), np.column_stack([u, v]), atol=1e-9)


def test_grazing_rays_give_no_point() -> None:
    plane = LaserPlane(normal=np.array([1.0, 0.0, 0.0]), distance_mm=10.0)
    _, ok = intersect_plane(np.array([[0.0, 0.0, 1.0], [0.01, 0.0, 1.0], [1.0, 0.0, 1.0], [-1.0, 0, 1]]), plane)
    assert ok.tolist() == [False, False, True, False]


def test_turntable_rotation_undoes_the_table_angle() -> None:
    rng = np.random.default_rng(3)
    cal = _calibration(rng)
    cam_from_tt = cal.camera_from_turntable()
    np.testing.assert_allclose(cam_from_tt[:3, :3] @ cam_from_tt[:3, :3].T, np.eye(3), atol=1e-12)
    body = rng.uniform(-20, 20, (50, 3)) + np.array([0.0, 0.0, 25.0])          # workpiece points, turntable frame
    for angle in (0.0, 37.5, -120.0, 400.0):
        turned = body @ rotation_about(np.array([0, 0, 1.0]), angle).T
        seen = turned @ cam_from_tt[:3, :3].T + cam_from_tt[:3, 3]
        np.testing.assert_allclose(camera_to_turntable(seen, cal, angle), body, atol=1e-9)


def test_triangulate_view_of_a_rendered_stripe() -> None:
    """A synthetic stripe drawn where the laser plane cuts a cylinder comes back on the cylinder."""
    rng = np.random.default_rng(4)
    cal = _calibration(rng)
    plane = cal.lasers[1]
    # For each row, find the column where that pixel's ray meets the plane on the
    # cylinder of radius 20 mm (front side), by a fine search along the row.
    u_fine = np.arange(0.0, CAMERA.width - 1, 0.02)
    image = np.zeros((CAMERA.height, CAMERA.width))
    cols = np.arange(CAMERA.width)
    for row in range(CAMERA.height):
        pts_cam, ok = intersect_plane(pixel_rays(u_fine, np.full_like(u_fine, row), CAMERA), plane)
        tt = camera_to_turntable(np.nan_to_num(pts_cam), cal, 0.0)
        radius = np.where(ok, np.hypot(tt[:, 0], tt[:, 1]), np.inf)
        if not 5 < np.median(tt[:, 2]) < 50:
            continue
        best = int(np.argmin(np.abs(radius - 20.0)))
        if abs(radius[best] - 20.0) < 0.02:
            image[row] = 200 * np.exp(-0.5 * ((cols - u_fine[best]) / 1.0) ** 2)
    pts, pixels, _ = triangulate_view(image, cal, 1, 0.0, threshold=50.0)
    assert len(pts) > 50
    radius = np.hypot(pts[:, 0], pts[:, 1])
    assert np.max(np.abs(radius - 20.0)) < 0.1, f"radius error {np.max(np.abs(radius - 20)):.3f} mm"
    assert pixels.shape == (len(pts), 2)


def test_fit_plane_recovers_a_plane() -> None:
    rng = np.random.default_rng(5)
    normal = np.array([0.3, -0.2, 0.93])
    normal /= np.linalg.norm(normal)
    basis = np.linalg.svd(normal[None])[2][1:]
    pts = rng.uniform(-50, 50, (400, 2)) @ basis + 12.0 * normal + rng.normal(0, 0.01, (400, 1)) * normal
    plane = fit_plane(pts)
    assert plane.angle_to_deg(LaserPlane(normal, 12.0)) < 0.01
    assert abs(abs(plane.distance_mm) - 12.0) < 0.01
    with pytest.raises(ValueError):
        fit_plane(np.outer(np.arange(5.0), [1.0, 2.0, 3.0]))


def test_fit_axis_recovers_a_known_axis() -> None:
    rng = np.random.default_rng(6)
    cal = _calibration(rng)
    cam_from_tt = cal.camera_from_turntable()
    body = np.array([[10.0, 5.0, 30.0], [-15.0, 8.0, 12.0], [3.0, -20.0, 45.0]])
    angles = np.arange(-40.0, 41.0, 10.0)
    tracks = np.stack([np.stack([cam_from_tt[:3, :3] @ (rotation_about(np.array([0, 0, 1.0]), a) @ p)
                                 + cam_from_tt[:3, 3] for a in angles]) for p in body])
    tracks += rng.normal(0, 0.01, tracks.shape)
    axis = fit_axis(tracks, body[:, 2], up_hint=np.array([0.0, -1.0, 0.0]))
    angle = np.degrees(np.arccos(np.clip(axis.direction @ cal.axis.direction, -1, 1)))
    assert angle < 0.1
    assert np.linalg.norm(axis.origin_mm - cal.axis.origin_mm) < 0.2


def test_calibration_round_trips_through_a_dict() -> None:
    cal = _calibration(np.random.default_rng(7))
    again = ScannerCalibration.from_dict(cal.to_dict())
    assert again.digest() == cal.digest()
    np.testing.assert_allclose(again.camera_from_turntable(), cal.camera_from_turntable())
    bad = cal.to_dict()
    bad["camera"]["fx"] = -1
    with pytest.raises(ValueError):
        ScannerCalibration.from_dict(bad)
