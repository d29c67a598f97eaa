"""The table a station scan's part stood on.

A station scan is reported in the turntable frame (:class:`drivers.base.Scan`):
the table top is the plane z = 0 and the sensor looks from above it. While
a part was scanned, the space below that plane was the table's, never the
part's. Change detection uses that (:mod:`core.changes.table`), and so does
registration: a pose that puts one scan's surface below the other's table
is contradicted as surely as one that puts it where a line of sight passed
(:mod:`core.registration.evidence`).
"""

from __future__ import annotations

import numpy as np

#: A reference rests on the table when its lowest points (this quantile,
#: against a stray point) lie no lower than its noise allows and no higher
#: than this share of its height: a scanner sees a box down to a thin slab
#: over the table, a ball from above only down to about a third of its
#: height; a cloud far above or through z = 0 is in some other frame.
TABLE_QUANTILE = 0.001
TABLE_GAP_FRACTION = 0.5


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
