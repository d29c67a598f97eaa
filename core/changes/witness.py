"""What an earlier scan says was empty space: its lines of sight and the table under it.

A model reconstructed from scans has surface it only inferred (the face
that stood on the table, the hollow a view never reached), and a new scan
that differs there refines the guess: it is no change the user made
(:mod:`core.changes.refinements`). But a guess is not all the earlier scan
knew. Its sensor looked through space on the way to every point it
measured, and below the table its part stood on there was no part at all.
New surface standing in either was put there since: an addition, whatever
the model had guessed (a blob glued on a reconstruction's unseen flank, a
block glued on the face that stood on the table).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from core.changes.evidence import witnessed_points
from core.points.freespace import LinesOfSight
from core.points.sampling import point_spacing
from core.points.table import table_height
from core.types import PointCloud

__all__ = ["LINE_REACH_SPACINGS", "EarlierScan"]

#: Lines of sight are marked on a grid of cells this many of the earlier
#: scan's point spacings wide (a line passes a cell's centre within half a
#: cell; :func:`core.changes.evidence.witnessed_points`). Its lines reach the
#: surface about a spacing apart: a finer grid measures how dense they are,
#: not the space they emptied (a blob glued on a reconstruction's unseen
#: flank: 8 % of its points passed with cells one spacing wide, 68 % at two;
#: surface first seen then, solid all along, 1-5 %).
LINE_REACH_SPACINGS = 2.0


@dataclass(frozen=True)
class EarlierScan:
    """A scan the reference model was measured from, and the pose that places it in the model's frame.

    Its lines of sight and point spacing are worked out when first asked
    for: most detections have no added refinement to ask about.

    Attributes
    ----------
    cloud : PointCloud
        The scan in its own (turntable) frame, with sensor positions.
    pose : (4, 4) float64
        Its frame to the model's.
    """

    cloud: PointCloud
    pose: np.ndarray

    @classmethod
    def of(cls, cloud: PointCloud, pose: np.ndarray) -> EarlierScan | None:
        """``cloud`` with ``pose`` into the model's frame; None without sensor positions."""
        if cloud.sensor_positions() is None or len(cloud) == 0:
            return None
        return cls(cloud, np.asarray(pose, dtype=np.float64))

    @cached_property
    def lines(self) -> LinesOfSight:
        """Its points and sensor positions in the model's frame."""
        moved = self.cloud.transformed(self.pose)
        lines = LinesOfSight.of(moved.points, moved.sensor_positions(), moved.fields.get("view"))
        assert lines is not None  # of() took only clouds with sensor positions
        return lines

    @cached_property
    def spacing(self) -> float:
        """Its typical point spacing (:func:`core.points.sampling.point_spacing`)."""
        return float(point_spacing(self.cloud.points))

    def empty_at(self, points: np.ndarray, *, margin: float, noise: float) -> np.ndarray:
        """Which of ``(k, 3)`` points (model frame) stand where this scan saw empty space.

        A line of sight passed them (on cells :data:`LINE_REACH_SPACINGS`
        spacings wide, from two views, used from ``margin`` short of its own point;
        :func:`core.changes.evidence.witnessed_points`),
        or they lie more than ``margin`` below the table the scan's part
        stood on (``noise``: how far below it the scan's own noise may put a
        point, :func:`core.points.table.table_height`).

        Returns
        -------
        (k,) bool
        """
        points = np.asarray(points, dtype=np.float64)
        if len(points) == 0:
            return np.zeros(0, dtype=bool)
        # witnessed_points makes its cells half its radius.
        empty = witnessed_points(points, self.lines, None, radius=2.0 * LINE_REACH_SPACINGS * self.spacing,
                                 margin=margin)
        sensors = self.cloud.sensor_positions()
        height = None if sensors is None else table_height(self.cloud.points, sensors, noise)
        if height is not None:
            rotation, shift = self.pose[:3, :3], self.pose[:3, 3]
            up = rotation @ np.array([0.0, 0.0, 1.0])
            top = rotation @ np.array([0.0, 0.0, height]) + shift
            empty |= (points - top) @ up < -margin
        return empty
