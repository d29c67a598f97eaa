"""Sparse points deep in a change joined to it: a drilled hole's walls.

A point with too few same-facing neighbours to average its distance over
is a stray (:data:`core.changes.measure.STRAY_FRACTION`) and gets no
distance. Most strays are lone outliers. But the walls of a drilled hole
or a narrow slot are seen at a grazing angle through the opening, so their
points are sparse, and they are exactly where the change is deepest: a
hole 6 mm across and 9 mm deep had 31 of its 137 points unmeasured, all on
its walls 2-8 mm down (IoU 0.71, a blob's hole, model to scan).

Such a point's own distance is known to within the noise of one point. It
joins a change when that distance is clearly past the level of detection
(by :data:`STRAY_SIGMAS` noise sigmas), has the change's sign, and the point
lies within :data:`STRAY_LINK_RADII` averaging radii of the change's points
or of strays already joined. So a chain of sparse wall points joins down the hole, while
a lone outlier, with no change beside it, stays unmeasured.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from scipy.spatial import cKDTree

__all__ = ["STRAY_LINK_RADII", "STRAY_SIGMAS", "join_strays"]

#: A stray links to a change, or to a stray already joined, within this many
#: averaging radii: a hole's wall seen through its mouth at a grazing angle
#: has its points a radius or two apart (a Ø6 mm hole: 0.8-1.8 radii).
STRAY_LINK_RADII = 2.0
#: A stray's raw distance must exceed the level of detection by this many
#: of one point's noise sigmas: a lone point's distance is not averaged.
STRAY_SIGMAS = 3.0


def join_strays(tree: cKDTree, distance: np.ndarray, changed: np.ndarray, raw: Callable[[np.ndarray], np.ndarray],
                *, radius: float, floor: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Distances and change flags with the strays next to a change filled in, and their links.

    Parameters
    ----------
    tree : cKDTree
        Over the scan's points (in the pose measured).
    distance : (n,) float
        Averaged signed distances, NaN where unmeasured.
    changed : (n,) bool
        Points past their level of detection.
    raw : callable
        ``raw(indices)`` -> ``(k,)`` each point's own signed distance (NaN: none).
    radius : float
        The averaging radius (links reach :data:`STRAY_LINK_RADII` of it).
    floor : float
        A stray joins only when ``|raw| > floor`` (the LoD plus
        :data:`STRAY_SIGMAS` of one point's noise).

    Returns
    -------
    distance : (n,) float64
    changed : (n,) bool
    links : (k, 2) int64
        Each joined stray and the point it joined through: the change's
        region must take it in although it lies beyond the region's own
        link radius.
    """
    distance = np.asarray(distance, dtype=np.float64).copy()
    changed = np.asarray(changed, dtype=bool).copy()
    unmeasured = np.flatnonzero(np.isnan(distance))
    none = np.zeros((0, 2), dtype=np.int64)
    if len(unmeasured) == 0 or not changed.any():
        return distance, changed, none
    own = raw(unmeasured)
    strong = np.abs(np.nan_to_num(own)) > floor
    candidates, own = unmeasured[strong], own[strong]
    if len(candidates) == 0:
        return distance, changed, none
    sign = np.sign(own)
    neighbours = tree.query_ball_point(tree.data[candidates], r=STRAY_LINK_RADII * radius)
    changed_sign = np.where(changed, np.sign(np.nan_to_num(distance)), 0.0)
    joined = np.zeros(len(candidates), dtype=bool)
    links: list[tuple[int, int]] = []
    # Chains: a stray joined this round lets its neighbours join the next.
    while True:
        grown = False
        for i in np.flatnonzero(~joined):
            near = np.asarray(neighbours[i], dtype=np.int64)
            same = near[changed_sign[near] == sign[i]]
            if len(same):
                joined[i] = grown = True
                changed_sign[candidates[i]] = sign[i]
                links.append((int(candidates[i]), int(same[0])))
        if not grown:
            break
    at = candidates[joined]
    distance[at] = own[joined]
    changed[at] = True
    return distance, changed, np.array(links, dtype=np.int64).reshape(-1, 2)
