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
from core.points.table import TABLE_GAP_FRACTION, TABLE_QUANTILE, table_height

__all__ = ["SAW_BOTTOM_SHARE", "TABLE_GAP_FRACTION", "TABLE_QUANTILE", "table_height", "table_witness"]

#: A reference saw the face its part stood on (placements merged) when this
#: share of its points lies there facing the table; a single placement's
#: bottom rim, its normals bent by the edge, gives a few tenths of a percent.
SAW_BOTTOM_SHARE = 0.01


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
