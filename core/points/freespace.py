"""Free space: where the scanner's lines of sight prove there is no material.

A range scanner measures a point by looking at it: the straight segment
from the sensor to the point crossed nothing solid. A surface no view saw
(the underside of a glued-on handle, the wall of a carve in a crevice) is
unknown to the points, but not to the segments: space that segments from
two different views pass through is empty. This is the space-carving
evidence of volumetric scan fusion (Curless and Levoy's "space carving";
KinectFusion's free-space update), used here on the grid of one changed
region's delta solid (:mod:`core.reflect.delta`).

Scans say where the sensor was through the per-point fields
:data:`core.types.SENSOR_FIELDS` (drivers and the simulator write them;
files exported by other software usually do not, and then there is no
free-space evidence and nothing here is used).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

logger = logging.getLogger(__name__)

#: Samples along a line of sight per grid cell (two: no cell is skipped
#: along the line, a corner at most).
SAMPLES_PER_CELL = 2
#: A sample marks its nearest grid point when within this many cells of it.
NEAR_CELLS = 0.5
#: A line of sight proves a cell empty only when lines from at least this
#: many different views cross it: one stray return (an outlier measured too
#: far) would otherwise bore a tunnel through material.
MIN_VIEWS = 2
#: At most this many samples are held at once (memory, not results).
CHUNK_SAMPLES = 4_000_000
#: Cells times views up to which the (cell, view) pairs a line marks are kept in
#: a dense table (one byte each) instead of being sorted out with ``np.unique``:
#: the same pairs, without the sort that took half the time of a 30k-line grid.
DENSE_PAIRS = 64_000_000


@dataclass(frozen=True)
class LinesOfSight:
    """Scan points and where the sensor saw each from, in one frame.

    Attributes
    ----------
    points : (n, 3) float64
    sensors : (n, 3) float64
        Camera centre per point.
    views : (n,) int64
        View (turntable stop) per point; lines from one view are not
        independent evidence.
    """

    points: np.ndarray
    sensors: np.ndarray
    views: np.ndarray

    def __post_init__(self) -> None:
        n = len(self.points)
        if self.points.shape != (n, 3) or self.sensors.shape != (n, 3) or self.views.shape != (n,):
            raise ValueError(f"points {self.points.shape}, sensors {self.sensors.shape} and views "
                             f"{self.views.shape} must be (n, 3), (n, 3), (n,)")

    @classmethod
    def of(cls, points: np.ndarray, sensors: np.ndarray | None,
           views: np.ndarray | None) -> LinesOfSight | None:
        """Lines for the finite points, or None without sensor positions."""
        if sensors is None:
            return None
        points = np.asarray(points, dtype=np.float64)
        sensors = np.asarray(sensors, dtype=np.float64)
        if views is None:
            # Without view numbers, each sensor position is its own view.
            _, views = np.unique(np.round(sensors, 3), axis=0, return_inverse=True)
        # Numbered 0..v-1, so (cell, view) pairs pack into one integer.
        _, views = np.unique(np.asarray(views).reshape(-1), return_inverse=True)
        views = views.astype(np.int64).reshape(-1)
        ok = np.isfinite(points).all(axis=1) & np.isfinite(sensors).all(axis=1)
        return cls(points=points[ok], sensors=sensors[ok], views=views[ok])

    def crossed(self, axes: list[np.ndarray], *, margin: float) -> np.ndarray:
        """Which points of a regular grid lines of sight from :data:`MIN_VIEWS` views pass.

        A line passes a grid point when it comes within about half a cell
        of it (:data:`NEAR_CELLS`).

        Parameters
        ----------
        axes : list of three (g_i,) float arrays
            Grid coordinates along x, y, z, one common spacing.
        margin : float
            Each line is used from this far short of its point on: the
            point's own range noise and its surface's blur are not free space.

        Returns
        -------
        (g_x, g_y, g_z) bool
        """
        shape = tuple(len(a) for a in axes)
        cell = float(axes[0][1] - axes[0][0])
        lower = np.array([a[0] for a in axes]) - 0.5 * cell
        upper = np.array([a[-1] for a in axes]) + 0.5 * cell
        offset = self.sensors - self.points
        length = np.linalg.norm(offset, axis=1)
        ok = length > margin
        direction = np.zeros_like(offset)
        direction[ok] = offset[ok] / length[ok, None]
        # Where each line enters and leaves the grid's box (slab test).
        with np.errstate(divide="ignore", invalid="ignore"):
            t_lo = (lower - self.points) / direction
            t_hi = (upper - self.points) / direction
        inside_slab = (self.points >= lower) & (self.points <= upper)
        t_lo = np.where(direction == 0, np.where(inside_slab, -np.inf, np.inf), t_lo)
        t_hi = np.where(direction == 0, np.where(inside_slab, np.inf, -np.inf), t_hi)
        enter = np.maximum(np.minimum(t_lo, t_hi).max(axis=1), margin)
        leave = np.minimum(np.maximum(t_lo, t_hi).min(axis=1), length)
        use = np.flatnonzero(ok & (leave > enter))
        found = np.zeros(int(np.prod(shape)), dtype=bool)
        if len(use) == 0:
            return found.reshape(shape)
        step = cell / SAMPLES_PER_CELL
        counts = np.ceil((leave[use] - enter[use]) / step).astype(np.int64)
        views = int(self.views.max()) + 1
        # Which (cell, view) pairs some line marked: a dense table, or sorted keys.
        dense = np.zeros(len(found) * views, dtype=bool) if len(found) * views <= DENSE_PAIRS else None
        keys: list[np.ndarray] = []
        start = 0
        while start < len(use):
            # Whole lines per chunk, about CHUNK_SAMPLES samples each.
            total = np.cumsum(counts[start:])
            stop = start + max(1, int(np.searchsorted(total, CHUNK_SAMPLES)))
            lines, count = use[start:stop], counts[start:stop]
            line = np.repeat(np.arange(len(lines)), count)
            first = np.repeat(np.cumsum(count) - count, count)
            t = enter[lines][line] + step * (np.arange(len(line)) - first)
            at = self.points[lines][line] + t[:, None] * direction[lines][line]
            grid_at = (at - lower - 0.5 * cell) / cell
            rounded = np.rint(grid_at)
            grid_at -= rounded  # now each sample's offset from its nearest grid point
            # Only samples near a grid point mark it: a line passing a grid
            # point at most half a cell away (the sample step is half a cell).
            near = np.einsum("ij,ij->i", grid_at, grid_at) <= NEAR_CELLS**2
            index = np.clip(rounded[near].astype(np.int64), 0, np.array(shape) - 1)
            flat = (index[:, 0] * shape[1] + index[:, 1]) * shape[2] + index[:, 2]
            # One key per (cell, view): a view's many lines count once.
            key = flat * views + self.views[lines][line][near]
            if dense is not None:
                dense[key] = True
            else:
                keys.append(np.unique(key))
            start = stop
        if dense is not None:
            per_cell = np.count_nonzero(dense.reshape(len(found), views), axis=1)
        else:
            pairs = np.unique(np.concatenate(keys))
            per_cell = np.bincount(pairs // views, minlength=len(found))
        found = per_cell >= MIN_VIEWS
        logger.debug("free space: %d lines through the grid, %d of %d cells seen empty",
                     len(use), int(found.sum()), len(found))
        return found.reshape(shape)
