"""The table a scan's part stood on, as evidence (:mod:`core.changes.evidence`).

A station scan is reported in the turntable frame (:class:`drivers.base.Scan`):
the table top is the plane z = 0 and the sensor looks from above it. While
the reference was scanned, the space below that plane was the table's,
never the part's, and the face that stood on it was never seen. So, for a
new scan registered into the reference's frame:

* new surface standing below the table by more than the evidence margin was
  glued on the face that stood on it: **added**, measured from the table;
* new surface lying on the table and facing it is that face, first seen
  now: whatever distance a comparison measured there was to some other
  surface (through the part's material), so it is **no data**, unless the
  reference saw that face after all (placements merged into it).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from core.changes.sightlines import FACING_COS

#: A reference rests on the table when its lowest points (this quantile,
#: against a stray point) lie no lower than its noise allows and no higher
#: than this share of its height: a scanner sees a box down to a thin slab
#: over the table, a ball from above only down to about a third of its
#: height; a cloud far above or through z = 0 is in some other frame.
TABLE_QUANTILE = 0.001
TABLE_GAP_FRACTION = 0.5
#: A reference saw the face its part stood on (placements merged) when this
#: share of its points lies there facing the table; a single placement's
#: bottom rim, its normals bent by the edge, gives a few tenths of a percent.
SAW_BOTTOM_SHARE = 0.01


def table_height(points: np.ndarray, sensors: np.ndarray, noise: float) -> float | None:
    """The height of the table a station scan's part rested on: 0.0, or None when the cloud is not so placed.

    A cloud whose lowest points lie well below the turntable frame's table
    top or far above it, or whose sensor looked from below, was moved into
    another frame: it says nothing about a table.

    Parameters
    ----------
    points, sensors : (m, 3) float
    noise : float
        How far below the table the cloud's noise may put a point.
    """
    if len(points) == 0:
        return None
    lowest = float(np.quantile(points[:, 2], TABLE_QUANTILE))
    if lowest < -noise or lowest > TABLE_GAP_FRACTION * float(points[:, 2].max()):
        return None
    if float(np.median(sensors[:, 2])) <= 0.0:
        return None
    return 0.0


def table_witness(origins: np.ndarray, normals: np.ndarray, reference_points: np.ndarray,
                  reference_normals: np.ndarray, *, table: float, margin: float, radius: float,
                  company: int) -> tuple[np.ndarray, np.ndarray | None]:
    """What the table says of each new point (see the module docstring).

    Parameters
    ----------
    origins, normals : (n, 3) float
        The new points on their own surface (denoised) in the reference's
        frame, and their outward unit normals.
    reference_points, reference_normals : (m, 3) float
    table : float
        Height of the table top (:func:`table_height`).
    margin : float
        A point lies on the table within this, below it beyond this.
    radius : float
    company : int
        A point counts as below the table when at least this many such
        points (itself included) lie within ``radius``: a lone point there is
        one noisy witness.

    Returns
    -------
    below : (n,) bool
        Standing below the table: added.
    on_table : (n,) bool or None
        Lying on the table, facing it: no data. None when the reference saw
        that face itself.
    """
    saw_bottom = (np.abs(reference_points[:, 2] - table) <= margin) & (reference_normals[:, 2] < -FACING_COS)
    on_table = None
    if not saw_bottom.mean() >= SAW_BOTTOM_SHARE:
        on_table = (np.abs(origins[:, 2] - table) <= margin) & (normals[:, 2] < -FACING_COS)
    below = origins[:, 2] < table - margin
    idx = np.flatnonzero(below)
    if len(idx):
        support = cKDTree(origins[idx]).query_ball_point(origins[idx], r=radius, return_length=True)
        below[idx[support < company]] = False
    return below, on_table
