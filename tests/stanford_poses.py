"""The published Stanford bunny poses (``bun.conf`` beside the range scans), as 4×4 transforms."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation


def stanford_pose(data_dir: Path, name: str) -> np.ndarray:
    """Scan -> common frame from bun.conf, with qw negated (see the data README).

    Returns
    -------
    (4, 4) float64
        Maps the points of scan ``name`` (metres) into the common frame.
    """
    for line in (data_dir / "bun.conf").read_text().splitlines():
        parts = line.split()
        if len(parts) == 9 and parts[0] == "bmesh" and parts[1] == name:
            tx, ty, tz, qx, qy, qz, qw = map(float, parts[2:])
            pose = np.eye(4)
            pose[:3, :3] = Rotation.from_quat([qx, qy, qz, -qw]).as_matrix()
            pose[:3, 3] = [tx, ty, tz]
            return pose
    raise AssertionError(f"{name} not in bun.conf")


def relative_pose(data_dir: Path, source: str, target: str) -> np.ndarray:
    """The published source -> target transform, (4, 4): what registering ``source`` onto ``target`` must find."""
    return np.linalg.inv(stanford_pose(data_dir, target)) @ stanford_pose(data_dir, source)
