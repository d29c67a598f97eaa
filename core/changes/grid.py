"""A region's area and volume from a height grid over its footprint on the old surface.

:func:`grid_measure` bins the region's feet on the old surface into cells in
the footprint's plane, each cell holding the largest displacement over it;
gaps the sampling and the views left are filled, holes bounded by measured
unchanged surface are not, and the outline counts half.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

#: ``column(points (m, 3), axis (3,), sign) -> (m,)``: how much longer the
#: column from each point along ``sign * axis`` to the old surface is than
#: the point's closest distance to it; NaN where the column finds none.
ColumnDepth = Callable[[np.ndarray, np.ndarray, float], np.ndarray]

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
#: A cell of a seen top or underside that holds no point of it borrows the
#: nearest such cell's height this many cells away at most (the sampling's gaps).
UNDERSIDE_REACH_CELLS = 2.0


@dataclass(frozen=True)
class GridMeasure:
    """Area and volume of a region by its height grid.

    Attributes
    ----------
    area : float
        Footprint (units squared), filled gaps and unseen holes included.
    volume : float
        Units cubed, positive.
    seen_area : float
        The footprint without what was filled in for lack of data, beyond
        one-cell sampling gaps.
    """

    area: float
    volume: float
    seen_area: float


def grid_measure(points: np.ndarray, normals: np.ndarray, depth: np.ndarray,
                 cell: float, *, column: ColumnDepth | None = None,
                 sign: float = 1.0, gap: float = 0.0,
                 quiet: np.ndarray | None = None,
                 rim_normals: np.ndarray | None = None,
                 facing_back: np.ndarray | None = None) -> GridMeasure | None:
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
    facing_back : (m,) bool, optional
        Points whose new surface faces back towards the old one: the
        underside of an overhang (a glued handle's arch, a blob's lower
        flank). A cell whose column holds such a point below its top holds
        air from the old surface up to it, so the cell counts the top's
        height less the underside's, not the whole column.

    Returns
    -------
    GridMeasure, or None when the old surface is too curved under the
    region for one plane (the caller then sums per-point footprints).
    """
    ok = np.isfinite(normals).all(axis=1)
    if ok.sum() < 3:
        return None
    axis = _axis(normals[ok], rim_normals, column)
    if axis is None:
        return None
    feet, heights = _feet_and_heights(points[ok], normals[ok], depth[ok], axis, column, sign)
    back = None if facing_back is None else np.asarray(facing_back, dtype=bool)[ok]
    grid = _grid(feet, heights, axis, cell, back)
    seen_cells = _seen_cells(grid, points[ok] @ axis, quiet, axis, cell)
    footprint = _footprint(grid, seen_cells, gap, cell)
    height = _filled_heights(grid, footprint)
    weight = _outline_weights(footprint.filled)
    return GridMeasure(area=float(weight.sum() * cell**2), volume=float((weight * height).sum() * cell**2),
                       seen_area=footprint.seen_area)


def _axis(normals: np.ndarray, rim_normals: np.ndarray | None,
          column: ColumnDepth | None) -> np.ndarray | None:
    """The region's one axis: the mean of the old surface's normals (and its rim's), None if too spread."""
    around = normals
    if rim_normals is not None and len(rim_normals):
        rim_normals = rim_normals[np.isfinite(rim_normals).all(axis=1)]
        around = np.concatenate([around, rim_normals])
    mean = around.mean(axis=0)
    if np.linalg.norm(mean) < (COLUMN_RESULTANT if column is not None else FLAT_RESULTANT):
        return None
    axis: np.ndarray = mean / np.linalg.norm(mean)
    return axis


def _feet_and_heights(points: np.ndarray, normals: np.ndarray, depth: np.ndarray, axis: np.ndarray,
                      column: ColumnDepth | None, sign: float) -> tuple[np.ndarray, np.ndarray]:
    """Where each point is binned (m, 3) and the height it gives its cell (m,)."""
    if column is None:
        return points - depth[:, None] * normals, np.abs(depth)
    # Only points whose closest old face is another one than their
    # column meets (its normal far off the axis: a ridge's flank, deep
    # in a slot) are measured along the column and binned where they
    # lie; the others drop along their own normal as without columns
    # (binned where they lie, a tilted wall's overhang would count the
    # air under it).
    aside = normals @ axis < ASIDE_COS
    feet = points - np.where(aside, 0.0, depth)[:, None] * normals
    excess = np.asarray(column(points, axis, sign), dtype=np.float64)
    # A column that runs far past the region's deepest point along a
    # grazing line is not its depth; nor is one that found no old surface.
    limit = 2.0 * float(np.abs(depth).max())
    bad = ~np.isfinite(excess) | (excess > limit) | ~aside
    return feet, np.abs(depth) + np.where(bad, 0.0, np.maximum(excess, 0.0))


def _borrowed(heights: np.ndarray) -> np.ndarray:
    """``heights`` (-inf: no point) with empty cells given the nearest filled
    cell's height up to :data:`UNDERSIDE_REACH_CELLS` away."""
    missing = ~np.isfinite(heights)
    if not missing.any() or missing.all():
        return heights
    gap, (ni, nj) = ndimage.distance_transform_edt(missing, return_indices=True)
    return np.where(missing & (gap <= UNDERSIDE_REACH_CELLS), heights[ni, nj], heights)


@dataclass(frozen=True)
class _Grid:
    """Cells in the footprint's plane (basis ``u``, ``v``; cell ``origin`` at index 0)."""

    u: np.ndarray
    v: np.ndarray
    origin: np.ndarray
    height: np.ndarray  # (a, b): the largest height binned into each cell
    occupied: np.ndarray  # (a, b) bool

    @property
    def shape(self) -> tuple[int, int]:
        return (int(self.height.shape[0]), int(self.height.shape[1]))


def _grid(feet: np.ndarray, heights: np.ndarray, axis: np.ndarray, cell: float,
          facing_back: np.ndarray | None = None) -> _Grid:
    """The feet binned on a grid across ``axis``, each cell the material's height over it.

    That is the largest height binned into the cell, less the highest
    underside (``facing_back``) seen below the top in that cell.
    """
    u = np.cross(axis, [1.0, 0.0, 0.0] if abs(axis[0]) < 0.9 else [0.0, 1.0, 0.0])
    u /= np.linalg.norm(u)
    v = np.cross(axis, u)
    ij = np.floor(np.column_stack([feet @ u, feet @ v]) / cell).astype(np.int64)
    origin = ij.min(axis=0)
    ij -= origin
    shape = tuple(ij.max(axis=0) + 1)
    height = np.zeros(shape)
    np.maximum.at(height, (ij[:, 0], ij[:, 1]), heights)
    if facing_back is not None and facing_back.any() and (~facing_back).any():
        front = ~facing_back
        top = np.full(shape, -np.inf)
        np.maximum.at(top, (ij[front, 0], ij[front, 1]), heights[front])
        under = np.full(shape, -np.inf)
        np.maximum.at(under, (ij[facing_back, 0], ij[facing_back, 1]), heights[facing_back])
        # The sampling leaves some cells of a seen top or underside without
        # a point of it: those take the nearest such cell's height.
        top, under = _borrowed(top), _borrowed(under)
        # Only an underside below a seen top is air under material; a cell
        # whose top no view saw keeps its largest height.
        hollow = np.isfinite(top) & np.isfinite(under) & (under < top)
        height = np.where(hollow, top - np.maximum(under, 0.0), height)
    occupied = np.zeros(shape, dtype=bool)
    occupied[ij[:, 0], ij[:, 1]] = True
    return _Grid(u=u, v=v, origin=origin, height=height, occupied=occupied)


def _seen_cells(grid: _Grid, along: np.ndarray, quiet: np.ndarray | None, axis: np.ndarray,
                cell: float) -> np.ndarray:
    """Empty cells where measured unchanged points project (over the region's
    span ``along`` the axis): the old surface is still there, never filled."""
    shape = grid.shape
    seen_cells = np.zeros(shape, dtype=bool)
    if quiet is not None and len(quiet):
        near = (quiet @ axis >= along.min() - cell) & (quiet @ axis <= along.max() + cell)
        qij = np.floor(np.column_stack([quiet[near] @ grid.u, quiet[near] @ grid.v]) / cell).astype(np.int64)
        qij -= grid.origin
        inside = ((qij >= 0) & (qij < np.asarray(shape))).all(axis=1)
        seen_cells[qij[inside, 0], qij[inside, 1]] = True
        # Close the sampling's one-cell gaps in the measured surface as well.
        seen_cells |= ndimage.binary_closing(np.pad(seen_cells, 1), structure=np.ones((3, 3)))[1:-1, 1:-1]
    return seen_cells & ~grid.occupied


@dataclass(frozen=True)
class _Footprint:
    """The cells a region covers once gaps are closed."""

    filled: np.ndarray  # (a, b) bool
    hole_fill: np.ndarray  # (a, b) bool: unseen holes taken as the region's
    seen_area: float


def _footprint(grid: _Grid, seen_cells: np.ndarray, gap: float, cell: float) -> _Footprint:
    """Close gaps left by the sampling and by what no view saw."""
    occupied = grid.occupied
    # One-cell gaps of the sampling first.
    filled = ndimage.binary_closing(np.pad(occupied, 1))[1:-1, 1:-1] & ~seen_cells | occupied
    seen_area = _outline_weighted(filled) * cell**2
    # Holes: empty cells closed in by the footprint and by measured unchanged
    # surface. One bounded mostly by the footprint is what no view saw of
    # the change (a slot's floor and far wall); one bounded mostly by
    # unchanged surface is not the region's.
    wall = filled | seen_cells
    holes = ndimage.binary_fill_holes(np.pad(wall, 1))[1:-1, 1:-1] & ~wall
    hole_fill = np.zeros(grid.shape, dtype=bool)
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
    return _Footprint(filled=filled, hole_fill=hole_fill, seen_area=float(seen_area))


def _filled_heights(grid: _Grid, footprint: _Footprint) -> np.ndarray:
    """Heights with the filled cells' given.

    A gap cell takes its nearest occupied cell's height (the largest within
    reach would lift a dome's whole outline to its top); an unseen hole the
    largest height on its border: what no view saw lies below what the views
    saw around it (the deepest seen wall of a slot bounds its floor from above).
    """
    occupied, height, filled, hole_fill = grid.occupied, grid.height, footprint.filled, footprint.hole_fill
    if not (filled & ~occupied).any():
        return height
    _, (ni, nj) = ndimage.distance_transform_edt(~occupied, return_indices=True)
    fill = np.where(filled & ~occupied, height[ni, nj], 0.0)
    if hole_fill.any():
        label, count = ndimage.label(hole_fill)
        border = ndimage.grey_dilation(label, size=3) * occupied
        rim_height = ndimage.maximum(height, border, index=np.arange(1, count + 1))
        rim_height = np.concatenate([[0.0], np.nan_to_num(np.asarray(rim_height, dtype=np.float64))])
        fill = np.where(hole_fill, rim_height[label], fill)
    return np.where(occupied, height, fill)


def _outline_weights(filled: np.ndarray) -> np.ndarray:
    """Cell weights of a footprint: 1 inside, 0.5 on the outline (half in on average), 0 outside."""
    interior = ndimage.binary_erosion(np.pad(filled, 1))[1:-1, 1:-1]
    return np.where(interior, 1.0, 0.5) * filled


def _outline_weighted(filled: np.ndarray) -> float:
    """Footprint area in cells, the outline counted half."""
    return float(_outline_weights(filled).sum())
