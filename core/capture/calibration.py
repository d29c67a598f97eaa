"""Calibration of a laser-line turntable scanner, as plain data.

Everything is expressed in the **camera frame** (x right, y down, z along
the optical axis, millimetres), because that is where the camera rays live:

- :class:`CameraIntrinsics`: a pinhole camera (no lens distortion; a real
  camera's frames are undistorted before they reach the optics).
- :class:`LaserPlane`: the plane a line laser sweeps, ``normal . x = distance_mm``.
- :class:`TurntableAxis`: a point on the axis at the table's surface and the
  axis direction pointing up, away from the table.

The **turntable frame** (the frame scans are reported in) is derived from
these: origin at the axis point, ``z`` along the axis, ``y`` pointing from
the axis away from the camera (horizontally), ``x = y x z``. At angle 0 the
turntable frame is the world frame of the bench.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np


def _unit(v: np.ndarray) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64).reshape(3)
    norm = float(np.linalg.norm(v))
    if not norm > 0 or not np.isfinite(norm):
        raise ValueError(f"cannot normalise {v}")
    return v / norm


@dataclass(frozen=True)
class CameraIntrinsics:
    """A pinhole camera: focal lengths and principal point in pixels."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    @property
    def matrix(self) -> np.ndarray:
        """``(3, 3)`` float64: the camera matrix K."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class LaserPlane:
    """``normal . x = distance_mm`` in the camera frame; ``normal`` is a unit (3,) vector."""

    normal: np.ndarray
    distance_mm: float

    @classmethod
    def through(cls, point: np.ndarray, normal: np.ndarray) -> LaserPlane:
        n = _unit(normal)
        return cls(normal=n, distance_mm=float(n @ np.asarray(point, dtype=np.float64)))

    def angle_to_deg(self, other: LaserPlane) -> float:
        """Angle between the two planes' normals (sign-free), in degrees."""
        c = abs(float(self.normal @ other.normal))
        return float(np.degrees(np.arccos(min(1.0, c))))


@dataclass(frozen=True)
class TurntableAxis:
    """The turntable's rotation axis in the camera frame.

    Attributes
    ----------
    origin_mm : (3,) float64
        Where the axis meets the table's top surface.
    direction : (3,) float64
        Unit vector pointing up (away from the table).
    """

    origin_mm: np.ndarray
    direction: np.ndarray

    def distance_to_mm(self, point: np.ndarray) -> float:
        """Distance from ``point`` ((3,) camera frame) to the axis line."""
        d = np.asarray(point, dtype=np.float64) - self.origin_mm
        return float(np.linalg.norm(d - (d @ self.direction) * self.direction))


@dataclass(frozen=True)
class ScannerCalibration:
    """Camera, lasers (by laser number, 1-based) and turntable axis."""

    camera: CameraIntrinsics
    lasers: Mapping[int, LaserPlane]
    axis: TurntableAxis

    def camera_from_turntable(self) -> np.ndarray:
        """``(4, 4)`` rigid transform taking turntable-frame points (angle 0) to the camera frame."""
        z = _unit(self.axis.direction)
        # Horizontal direction from the camera centre (the camera frame's origin) to the axis.
        away = self.axis.origin_mm - (self.axis.origin_mm @ z) * z
        y = _unit(away)
        x = np.cross(y, z)
        transform = np.eye(4)
        transform[:3, :3] = np.column_stack([x, y, z])
        transform[:3, 3] = self.axis.origin_mm
        return transform

    def to_dict(self) -> dict[str, Any]:
        return {
            "camera": {k: getattr(self.camera, k) for k in ("fx", "fy", "cx", "cy", "width", "height")},
            "lasers": {str(n): {"normal": [float(v) for v in p.normal], "distance_mm": float(p.distance_mm)}
                       for n, p in sorted(self.lasers.items())},
            "axis": {"origin_mm": [float(v) for v in self.axis.origin_mm],
                     "direction": [float(v) for v in self.axis.direction]},
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> ScannerCalibration:
        """Build from :meth:`to_dict`'s layout; raises ``ValueError``/``KeyError`` naming the key."""
        cam = data["camera"]
        camera = CameraIntrinsics(fx=float(cam["fx"]), fy=float(cam["fy"]), cx=float(cam["cx"]),
                                  cy=float(cam["cy"]), width=int(cam["width"]), height=int(cam["height"]))
        if not (camera.fx > 0 and camera.fy > 0 and camera.width > 0 and camera.height > 0):
            raise ValueError("camera: focal lengths and size must be positive")
        lasers = {}
        for key, plane in dict(data["lasers"]).items():
            normal = _unit(np.asarray(plane["normal"], dtype=np.float64))
            lasers[int(key)] = LaserPlane(normal=normal, distance_mm=float(plane["distance_mm"]))
        if not lasers:
            raise ValueError("lasers: at least one laser plane is needed")
        ax = data["axis"]
        origin = np.asarray(ax["origin_mm"], dtype=np.float64).reshape(3)
        if not np.all(np.isfinite(origin)):
            raise ValueError("axis.origin_mm: not finite")
        axis = TurntableAxis(origin_mm=origin, direction=_unit(np.asarray(ax["direction"])))
        return cls(camera=camera, lasers=lasers, axis=axis)

    def digest(self) -> str:
        """A short hash of the calibration, recorded with each scan."""
        # Rounded so a calibration read back from its file (re-normalised) hashes the same.
        text = json.dumps(_rounded(self.to_dict()), sort_keys=True)
        return hashlib.sha256(text.encode()).hexdigest()[:16]


def _rounded(value: Any) -> Any:
    if isinstance(value, float):
        return round(value, 9)
    if isinstance(value, dict):
        return {k: _rounded(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_rounded(v) for v in value]
    return value


@dataclass(frozen=True)
class ChessboardPlate:
    """The calibration object: a flat plate printed with a chessboard, standing on the table.

    The **pattern frame** has its origin at the first inner corner, ``x``
    along a row of corners (to the right as the camera sees it at angle 0),
    ``y`` up, ``z = x x y`` out of the printed face. Squares extend one
    square beyond the inner corners; the plate around them is white.

    Attributes
    ----------
    square_mm : float
    inner_cols, inner_rows : int
        Inner corners per row and per column (one even, one odd, so the
        corner finder's ordering is unambiguous).
    lowest_corner_height_mm : float
        Height of the lowest row of inner corners above the table top.
    plate_min_mm, plate_max_mm : (2,) float
        The plate's extent in pattern ``(x, y)`` coordinates.
    offset_mm : float
        How far in front of the turntable axis the printed face stands
        (so the laser lines sweep across the plate as it turns).
    """

    square_mm: float = 8.0
    inner_cols: int = 8
    inner_rows: int = 5
    lowest_corner_height_mm: float = 16.0
    plate_min_mm: tuple[float, float] = (-30.0, -16.0)
    plate_max_mm: tuple[float, float] = (86.0, 44.0)
    offset_mm: float = 35.0

    def object_points(self) -> np.ndarray:
        """``(inner_cols * inner_rows, 3)`` float32 corners in the pattern frame, row by row."""
        i, j = np.meshgrid(np.arange(self.inner_cols), np.arange(self.inner_rows))
        pts = np.column_stack([i.ravel(), j.ravel(), np.zeros(i.size)]) * self.square_mm
        return pts.astype(np.float32)

    def corner_heights_mm(self) -> np.ndarray:
        """``(inner_cols * inner_rows,)`` height of each corner above the table."""
        return self.lowest_corner_height_mm + self.object_points()[:, 1].astype(np.float64)
