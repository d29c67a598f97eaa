"""Grouping changed points into regions and measuring them.

A region is a connected set of changed points of one sign: ``removed``
(the scan lies inside the old surface) or ``added`` (outside). Its area is
the footprint on the old surface, its volume the displacement integrated
over that footprint.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

#: ``column(points (m, 3), axis (3,), sign) -> (m,)``: how much longer the
#: column from each point along ``sign * axis`` to the old surface is than
#: the point's closest distance to it; NaN where the column finds none.
ColumnDepth = Callable[[np.ndarray, np.ndarray, float], np.ndarray]


@dataclass(frozen=True)
class Region:
    """One connected change.

    Attributes
    ----------
    id : int
        Index in the result's ``regions``; also the ``region`` label of its points.
    kind : str
        ``"removed"`` or ``"added"``.
    points : int
        How many scan points it holds.
    area : float
        Footprint on the old surface (units squared).
    volume : float
        Material removed or added (units cubed), always positive.
    max_depth : float
        Largest displacement from the old surface (units), positive.
    centroid : tuple of 3 float
    bbox : dict
        ``{"min": [x, y, z], "max": [x, y, z]}``.
    mean_distance : float
        Mean signed distance (negative for removed).
    """

    id: int
    kind: str
    points: int
    area: float
    volume: float
    max_depth: float
    centroid: tuple[float, float, float]
    bbox: dict[str, list[float]]
    mean_distance: float

    def to_dict(self) -> dict[str, Any]:
        return {"id": self.id, "kind": self.kind, "points": self.points, "area": self.area,
                "volume": self.volume, "max_depth": self.max_depth,
                "centroid": list(self.centroid), "bbox": self.bbox,
                "mean_distance": self.mean_distance}


def area_per_point(points: np.ndarray, *, k: int = 8, tree: cKDTree | None = None) -> np.ndarray:
    """Surface area each point stands for, from its ``k``-neighbour disc.

    Parameters
    ----------
    points : (n, 3) float

    Returns
    -------
    area : (n,) float64
        ``pi * r_k^2 / k`` where ``r_k`` is the distance to the ``k``-th
        neighbour: the local density inverted, whatever the sampling pattern.
    """
    points = np.asarray(points, dtype=np.float64)
    n = len(points)
    if n < 2:
        return np.zeros(n)
    k = min(k, n - 1)
    tree = tree if tree is not None else cKDTree(points)
    dist, _ = tree.query(points, k=k + 1, workers=-1)
    # The query point itself is the first neighbour; the k-th other lies at dist[:, k].
    return np.pi * dist[:, k] ** 2 / k


def group_regions(points: np.ndarray, distance: np.ndarray, changed: np.ndarray,
                  footprint: np.ndarray, depth: np.ndarray, *, link_radius: float,
                  min_area: float, min_points: int = 1, reference_normals: np.ndarray | None = None,
                  cell: float = 0.0, bridge_radius: float = 0.0,
                  column: ColumnDepth | None = None,
                  seeds: np.ndarray | None = None) -> tuple[np.ndarray, tuple[Region, ...]]:
    """Connected components of changed points of one sign, small ones dropped.

    Parameters
    ----------
    points : (n, 3) float
        Scan points in the reference frame.
    distance : (n,) float
        Signed distances (NaN for no data).
    changed : (n,) bool
        Points beyond the level of detection.
    footprint : (n,) float
        Area each point covers projected onto the old surface, signed: negative
        where the new surface faces back towards the old one (an overhang).
    depth : (n,) float
        Displacement from the old surface measured along its normal, signed.
    link_radius : float
        Changed points closer than this are connected.
    min_area : float
        Regions with a smaller footprint are noise and are dropped.
    min_points : int
        So are regions with fewer points (a region must hold at least one
        full averaging neighbourhood).
    reference_normals : (n, 3) float, optional
        The old surface's normal at each point. With ``cell``, a region over
        a nearly flat part of the old surface is measured on a height grid
        of its footprint (see :func:`grid_measure`); otherwise by summing
        each point's projected footprint.
    cell : float
        Grid cell size (units), about twice the point spacing.
    bridge_radius : float
        Components of one sign closer than this are one region when the
        gap between them holds no measured unchanged point (see
        :func:`bridge_components`): the walls and floor of a narrow slot,
        parted by what no view saw, are one change.
    column : callable, optional
        ``column(points, axis, sign)`` -> (m,) float: how much longer the
        column from each point along ``sign * axis`` to the old surface is
        than its closest distance (NaN where the column finds none). With
        it the height grid measures each point along the region's one axis
        instead of along its own closest normal, which deep inside a narrow
        change points at whichever old face is nearest (a slot into a
        ridge: the ridge's flank).
    seeds : (n,) bool, optional
        Points whose measurement may start a region (default: all). The
        others join the component they touch but do not count towards
        ``min_area`` and ``min_points``: measurements too weak to stand on
        their own (a thin reference trace) extend a change, never make one.

    Returns
    -------
    region : (n,) int64
        Region id per point, -1 for unchanged, no data and dropped.
    regions : tuple of Region
        Largest volume first.
    """
    n = len(points)
    labels = np.full(n, -1, dtype=np.int64)
    counts = np.ones(n) if seeds is None else np.asarray(seeds, dtype=np.float64)
    candidates: list[tuple[float, str, np.ndarray, float]] = []
    quiet = ~np.isnan(distance) & ~changed
    quiet_idx = np.flatnonzero(quiet)
    quiet_tree = cKDTree(points[quiet_idx]) if len(quiet_idx) else None
    for kind, mask in (("removed", changed & (distance < 0)), ("added", changed & (distance > 0))):
        idx = np.flatnonzero(mask)
        if len(idx) == 0:
            continue
        pairs = cKDTree(points[idx]).query_pairs(link_radius, output_type="ndarray")
        graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(len(idx), len(idx)))
        count, comp = connected_components(graph, directed=False)
        if bridge_radius > link_radius and count > 1:
            # Every join takes in a component that is a change on its own:
            # joining fragments below the minimum to each other would let
            # noise pass it, so no join can make a region of its own.
            own = np.bincount(comp, weights=np.maximum(footprint[idx], 0.0) * counts[idx], minlength=count)
            big = (own >= min_area) & (np.bincount(comp, weights=counts[idx], minlength=count) >= min_points)
            count, comp = bridge_components(points, idx, comp, bridge_radius, link_radius,
                                            quiet_tree, big)
        area = np.bincount(comp, weights=np.maximum(footprint[idx], 0.0) * counts[idx], minlength=count)
        sizes = np.bincount(comp, weights=counts[idx], minlength=count)
        for c in np.flatnonzero((area >= min_area) & (sizes >= min_points)):
            members = idx[comp == c]
            measured = None
            if reference_normals is not None and cell > 0:
                rim = _rim(points, members, quiet_idx, quiet_tree, link_radius)
                measured = grid_measure(points[members], reference_normals[members],
                                        depth[members], cell,
                                        column=column, sign=1.0 if kind == "removed" else -1.0,
                                        gap=bridge_radius,
                                        quiet=_quiet_near(points, quiet, members, link_radius),
                                        rim_normals=reference_normals[rim])
            if measured is None:
                measured = (float(np.maximum(footprint[members], 0.0).sum()),
                            abs(float(np.sum(footprint[members] * np.abs(depth[members])))))
            else:
                # The height grid sees the footprint's true extent: per-point
                # discs overstate it for a strip of overlapping views along an
                # edge, where stray far matches cluster. Only what was seen
                # counts here: filling the unseen in would let scattered
                # noise clusters grow past the minimum.
                if measured[2] < min_area:
                    continue
                measured = measured[:2]
            candidates.append((measured[1], kind, members, measured[0]))
    candidates.sort(key=lambda item: -item[0])
    regions = []
    for rid, (volume, kind, members, region_area) in enumerate(candidates):
        labels[members] = rid
        pts = points[members]
        regions.append(Region(
            id=rid, kind=kind, points=len(members),
            area=region_area, volume=volume,
            max_depth=float(np.abs(depth[members]).max()),
            centroid=tuple(float(v) for v in pts.mean(axis=0)),
            bbox={"min": pts.min(axis=0).tolist(), "max": pts.max(axis=0).tolist()},
            mean_distance=float(distance[members].mean())))
    return labels, tuple(regions)


#: A footprint is flat enough for the height grid when the old surface's
#: normals over it average to at least this length (about 18 degrees spread).
FLAT_RESULTANT = 0.95
#: With exact columns to the old surface (a mesh reference) the grid only
#: needs each column to cross the region about once: normals within about
#: 50 degrees of the axis on average.
COLUMN_RESULTANT = 0.6
#: A point's closest old face is another one than its column meets when its
#: normal lies more than 45 degrees off the region's axis.
ASIDE_COS = float(np.cos(np.radians(45.0)))
#: An unseen hole in a region's footprint is the region's when at least
#: this share of the cells around it are the region's (the rest measured
#: unchanged surface).
HOLE_BORDER_SHARE = 0.5


def _rim(points: np.ndarray, members: np.ndarray, quiet_idx: np.ndarray,
         quiet_tree: cKDTree | None, radius: float) -> np.ndarray:
    """Indices of the unchanged measured points within ``radius`` of the members."""
    if quiet_tree is None:
        return np.zeros(0, dtype=np.int64)
    near = quiet_tree.query_ball_point(points[members], r=radius, workers=-1, return_sorted=False)
    hits = [np.asarray(n, dtype=np.int64) for n in near if len(n)]
    return quiet_idx[np.unique(np.concatenate(hits))] if hits else np.zeros(0, dtype=np.int64)


def _quiet_near(points: np.ndarray, quiet: np.ndarray, members: np.ndarray,
                margin: float) -> np.ndarray:
    """(q, 3): the unchanged measured points inside the members' box grown by ``margin``."""
    pts = points[members]
    lo, hi = pts.min(axis=0) - margin, pts.max(axis=0) + margin
    inside = quiet & (points >= lo).all(axis=1) & (points <= hi).all(axis=1)
    return points[inside]


def bridge_components(points: np.ndarray, idx: np.ndarray, comp: np.ndarray, bridge_radius: float,
                      link_radius: float, quiet_tree: cKDTree | None,
                      joinable: np.ndarray | None = None) -> tuple[int, np.ndarray]:
    """Join components across gaps that hold no measured unchanged point.

    For each pair of components with points closer than ``bridge_radius``,
    their closest pair is looked at: when no unchanged point with data lies
    within ``link_radius`` of its midpoint or of the points a third and two
    thirds of the way, the gap is surface nobody saw (or air, across a
    slot), not stable surface between two changes, and they are joined.

    Parameters
    ----------
    points : (n, 3) float
    idx : (m,) int
        The changed points of one sign (indices into ``points``).
    comp : (m,) int
        Their component labels.
    bridge_radius, link_radius : float
    quiet_tree : cKDTree or None
        Over the unchanged points with data.
    joinable : (count,) bool, optional
        Components every join must take in one of (default all).

    Returns
    -------
    count, comp : int, (m,) int64
        Relabelled components.
    """
    pts = points[idx]
    pairs = cKDTree(pts).query_pairs(bridge_radius, output_type="ndarray")
    if len(pairs) == 0:
        return int(comp.max()) + 1, comp
    pairs = pairs[comp[pairs[:, 0]] != comp[pairs[:, 1]]]
    if joinable is not None:
        pairs = pairs[joinable[comp[pairs[:, 0]]] | joinable[comp[pairs[:, 1]]]]
    if len(pairs) == 0:
        return int(comp.max()) + 1, comp
    gap = np.linalg.norm(pts[pairs[:, 0]] - pts[pairs[:, 1]], axis=1)
    key = np.sort(comp[pairs], axis=1)
    order = np.lexsort((gap, key[:, 1], key[:, 0]))
    key, pairs = key[order], pairs[order]
    first = np.ones(len(key), dtype=bool)
    first[1:] = (key[1:] != key[:-1]).any(axis=1)
    key, pairs = key[first], pairs[first]
    a, b = pts[pairs[:, 0]], pts[pairs[:, 1]]
    open_gap = np.ones(len(pairs), dtype=bool)
    if quiet_tree is not None:
        for t in (1.0 / 3.0, 0.5, 2.0 / 3.0):
            probe = a + t * (b - a)
            d, _ = quiet_tree.query(probe, distance_upper_bound=link_radius, workers=-1)
            open_gap &= ~np.isfinite(d)
    key = key[open_gap]
    n_comp = int(comp.max()) + 1
    if len(key) == 0:
        return n_comp, comp
    graph = coo_matrix((np.ones(len(key)), (key[:, 0], key[:, 1])), shape=(n_comp, n_comp))
    count, joined = connected_components(graph, directed=False)
    return int(count), joined[comp].astype(np.int64)


def grid_measure(points: np.ndarray, normals: np.ndarray, depth: np.ndarray,
                 cell: float, *, column: ColumnDepth | None = None,
                 sign: float = 1.0, gap: float = 0.0,
                 quiet: np.ndarray | None = None,
                 rim_normals: np.ndarray | None = None) -> tuple[float, float, float] | None:
    """Area and volume of one region from a height grid over its footprint.

    Each point drops onto the old surface along its normal (``p - depth n``),
    the feet are binned on a grid in the footprint's plane, and each cell
    holds the largest displacement over it, so the walls of a boss or a
    hole (which add no footprint of their own) and blurred normals at its
    edges are not counted twice. Cells on the outline are on average half
    inside and count half.

    Parameters
    ----------
    points, normals : (m, 3) float
        The region's points and the old surface's unit normal at each.
    depth : (m,) float
        Signed displacement along ``normals``.
    cell : float
    column : callable, optional
        See :func:`group_regions`. With it, each point's height is its
        column along the region's mean normal to the old surface, taken as
        ``|depth|`` plus the column's excess over the raw closest distance
        (the excess is free of the point's noise to first order, ``depth``
        is already averaged); the point is binned where it lies, which along
        that one axis is where its column meets the old surface.
    sign : float
        +1 for removed (columns go outward), -1 for added.
    gap : float
        Gaps in the footprint up to this wide (units) are filled, each
        filled cell taking its nearest occupied cell's height: the floor
        of a slot no view saw between its seen walls. Below one cell,
        one-cell gaps of the sampling only.
    quiet : (q, 3) float, optional
        Measured unchanged points around the region. Empty cells closed in
        by the footprint and these points' cells are filled when at least
        :data:`HOLE_BORDER_SHARE` of the cells around them are the
        footprint's (the unseen floor and far wall of a slot), and left
        open otherwise (the unchanged middle of a ring groove is measured,
        so it is no hole at all).
    rim_normals : (r, 3) float, optional
        The old surface's normals at the unchanged points along the
        region's outline. They join the region's own in the mean that
        sets the axis: deep in a slot cut into a ridge every point's
        closest old face is a flank, and only the rim says which way the
        slot opens.

    Returns
    -------
    (area, volume, seen_area), or None when the old surface is too curved
    under the region for one plane (the caller then sums per-point
    footprints). ``seen_area`` leaves out what was filled in for lack of
    data, beyond one-cell sampling gaps.
    """
    ok = np.isfinite(normals).all(axis=1)
    if ok.sum() < 3:
        return None
    around = normals[ok]
    if rim_normals is not None and len(rim_normals):
        rim_normals = rim_normals[np.isfinite(rim_normals).all(axis=1)]
        around = np.concatenate([around, rim_normals])
    mean = around.mean(axis=0)
    if np.linalg.norm(mean) < (COLUMN_RESULTANT if column is not None else FLAT_RESULTANT):
        return None
    axis = mean / np.linalg.norm(mean)
    if column is not None:
        # Only points whose closest old face is another one than their
        # column meets (its normal far off the axis: a ridge's flank, deep
        # in a slot) are measured along the column and binned where they
        # lie; the others drop along their own normal as without columns
        # (binned where they lie, a tilted wall's overhang would count the
        # air under it).
        aside = normals[ok] @ axis < ASIDE_COS
        feet = points[ok] - np.where(aside, 0.0, depth[ok])[:, None] * normals[ok]
        excess = np.asarray(column(points[ok], axis, sign), dtype=np.float64)
        # A column that runs far past the region's deepest point along a
        # grazing line is not its depth; nor is one that found no old surface.
        limit = 2.0 * float(np.abs(depth[ok]).max())
        bad = ~np.isfinite(excess) | (excess > limit) | ~aside
        heights = np.abs(depth[ok]) + np.where(bad, 0.0, np.maximum(excess, 0.0))
    else:
        feet = points[ok] - depth[ok, None] * normals[ok]
        heights = np.abs(depth[ok])
    u = np.cross(axis, [1.0, 0.0, 0.0] if abs(axis[0]) < 0.9 else [0.0, 1.0, 0.0])
    u /= np.linalg.norm(u)
    v = np.cross(axis, u)
    ij = np.floor(np.column_stack([feet @ u, feet @ v]) / cell).astype(np.int64)
    origin = ij.min(axis=0)
    ij -= origin
    shape = tuple(ij.max(axis=0) + 1)
    height = np.zeros(shape)
    np.maximum.at(height, (ij[:, 0], ij[:, 1]), heights)
    occupied = np.zeros(shape, dtype=bool)
    occupied[ij[:, 0], ij[:, 1]] = True
    # Close gaps left by the sampling and by what no view saw; a filled cell
    # takes the largest height near it. Then weight the outline by half.
    from scipy import ndimage

    # Where measured unchanged points project (over the region's span along
    # the axis) the old surface is still there: never filled.
    seen_cells = np.zeros(shape, dtype=bool)
    if quiet is not None and len(quiet):
        along = points[ok] @ axis
        near = (quiet @ axis >= along.min() - cell) & (quiet @ axis <= along.max() + cell)
        qij = np.floor(np.column_stack([quiet[near] @ u, quiet[near] @ v]) / cell).astype(np.int64)
        qij -= origin
        inside = ((qij >= 0) & (qij < np.asarray(shape))).all(axis=1)
        seen_cells[qij[inside, 0], qij[inside, 1]] = True
        # Close the sampling's one-cell gaps in the measured surface as well.
        seen_cells |= ndimage.binary_closing(np.pad(seen_cells, 1), structure=np.ones((3, 3)))[1:-1, 1:-1]
    seen_cells &= ~occupied
    # One-cell gaps of the sampling first.
    filled = ndimage.binary_closing(np.pad(occupied, 1))[1:-1, 1:-1] & ~seen_cells | occupied
    seen_area = _outline_weighted(filled) * cell**2
    # Holes: empty cells closed in by the footprint and by measured unchanged
    # surface. One bounded mostly by the footprint is what no view saw of
    # the change (a slot's floor and far wall); one bounded mostly by
    # unchanged surface is not the region's.
    wall = filled | seen_cells
    holes = ndimage.binary_fill_holes(np.pad(wall, 1))[1:-1, 1:-1] & ~wall
    hole_fill = np.zeros(shape, dtype=bool)
    if holes.any():
        label, count = ndimage.label(holes)
        touching = ndimage.grey_dilation(label, size=3)
        border = (touching > 0) & wall
        around = np.bincount(touching[border], minlength=count + 1)
        by_region = np.bincount(touching[border], weights=filled[border], minlength=count + 1)
        ours = by_region >= HOLE_BORDER_SHARE * np.maximum(around, 1)
        ours[0] = False
        hole_fill = ours[label]
        filled |= hole_fill
    # A closing with a disc of half the gap fills unmeasured gaps and bays up
    # to ``gap`` wide and never grows the footprint past its outline.
    r = max(1, int(np.ceil(0.5 * gap / cell))) if gap > 0 else 1
    yy, xx = np.mgrid[-r:r + 1, -r:r + 1]
    disc = xx**2 + yy**2 <= r * r if r > 1 else None
    closed = ndimage.binary_closing(np.pad(filled, r), structure=disc)[r:-r, r:-r]
    filled |= closed & ~seen_cells
    if (filled & ~occupied).any():
        # A gap cell takes its nearest occupied cell's height (the largest
        # within reach would lift a dome's whole outline to its top); an
        # unseen hole the largest height on its border: what no view saw
        # lies below what the views saw around it (the deepest seen wall of
        # a slot bounds its floor from above).
        _, (ni, nj) = ndimage.distance_transform_edt(~occupied, return_indices=True)
        fill = np.where(filled & ~occupied, height[ni, nj], 0.0)
        if hole_fill.any():
            label, count = ndimage.label(hole_fill)
            border = ndimage.grey_dilation(label, size=3) * occupied
            rim_height = ndimage.maximum(height, border, index=np.arange(1, count + 1))
            rim_height = np.concatenate([[0.0], np.nan_to_num(np.asarray(rim_height, dtype=np.float64))])
            fill = np.where(hole_fill, rim_height[label], fill)
        height = np.where(occupied, height, fill)
    weight = _outline_weights(filled)
    return float(weight.sum() * cell**2), float((weight * height).sum() * cell**2), float(seen_area)


def _outline_weights(filled: np.ndarray) -> np.ndarray:
    """Cell weights of a footprint: 1 inside, 0.5 on the outline (half in on average), 0 outside."""
    from scipy import ndimage

    interior = ndimage.binary_erosion(np.pad(filled, 1))[1:-1, 1:-1]
    return np.where(interior, 1.0, 0.5) * filled


def _outline_weighted(filled: np.ndarray) -> float:
    """Footprint area in cells, the outline counted half."""
    return float(_outline_weights(filled).sum())
