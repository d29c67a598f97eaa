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
with the same sign. It never starts a change: points farther from one keep
their decision.

The same blur spills a change over its rim: just outside a carve the disc
reaches into it and the median rises past the level of detection, so the
change grows a band of unchanged surface a disc wide (a slot 11 x 4.8 mm
against its model: 49 such points beside 204 truly changed). The changed
points within one radius of an unchanged one are looked at again too: one
whose finer median is under half the outline's threshold and whose
averaged distance is within twice it is taken out (:data:`TRIM_SHARE`,
:data:`TRIM_AVERAGED`). Only shallow points: deep in a narrow slot made
deeper the old surface nearest a point is a flank, not the mouth above it,
and its own raw distance understates what the averaged comparison found.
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
#: A changed point at the outline is taken out when its finer median is
#: under this share of the outline's threshold (with 0.1 mm noise about 1.5
#: sigma of a five-point median from unchanged surface, a fifth of what a
#: point changed by three sigma shows)...
TRIM_SHARE = 0.5
#: ...and its averaged distance is within this many thresholds (a shallow
#: point: the spill of a disc, not the floor of a deepened slot).
TRIM_AVERAGED = 2.0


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
    """``changed`` with its outline decided again at a finer scale: grown where it is changed, trimmed where not.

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
    outside = _band(tree, changed, has_data, radius)
    inside = _band(tree, ~changed & has_data, changed, radius)
    idx = np.flatnonzero(outside | inside)
    if len(idx) == 0:
        return changed
    points = tree.data
    _, near = tree.query(points[idx], k=OUTLINE_POINTS, workers=-1)
    asked, inverse = np.unique(near, return_inverse=True)
    vals = np.asarray(raw(asked), dtype=np.float64)[inverse.reshape(near.shape)]
    use = ~np.isnan(vals) & (np.einsum("nkj,nj->nk", normals[near], normals[idx]) > SAME_FACING_COS)
    fine = masked_median(vals, use)
    enough = use.sum(axis=1) >= 3
    # The cloud's typical level of detection, not the point's own: across an
    # outline the averaged disc's spread measures the change, not the noise.
    finite = np.isfinite(lod)
    typical = float(np.median(lod[finite])) if finite.any() else np.inf
    threshold = typical * np.sqrt(averaged_points / OUTLINE_POINTS)
    # The finer median decides whether the point changed, the averaged
    # distance keeps deciding which way: a point never changes sign here.
    same_sign = np.sign(fine) == np.sign(distance[idx])
    grow = outside[idx] & (np.abs(np.nan_to_num(fine)) > threshold) & same_sign & enough
    trim = (inside[idx] & enough & (np.abs(np.nan_to_num(fine)) < TRIM_SHARE * threshold)
            & (np.abs(distance[idx]) < TRIM_AVERAGED * threshold))
    out = changed.copy()
    out[idx[grow]] = True
    out[idx[trim]] = False
    return out


def _band(tree: cKDTree, source: np.ndarray, candidates: np.ndarray, radius: float) -> np.ndarray:
    """Points of ``candidates`` not in ``source`` within ``radius`` of a ``source`` point (masks, (n,) bool).

    ``_band(tree, changed, has_data, r)``: the unchanged points with data along
    a change's outline; ``_band(tree, unchanged_with_data, changed, r)``: the
    changed points along it.
    """
    points = tree.data
    quiet = candidates & ~source
    if not quiet.any() or not source.any():
        return np.zeros(len(source), dtype=bool)
    source_tree = cKDTree(points[source])
    near = np.isfinite(source_tree.query(points[quiet], k=1, distance_upper_bound=radius, workers=-1)[0])
    out = np.zeros(len(source), dtype=bool)
    out[np.flatnonzero(quiet)[near]] = True
    return out
