"""Laser-line triangulation: stripe peaks, camera rays, laser planes, turntable.

Flat free functions on numpy arrays. The pipeline for one view is::

    diff = laser_on - laser_off                      (h, w) float
    rows, cols = stripe_peaks(diff, ...)             sub-pixel column per row
    rays = pixel_rays(cols, rows, camera)            (m, 3) camera frame
    pts, ok = intersect_plane(rays, plane)           (m, 3) camera frame, mm
    pts_tt = camera_to_turntable(pts, cal, angle)    (m, 3) turntable frame, mm

Angles follow the firmware's convention: a positive move turns the table
(and the workpiece on it) counter-clockwise seen from above, i.e. by
``+angle`` about the axis direction. A point seen at table angle ``a`` is
therefore rotated by ``-a`` to bring it back to the workpiece's angle-0 frame.
"""

from __future__ import annotations

import numpy as np

from core.capture.calibration import CameraIntrinsics, LaserPlane, ScannerCalibration, TurntableAxis

#: Rays closer to parallel with a laser plane than this (|cos|) give no point:
#: the intersection is too sensitive to a pixel's error there.
MIN_RAY_PLANE_COS = 0.05


def stripe_peaks(diff: np.ndarray, *, threshold: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The laser stripe's sub-pixel column in each image row.

    For each row, the brightest column of ``diff`` is found; rows whose peak
    is below ``threshold`` give nothing. The sub-pixel offset is the vertex
    of a parabola through the logarithms of the peak and its two neighbours
    (the "Gaussian three-point" estimator), which is exact for a Gaussian
    stripe profile; a plain centre of mass is biased by up to a tenth of a
    pixel when the stripe is only a couple of pixels wide.

    Parameters
    ----------
    diff : (h, w) float or int
        Laser-on minus laser-off frame.
    threshold : float
        Minimum peak intensity (the frame's units) for a row to count.

    Returns
    -------
    rows : (m,) int64
    cols : (m,) float64
        Sub-pixel column (pixel centres at integer values).
    peak : (m,) float64
        Peak intensity of each row's stripe.
    """
    img = np.asarray(diff, dtype=np.float64)
    if img.ndim != 2:
        raise ValueError(f"diff must be (h, w), got shape {img.shape}")
    h, w = img.shape
    argmax = np.argmax(img, axis=1)
    peak = img[np.arange(h), argmax]
    rows = np.nonzero(peak >= threshold)[0]
    centre = argmax[rows]
    left = img[rows, np.clip(centre - 1, 0, w - 1)]
    right = img[rows, np.clip(centre + 1, 0, w - 1)]
    # Noise can push a neighbour to or below zero; the floor keeps the logarithm finite.
    floor = 1e-3 * peak[rows]
    lnl, ln0, lnr = (np.log(np.maximum(v, floor)) for v in (left, peak[rows], right))
    curvature = lnl - 2.0 * ln0 + lnr
    offset = np.where(curvature < 0, 0.5 * (lnl - lnr) / np.where(curvature < 0, curvature, -1.0), 0.0)
    at_edge = (centre == 0) | (centre == w - 1)
    offset = np.where(at_edge, 0.0, np.clip(offset, -0.5, 0.5))
    return rows.astype(np.int64), centre + offset, peak[rows]


def pixel_rays(cols: np.ndarray, rows: np.ndarray, camera: CameraIntrinsics) -> np.ndarray:
    """Camera-frame ray directions through pixel positions.

    Parameters
    ----------
    cols, rows : (m,) float
        Pixel coordinates (column ``u``, row ``v``), pixel centres at integers.

    Returns
    -------
    (m, 3) float64
        Directions with ``z = 1`` (not unit length), so a point at depth
        ``z`` is ``z * ray``.
    """
    u = np.asarray(cols, dtype=np.float64)
    v = np.asarray(rows, dtype=np.float64)
    return np.column_stack([(u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy, np.ones_like(u)])


def project_points(points: np.ndarray, camera: CameraIntrinsics) -> np.ndarray:
    """Camera-frame points ``(m, 3)`` to pixel coordinates ``(m, 2)`` (column, row)."""
    p = np.asarray(points, dtype=np.float64)
    z = p[:, 2]
    return np.column_stack([camera.fx * p[:, 0] / z + camera.cx, camera.fy * p[:, 1] / z + camera.cy])


def intersect_plane(rays: np.ndarray, plane: LaserPlane) -> tuple[np.ndarray, np.ndarray]:
    """Where camera rays (from the camera centre) meet a plane.

    Parameters
    ----------
    rays : (m, 3) float64
    plane : LaserPlane

    Returns
    -------
    points : (m, 3) float64
        Camera-frame intersections (NaN where ``ok`` is False).
    ok : (m,) bool
        In front of the camera and not grazing the plane.
    """
    r = np.asarray(rays, dtype=np.float64)
    denom = r @ plane.normal
    norms = np.linalg.norm(r, axis=1)
    ok = np.abs(denom) > MIN_RAY_PLANE_COS * norms
    t = np.where(ok, plane.distance_mm / np.where(ok, denom, 1.0), np.nan)
    ok &= t > 0
    points = r * np.where(ok, t, np.nan)[:, None]
    return points, ok


def rotation_about(direction: np.ndarray, angle_deg: float) -> np.ndarray:
    """``(3, 3)`` rotation by ``angle_deg`` about unit ``direction`` (right hand)."""
    k = np.asarray(direction, dtype=np.float64)
    k = k / np.linalg.norm(k)
    a = np.radians(angle_deg)
    cross = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + np.sin(a) * cross + (1.0 - np.cos(a)) * (cross @ cross)


def camera_to_turntable(points_cam: np.ndarray, calibration: ScannerCalibration,
                        angle_deg: float) -> np.ndarray:
    """Camera-frame points seen at table angle ``angle_deg`` into the turntable frame.

    Parameters
    ----------
    points_cam : (m, 3) float64

    Returns
    -------
    (m, 3) float64
        The points in the turntable frame at angle 0 (where the workpiece
        was when the table stood at its origin).
    """
    cam_from_tt = calibration.camera_from_turntable()
    rot, origin = cam_from_tt[:3, :3], cam_from_tt[:3, 3]
    local = (np.asarray(points_cam, dtype=np.float64) - origin) @ rot     # camera -> turntable (angle a)
    undo = rotation_about(np.array([0.0, 0.0, 1.0]), -angle_deg)
    return local @ undo.T


def triangulate_view(diff: np.ndarray, calibration: ScannerCalibration, laser: int, angle_deg: float,
                     *, threshold: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One laser's stripe in one frame difference to turntable-frame points.

    Returns
    -------
    points : (m, 3) float64
        Turntable frame, mm.
    pixels : (m, 2) float64
        Sub-pixel (column, row) each point came from.
    peak : (m,) float64
        Stripe intensity.
    """
    rows, cols, peak = stripe_peaks(diff, threshold=threshold)
    rays = pixel_rays(cols, rows, calibration.camera)
    pts, ok = intersect_plane(rays, calibration.lasers[laser])
    pts_tt = camera_to_turntable(pts[ok], calibration, angle_deg)
    return pts_tt, np.column_stack([cols, rows])[ok], peak[ok]


# -- fitting (used by the calibration routine) ---------------------------------

def fit_plane(points: np.ndarray) -> LaserPlane:
    """Least-squares plane through ``(n, 3)`` points (n >= 3, not collinear)."""
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[0] < 3 or p.shape[1] != 3:
        raise ValueError(f"fit_plane needs (n>=3, 3) points, got {p.shape}")
    centre = p.mean(axis=0)
    _, s, vt = np.linalg.svd(p - centre, full_matrices=False)
    if s[1] <= 1e-12 * max(s[0], 1e-300):
        raise ValueError("points are collinear")
    return LaserPlane.through(centre, vt[2])


def fit_axis(tracks: np.ndarray, heights_mm: np.ndarray, up_hint: np.ndarray) -> TurntableAxis:
    """The rotation axis from points of a rigid body seen at several table angles.

    Each of the ``k`` body points traces a circle about the axis. The axis
    direction is the common normal of those circles' planes; each circle's
    centre lies on the axis; a point's known height above the table carries
    its centre down to the table surface.

    Parameters
    ----------
    tracks : (k, n, 3) float64
        Body point ``i`` at view ``j`` is ``tracks[i, j]`` (n >= 3 views).
    heights_mm : (k,) float64
        Height of each body point above the table top.
    up_hint : (3,) float64
        Roughly "up"; fixes the sign of the direction.

    Returns
    -------
    TurntableAxis
    """
    t = np.asarray(tracks, dtype=np.float64)
    if t.ndim != 3 or t.shape[1] < 3:
        raise ValueError(f"tracks must be (k, n>=3, 3), got {t.shape}")
    # Direction: every track's spread lies in a plane normal to the axis.
    centred = (t - t.mean(axis=1, keepdims=True)).reshape(-1, 3)
    _, _, vt = np.linalg.svd(centred, full_matrices=False)
    z = vt[2] / np.linalg.norm(vt[2])
    if z @ np.asarray(up_hint, dtype=np.float64) < 0:
        z = -z
    # Build a basis of the plane normal to z and fit a circle per track (Kasa fit).
    x = np.cross(z, [1.0, 0.0, 0.0] if abs(z[0]) < 0.9 else [0.0, 1.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    origins = []
    for track, height in zip(t, np.asarray(heights_mm, dtype=np.float64), strict=True):
        u, v, w = track @ x, track @ y, track @ z
        a = np.column_stack([2 * u, 2 * v, np.ones_like(u)])
        (cu, cv, _), *_ = np.linalg.lstsq(a, u * u + v * v, rcond=None)
        centre = cu * x + cv * y + float(np.mean(w)) * z
        origins.append(centre - height * z)
    return TurntableAxis(origin_mm=np.mean(origins, axis=0), direction=z)
