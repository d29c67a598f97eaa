"""A change's outline grown at a finer scale than its inside.

The distances that find a change are medians over an averaging disc
(:data:`core.changes.measure.NEIGHBOURHOOD_POINTS` points), which is what
makes them trustworthy against noise, and also what blurs the outline by
about the disc's radius: just inside a carve's rim the disc reaches
unchanged surface and the median falls below the level of detection. On a
change a few discs across (a small ball carve on a sparse scan) that band
is a large share of the change and of its volume.

:func:`sharpen_outline` looks again at the unchanged points within one
averaging radius of a changed point, by the median of their
:data:`OUTLINE_POINTS` nearest raw distances held to the level of
detection scaled to that smaller sample, and adds those it finds changed
with the same sign. It never takes a point out of a change (see there) and
never starts one: points farther from a change keep their decision.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from scipy.spatial import cKDTree

from core.changes.m3c2 import masked_median

#: Raw distances in the outline's median: the point and its nearest
#: neighbours. Small enough to follow an outline a point spacing wide,
#: large enough that one noisy point does not decide.
OUTLINE_POINTS = 5
#: Neighbours whose normals differ by more than this (cosine) are another surface.
SAME_FACING_COS = 0.5


def plane_distances(points: np.ndarray, normals: np.ndarray, ref_points: np.ndarray,
                    ref_normals: np.ndarray, ref_tree: cKDTree, max_distance: float) -> np.ndarray:
    """Each point's raw signed distance to the reference cloud's surface.

    Parameters
    ----------
    points, normals : (n, 3) float
        Scan in the reference frame, unit normals.
    ref_points, ref_normals : (m, 3) float
        Reference cloud, outward unit normals.
    ref_tree : cKDTree
        Over ``ref_points``.
    max_distance : float
        Farther than this from any reference point: no data.

    Returns
    -------
    distance : (n,) float64
        Along the nearest same-facing reference point's normal, negative
        inside; NaN where there is none within ``max_distance``.
    """
    k = min(4, len(ref_points))
    dist, idx = ref_tree.query(points, k=k, distance_upper_bound=max_distance, workers=-1)
    dist, idx = dist.reshape(len(points), k), idx.reshape(len(points), k)
    found = np.isfinite(dist)
    safe = np.where(found, idx, 0)
    facing = np.einsum("nkj,nj->nk", ref_normals[safe], normals) > SAME_FACING_COS
    usable = found & facing
    first = np.argmax(usable, axis=1)
    rows = np.arange(len(points))
    nearest = safe[rows, first]
    along = np.einsum("ij,ij->i", points - ref_points[nearest], ref_normals[nearest])
    return np.where(usable[rows, first], along, np.nan)


def sharpen_outline(tree: cKDTree, normals: np.ndarray, raw: Callable[[np.ndarray], np.ndarray],
                    distance: np.ndarray,
                    changed: np.ndarray, lod: np.ndarray, radius: float,
                    averaged_points: int) -> np.ndarray:
    """``changed`` grown by the unchanged points along each change's outline that a finer scale finds changed.

    Parameters
    ----------
    tree : cKDTree
        Over the scan points (reference frame).
    normals : (n, 3) float
        Scan unit normals.
    raw : callable
        ``raw(indices)`` -> (k,) float: those points' own signed distances
        to the old surface (NaN: none); asked only for the band's points
        and their neighbours.
    distance : (n,) float
        The averaged distances that made ``changed`` (NaN: no data).
    changed : (n,) bool
    lod : (n,) float
        Level of detection of the averaged distances; their median over the
        cloud is the outline's.
    radius : float
        The averaging radius: unchanged points this close to a changed one are looked at again.
    averaged_points : int
        How many points the averaged distances hold: the outline's
        threshold is ``lod`` times the square root of its ratio to
        :data:`OUTLINE_POINTS`, the same confidence for the smaller sample.

    Returns
    -------
    changed : (n,) bool
    """
    n = len(distance)
    has_data = ~np.isnan(distance)
    changed = np.asarray(changed, dtype=bool)
    if not changed.any() or n <= OUTLINE_POINTS:
        return changed
    band = _band(tree, changed, has_data, radius)
    if not band.any():
        return changed
    idx = np.flatnonzero(band)
    points = tree.data
    _, near = tree.query(points[idx], k=OUTLINE_POINTS, workers=-1)
    asked, inverse = np.unique(near, return_inverse=True)
    vals = np.asarray(raw(asked), dtype=np.float64)[inverse.reshape(near.shape)]
    use = ~np.isnan(vals) & (np.einsum("nkj,nj->nk", normals[near], normals[idx]) > SAME_FACING_COS)
    fine = masked_median(vals, use)
    # The cloud's typical level of detection, not the point's own: across an
    # outline the averaged disc's spread measures the change, not the noise.
    finite = np.isfinite(lod)
    typical = float(np.median(lod[finite])) if finite.any() else np.inf
    threshold = typical * np.sqrt(averaged_points / OUTLINE_POINTS)
    # The finer median decides whether the point changed, the averaged
    # distance keeps deciding which way: a point never changes sign here.
    same_sign = np.sign(fine) == np.sign(distance[idx])
    decided = (np.abs(np.nan_to_num(fine)) > threshold) & same_sign & (use.sum(axis=1) >= 3)
    # Only ever grow a change: deep in a narrow slot the old surface nearest
    # a point is a flank, not the mouth above it, and the point's own raw
    # distance understates what the averaged comparison found.
    out = changed.copy()
    out[idx] |= decided
    return out


def _band(tree: cKDTree, changed: np.ndarray, has_data: np.ndarray, radius: float) -> np.ndarray:
    """Unchanged points with data within ``radius`` of a changed point."""
    points = tree.data
    quiet = has_data & ~changed
    if not quiet.any():
        return np.zeros(len(changed), dtype=bool)
    changed_tree = cKDTree(points[changed])
    near_changed = np.isfinite(changed_tree.query(points, k=1, distance_upper_bound=radius,
                                                  workers=-1)[0])
    return quiet & near_changed
