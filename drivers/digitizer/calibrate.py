"""Measuring a Digitizer-style scanner's calibration with a chessboard plate.

The plate (:class:`core.capture.calibration.ChessboardPlate`) stands on the table,
its printed face a little in front of the axis. The table turns it through
a range of angles; at each one (as Horus / BQ Ciclop do):

1. with the lasers off, OpenCV finds the chessboard corners; their pose
   (``solvePnP``) gives the plate's plane in the camera frame;
2. with each laser on, the stripe's pixels on the plate are cast onto that
   plane: points on the laser plane. Because the face is off the axis, the
   stripe sweeps across the laser plane as the plate turns, and a plane
   fit over all angles gives the laser plane;
3. every corner traces a circle about the turntable axis: the circles'
   common normal is the axis direction, their centres lie on the axis, and
   each corner's known height above the table carries them down to the
   table's surface.

Camera intrinsics should be given (a camera calibrated beforehand, e.g.
with a hand-held board): fitted from these views alone
(``cv2.calibrateCamera``), they are only good to a few percent.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from core.capture.calibration import (
    CameraIntrinsics,
    ChessboardPlate,
    LaserPlane,
    ScannerCalibration,
    TurntableAxis,
)
from core.capture.triangulation import (
    fit_axis,
    fit_plane,
    intersect_plane,
    pixel_rays,
    project_points,
    rotation_about,
    stripe_peaks,
)
from drivers.digitizer.camera import Camera
from drivers.digitizer.turntable import TurntableBoard
from drivers.errors import CaptureError

logger = logging.getLogger(__name__)

#: Plate angles used by default. The chessboard is found where it is not too
#: oblique (about +-60 deg); laser lines are used at every angle, because the
#: oblique views put the line far along the laser plane (a wide baseline for its fit).
DEFAULT_ANGLES_DEG = tuple(float(a) for a in range(-80, 81, 10))
#: ``progress(done, total)`` after each table angle's frames are in.
CaptureProgress = Callable[[int, int], None]
#: Stripe points this many pixels (on the plate) from an edge of the plate or
#: of the print are dropped: their pixels mix two brightnesses.
EDGE_MARGIN_PX = 3.0


@dataclass(frozen=True)
class CalibrationReport:
    """A calibration and how well the data fitted it.

    Attributes
    ----------
    calibration : ScannerCalibration
    reprojection_px : float
        RMS corner reprojection error of the adjusted model (all views at once).
    laser_rms_mm : dict of int -> float
        Root median square distance of each laser's plate points from its plane.
    laser_points : dict of int -> int
    views : int
    """

    calibration: ScannerCalibration
    reprojection_px: float
    laser_rms_mm: dict[int, float]
    laser_points: dict[int, int]
    views: int


def _find_corners(frame: np.ndarray, plate: ChessboardPlate) -> np.ndarray | None:
    import cv2

    size = (plate.inner_cols, plate.inner_rows)
    found, corners = cv2.findChessboardCorners(frame, size, flags=cv2.CALIB_CB_ADAPTIVE_THRESH
                                               | cv2.CALIB_CB_NORMALIZE_IMAGE)
    if not found:
        return None
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-4)
    corners = cv2.cornerSubPix(frame, corners, (5, 5), (-1, -1), criteria)
    return corners.reshape(-1, 2).astype(np.float64)


def _solve_pose(corners: np.ndarray, plate: ChessboardPlate, k: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Plate pose in the camera frame, with the corner order made consistent (x right, y up)."""
    import cv2

    obj = plate.object_points()
    for attempt in range(2):
        ok, rvec, tvec = cv2.solvePnP(obj, corners.astype(np.float32), k, None, flags=cv2.SOLVEPNP_ITERATIVE)
        if not ok:
            raise CaptureError("solvePnP failed on the chessboard corners")
        rot = cv2.Rodrigues(rvec)[0]
        # Camera y points down: the pattern's y (up) must have a negative camera-y component.
        if rot[1, 1] < 0 or attempt == 1:
            return rot, tvec.reshape(3), corners
        corners = corners[::-1].copy()   # the finder started at the other end of the board
    raise AssertionError("unreachable")


def _plate_in_turntable(poses: list[tuple[float, np.ndarray, np.ndarray]],
                        cam_from_tt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The plate's one pose in the turntable frame (at angle 0), from its chessboard poses.

    Single-view chessboard poses are noisy in depth and tilt; the plate is
    rigid on the table, so every view's pose is ``Rz(angle)`` of the same
    pose. Averaging it over all views, then turning it by each (precise)
    stepper angle, gives each view's plate plane far more accurately -- and
    also at angles where the chessboard is too oblique to be found.

    Returns
    -------
    rot0 : (3, 3) float64
    t0 : (3,) float64
        Pattern frame -> turntable frame.
    """
    tt_from_cam = np.linalg.inv(cam_from_tt)
    z = np.array([0.0, 0.0, 1.0])
    rots, trans = [], []
    for angle, rot, t in poses:
        undo = rotation_about(z, -angle)
        rots.append(undo @ tt_from_cam[:3, :3] @ rot)
        trans.append(undo @ (tt_from_cam[:3, :3] @ t + tt_from_cam[:3, 3]))
    u, _, vt = np.linalg.svd(np.sum(rots, axis=0))
    rot0 = u @ np.diag([1.0, 1.0, np.linalg.det(u @ vt)]) @ vt
    return rot0, np.mean(trans, axis=0)


def _bundle(views: list[tuple[float, np.ndarray]], plate: ChessboardPlate, camera: CameraIntrinsics,
            cam_from_tt: np.ndarray, rot0: np.ndarray, t0: np.ndarray
            ) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """Refine turntable frame and plate pose together on every corner's pixel error.

    The circle fit works on 3D corner positions, whose depth (from single
    views) is the noisiest coordinate; here the model "plate pose =
    turntable frame . Rz(stepper angle) . fixed pose" is fitted to the
    pixels themselves, all views at once. (The frame's own turn about and
    shift along its axis trade off against the plate pose; the solver
    copes with that freedom and neither changes any plate pose.)

    Returns
    -------
    cam_from_tt : (4, 4), rot0 : (3, 3), t0 : (3,), rms_px : float
    """
    from scipy.optimize import least_squares
    from scipy.spatial.transform import Rotation

    obj = plate.object_points().astype(np.float64)
    observed = np.concatenate([c for _, c in views])
    turns = [rotation_about(np.array([0.0, 0.0, 1.0]), a) for a, _ in views]

    def unpack(x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        return (Rotation.from_rotvec(x[0:3]).as_matrix(), x[3:6], Rotation.from_rotvec(x[6:9]).as_matrix(), x[9:12])

    def residuals(x: np.ndarray) -> np.ndarray:
        ra, ta, rb, tb = unpack(x)
        body = obj @ rb.T + tb
        cam = np.concatenate([(body @ turn.T) @ ra.T + ta for turn in turns])
        return (project_points(cam, camera) - observed).ravel()

    x0 = np.concatenate([Rotation.from_matrix(cam_from_tt[:3, :3]).as_rotvec(), cam_from_tt[:3, 3],
                         Rotation.from_matrix(rot0).as_rotvec(), t0])
    fit = least_squares(residuals, x0, method="trf", x_scale="jac")
    ra, ta, rb, tb = unpack(fit.x)
    frame = np.eye(4)
    frame[:3, :3], frame[:3, 3] = ra, ta
    rms_px = float(np.sqrt(np.mean(fit.fun.reshape(-1, 2) ** 2) * 2))
    return frame, rb, tb, rms_px


def _plate_pose_at(rot0: np.ndarray, t0: np.ndarray, cam_from_tt: np.ndarray,
                   angle_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """Pattern frame -> camera frame with the table at ``angle_deg``."""
    turn = cam_from_tt[:3, :3] @ rotation_about(np.array([0.0, 0.0, 1.0]), angle_deg)
    return turn @ rot0, turn @ t0 + cam_from_tt[:3, 3]


def _robust_plane(points: np.ndarray, inlier_mm: float, seed: int = 0, trials: int = 300) -> LaserPlane:
    """Plane through most of ``points``: RANSAC, then least squares on the inliers.

    A view whose plate plane came out wrong (or whose stripe fell on the
    plate's edge) puts a whole line of points off the laser plane; a plain
    least-squares fit would tilt toward it.
    """
    rng = np.random.default_rng(seed)
    best = np.zeros(len(points), dtype=bool)
    for _ in range(trials):
        sample = points[rng.choice(len(points), 3, replace=False)]
        normal = np.cross(sample[1] - sample[0], sample[2] - sample[0])
        norm = np.linalg.norm(normal)
        if norm < 1e-9:
            continue
        normal /= norm
        inliers = np.abs((points - sample[0]) @ normal) < inlier_mm
        if inliers.sum() > best.sum():
            best = inliers
    if best.sum() < 3:
        return fit_plane(points)
    plane = fit_plane(points[best])
    inliers = np.abs(points @ plane.normal - plane.distance_mm) < inlier_mm
    return fit_plane(points[inliers])


def _on_plate(local: np.ndarray, plate: ChessboardPlate, margin_mm: float) -> np.ndarray:
    """Plate points ``(m, 3)`` (pattern frame) whose stripe position can be trusted.

    Kept: inside the plate (``margin_mm`` from its edges, where pixels mix
    plate and background), on white print, and not within ``margin_mm`` of a
    vertical edge of the print. The stripe's brightness follows the print:
    beside a black square its peak is pulled toward the white side, and black
    squares return too little light to find it. (Horizontal print edges
    cross the stripe and do not move its peak sideways.)
    """
    s = plate.square_mm
    (x0, y0), (x1, y1) = plate.plate_min_mm, plate.plate_max_mm
    x, y = local[:, 0], local[:, 1]
    inside = (x > x0 + margin_mm) & (x < x1 - margin_mm) & (y > y0 + margin_mm) & (y < y1 - margin_mm)
    col = np.floor(x / s + 1.0)                     # square indices, first square at (0, 0)
    row = np.floor(y / s + 1.0)
    in_rows = (row >= 0) & (row <= plate.inner_rows)
    in_pattern = in_rows & (col >= 0) & (col <= plate.inner_cols)
    dark = in_pattern & ((col + row) % 2 == 0)
    # Vertical print edges are at x = -s + k s for k = 0 .. inner_cols + 1, within the pattern's rows.
    k = np.clip(np.rint(x / s + 1.0), 0, plate.inner_cols + 1)
    near_edge = in_rows & (np.abs(x - (k - 1.0) * s) < margin_mm)
    return inside & ~dark & ~near_edge


def _capture(board: TurntableBoard, camera: Camera, lasers: Sequence[int], angles_deg: Sequence[float],
             frame_timeout_s: float, progress: CaptureProgress | None = None
             ) -> list[tuple[float, np.ndarray, dict[int, np.ndarray]]]:
    """``(angle reached, ambient frame, {laser: laser-on minus ambient})`` per angle; all off after."""
    frames = []
    try:
        for laser in lasers:
            board.set_laser(laser, False)
        for angle in angles_deg:
            reached = board.move_to(angle)
            ambient = camera.grab(frame_timeout_s)
            diffs = {}
            for laser in lasers:
                board.set_laser(laser, True)
                diffs[laser] = camera.grab(frame_timeout_s).astype(np.float32) - ambient.astype(np.float32)
                board.set_laser(laser, False)
            frames.append((reached, ambient, diffs))
            if progress is not None:
                progress(len(frames), len(angles_deg))
        board.move_to(0.0)
    finally:
        board.safe_off()
    return frames


def _fit_intrinsics(corners: list[np.ndarray], plate: ChessboardPlate, width: int, height: int) -> CameraIntrinsics:
    """Pinhole intrinsics from the turntable views (square pixels, no distortion).

    Weak: views that differ only by a turn about one axis constrain the
    principal point and focal length poorly (a few percent); prefer
    intrinsics from a separate calibration with a hand-held board.
    """
    import cv2

    obj = [plate.object_points() for _ in corners]
    img = [c.astype(np.float32) for c in corners]
    flags = (cv2.CALIB_ZERO_TANGENT_DIST | cv2.CALIB_FIX_K1 | cv2.CALIB_FIX_K2 | cv2.CALIB_FIX_K3
             | cv2.CALIB_FIX_ASPECT_RATIO | cv2.CALIB_USE_INTRINSIC_GUESS)
    k0 = np.array([[width, 0, (width - 1) / 2], [0, width, (height - 1) / 2], [0, 0, 1]], dtype=np.float64)
    _, k, _, _, _ = cv2.calibrateCamera(obj, img, (width, height), k0, np.zeros(5), flags=flags)
    logger.warning("camera intrinsics fitted from turntable views only (fx %.1f px): prefer a separate "
                   "camera calibration", k[0, 0])
    return CameraIntrinsics(fx=float(k[0, 0]), fy=float(k[1, 1]), cx=float(k[0, 2]), cy=float(k[1, 2]),
                            width=width, height=height)


def calibrate(board: TurntableBoard, camera: Camera, plate: ChessboardPlate, *,
              intrinsics: CameraIntrinsics | None = None, lasers: Sequence[int] = (1, 2),
              angles_deg: Sequence[float] = DEFAULT_ANGLES_DEG, stripe_threshold: float = 25.0,
              frame_timeout_s: float = 5.0, progress: CaptureProgress | None = None) -> CalibrationReport:
    """Turn the plate through ``angles_deg`` and fit camera, laser planes and axis.

    ``progress(done, total)`` is called as the table angles' frames come in.

    Raises
    ------
    CaptureError
        The chessboard was not found in enough views, or a laser left too few points.
    """
    frames = _capture(board, camera, lasers, angles_deg, frame_timeout_s, progress)
    views = [(a, _find_corners(img, plate), d) for a, img, d in frames]
    seen = [(a, c, d) for a, c, d in views if c is not None]
    if len(seen) < 3:
        raise CaptureError(f"chessboard found in only {len(seen)} of {len(views)} views (need 3)")
    height, width = frames[0][1].shape
    if intrinsics is None:
        intrinsics = _fit_intrinsics([c for _, c, _ in seen], plate, width, height)
    k = intrinsics.matrix
    poses, tracks, residuals = [], [], []
    for i, (angle, corners, diffs) in enumerate(seen):
        rot, t, corners = _solve_pose(corners, plate, k)
        seen[i] = (angle, corners, diffs)   # in the consistent order
        cam_corners = plate.object_points().astype(np.float64) @ rot.T + t
        tracks.append(cam_corners)
        residuals.append(np.sum((project_points(cam_corners, intrinsics) - corners) ** 2, axis=1))
        poses.append((angle, rot, t))
    # Oblique views give poor corners: keep views within twice the median reprojection error.
    view_px = np.array([np.sqrt(np.mean(r)) for r in residuals])
    good = view_px <= 2.0 * np.median(view_px)
    if good.sum() < 3:
        raise CaptureError(f"only {int(good.sum())} chessboard views fit well enough (need 3)")
    poses = [p for p, g in zip(poses, good, strict=True) if g]
    seen = [v for v, g in zip(seen, good, strict=True) if g]
    tracks = [t for t, g in zip(tracks, good, strict=True) if g]
    axis = fit_axis(np.stack(tracks, axis=1), plate.corner_heights_mm(), up_hint=np.array([0.0, -1.0, 0.0]))
    cam_from_tt = ScannerCalibration(camera=intrinsics, lasers={}, axis=axis).camera_from_turntable()
    rot0, t0 = _plate_in_turntable(poses, cam_from_tt)
    cam_from_tt, rot0, t0, bundle_px = _bundle([(a, c) for a, c, _ in seen], plate, intrinsics,
                                               cam_from_tt, rot0, t0)
    # The axis from the adjusted frame: the table top lies the known corner heights below the corners.
    direction = cam_from_tt[:3, 2]
    table_z = float(np.mean((plate.object_points() @ rot0.T + t0)[:, 2] - plate.corner_heights_mm()))
    axis = TurntableAxis(origin_mm=cam_from_tt[:3, 3] + table_z * direction, direction=direction)
    laser_pts: dict[int, list[np.ndarray]] = {laser: [] for laser in lasers}
    footprints_mm: list[float] = []
    for angle, _, diffs in frames:
        rot, t = _plate_pose_at(rot0, t0, cam_from_tt, angle)
        face = LaserPlane.through(t, rot[:, 2])
        for laser, diff in diffs.items():
            rows, cols, _ = stripe_peaks(diff, threshold=stripe_threshold)
            pts, ok = intersect_plane(pixel_rays(cols, rows, intrinsics), face)
            local = (pts[ok] - t) @ rot
            footprints_mm.append(float(t[2]) / intrinsics.fx)
            margin_mm = EDGE_MARGIN_PX * footprints_mm[-1]
            laser_pts[laser].append(pts[ok][_on_plate(local, plate, margin_mm)])
    calib_lasers, rms, counts = {}, {}, {}
    for laser, parts in laser_pts.items():
        pts = np.vstack(parts) if parts else np.zeros((0, 3))
        if len(pts) < 20:
            raise CaptureError(f"laser {laser}: only {len(pts)} stripe points on the plate")
        # Inliers: within one pixel's footprint on the plate of the plane.
        plane = _robust_plane(pts, inlier_mm=float(np.median(footprints_mm)))
        calib_lasers[laser] = plane
        rms[laser] = float(np.sqrt(np.median((pts @ plane.normal - plane.distance_mm) ** 2)))
        counts[laser] = len(pts)
    calibration = ScannerCalibration(camera=intrinsics, lasers=calib_lasers, axis=axis)
    report = CalibrationReport(calibration=calibration,
                               reprojection_px=bundle_px,
                               laser_rms_mm=rms, laser_points=counts, views=len(seen))
    logger.info("calibration from %d views: reprojection %.3f px, laser plane rms %s mm",
                report.views, report.reprojection_px, {n: round(v, 3) for n, v in rms.items()})
    return report
