"""The host's side of a capture's views: angles checked, each view turned into the turntable frame, merged.

The unit sends each view in its own (room) frame with the turntable angle it
was taken at; the driver (:mod:`drivers.nextengine.scanner`) assembles them.
"""

from __future__ import annotations

import hashlib

import numpy as np

from core.types import SENSOR_FIELDS, PointCloud
from drivers.nextengine import protocol as p

#: Angles in frames may differ from the commanded ones by encoder resolution.
ANGLE_TOLERANCE_DEG = 0.02


def merge_views(clouds: list[tuple[np.ndarray, np.ndarray | None]], sensors: list[np.ndarray], *,
                normals: bool) -> PointCloud:
    """The views' points, already in the turntable frame, as one cloud.

    Parameters
    ----------
    clouds : list of ((n_k, 3) float64, (n_k, 3) float64 or None)
        Each view's points and normals.
    sensors : list of (n_k, 3) float64
        Where each view's points were seen from.
    normals : bool
        Whether the views carry normals (point blocks) or not (range images).

    Returns
    -------
    PointCloud
        With per-point fields ``view`` and the sensor position (:data:`core.types.SENSOR_FIELDS`).
    """
    points = np.concatenate([pts for pts, _ in clouds]) if clouds else np.zeros((0, 3))
    merged_normals = None if not normals else np.concatenate([n for _, n in clouds])
    view_index = np.concatenate([np.full(len(pts), k, dtype=np.int32) for k, (pts, _) in enumerate(clouds)])
    # Where each view looked from: the lines of sight are evidence of free
    # space where the points are silent (core.points.freespace).
    sensor = np.concatenate(sensors) if sensors else np.zeros((0, 3))
    fields: dict[str, np.ndarray] = {"view": view_index}
    fields.update({name: sensor[:, i].copy() for i, name in enumerate(SENSOR_FIELDS)})
    return PointCloud(points=points, normals=merged_normals, fields=fields)


def angle_gap(a_deg: float, b_deg: float) -> float:
    d = abs(a_deg - b_deg) % 360.0
    return min(d, 360.0 - d)


def rot_z(angle_deg: float) -> np.ndarray:
    a = np.radians(angle_deg)
    return np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])


def calibration_hash(calibration: p.Calibration) -> str:
    text = repr(sorted(calibration.__dict__.items())).encode()
    return hashlib.sha256(text).hexdigest()[:16]
