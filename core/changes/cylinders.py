"""Cylinders along a point's normal: which reference points lie in one, and their robust figures.

The measuring kernel of :mod:`core.changes.m3c2` (chunked over the scan so memory stays
bounded): members of a cylinder, the median and spread of their offsets, and the test
that refuses points of an adjacent face a cylinder reaches across a sharp edge; and
:class:`Reach`, which tells the walk's segments in empty space from those worth a query.
Empty neighbour slots, empty cylinders and planes of fewer than three points are left
out of the arithmetic: the figures are the same, bit for bit.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

#: A patch is a clear plane when its spread across is this many times its
#: thickness (standard deviations): a disc of radius r has r/2 across, so
#: 0.1 mm noise on a 1 mm disc gives 5 and 0.5 mm noise on 1.3 mm about 1.3.
PLANE_CLARITY = 2.0
#: Points per vectorised query, bounding the (m, k, 3) temporaries.
CHUNK = 20_000
#: Reach reads a dense table of its grid up to this many cells (1 byte each).
MAX_REACH_CELLS = 32_000_000


class Reach:
    """Which places have any of a cloud's points within ``reach``: cells of that size, grown by one.

    A point within ``reach`` of ``x`` lies in ``x``'s cell or a neighbour of
    it, so where no grown cell holds ``x`` a neighbour query would find
    nothing: a walk's segments in empty space need no query.
    """

    def __init__(self, points: np.ndarray, reach: float) -> None:
        # A hair wider, so rounding in the cell arithmetic cannot drop a point at exactly ``reach``.
        self.cell = float(reach) * (1.0 + 1e-9)
        self.corner = points.min(axis=0) - 2.0 * self.cell
        ijk = np.floor((points - self.corner) / self.cell).astype(np.int64)
        self.dims = ijk.max(axis=0, initial=0) + 3
        ijk = np.column_stack(np.unravel_index(np.unique(np.ravel_multi_index(ijk.T, self.dims)), self.dims))
        offsets = np.stack(np.meshgrid(*([np.arange(-1, 2)] * 3), indexing="ij"), axis=-1).reshape(-1, 3)
        grown = (ijk[:, None, :] + offsets[None, :, :]).reshape(-1, 3)
        self.keys = np.unique(np.ravel_multi_index(grown.T, self.dims))
        # A direct read of a dense grid where it is small enough, else a binary search of the keys.
        self.table: np.ndarray | None = None
        if int(np.prod(self.dims)) <= MAX_REACH_CELLS:
            self.table = np.zeros(int(np.prod(self.dims)), dtype=bool)
            self.table[self.keys] = True

    def near(self, x: np.ndarray) -> np.ndarray:
        """(m,) bool: False where no point of the cloud lies within ``reach`` of ``x`` (m, 3)."""
        q = (x - self.corner) / self.cell
        ijk = q.astype(np.int64)  # the floor where q >= 0; q < 0 is outside
        inside = (q >= 0).all(axis=1) & (ijk < self.dims).all(axis=1)
        flat = np.where(inside, (ijk[:, 0] * self.dims[1] + ijk[:, 1]) * self.dims[2] + ijk[:, 2], 0)
        if self.table is not None:
            return inside & self.table[flat]
        pos = np.clip(np.searchsorted(self.keys, flat), 0, len(self.keys) - 1)
        return inside & (self.keys[pos] == flat)


def cylinder_members(idx: np.ndarray, centre_t: np.ndarray | float, half_length: float,
                      points: np.ndarray, normals: np.ndarray, other: np.ndarray,
                      tree: cKDTree, radius: float, k_query: int,
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Neighbours of the segments' centres and whether each lies in the cylinder.

    Returns ``(nbr, t, inside)``: ``(m, k)`` neighbour indices (0 for none),
    their axial coordinates relative to ``points[idx]`` and a mask of those
    inside ``radius`` of the axis within ``half_length`` of ``centre_t``.
    ``k`` is at most ``k_query``: only as many columns as the fullest row
    found.
    """
    p = points[idx]
    nrm = normals[idx]
    centre_t = np.broadcast_to(np.asarray(centre_t, dtype=np.float64), (len(idx),))
    centres = p + centre_t[:, None] * nrm
    ball = float(np.hypot(radius, half_length))
    dist, nbr = tree.query(centres, k=k_query, distance_upper_bound=ball, workers=-1)
    valid = np.isfinite(dist)
    # Missing neighbours sort last and lie in no cylinder: the columns no row
    # fills and the rows with none (segments in empty space, most of a walk)
    # are left out of the arithmetic.
    found = valid.sum(axis=1)
    width = int(found.max(initial=0))
    m = len(idx)
    if width == 0:
        return np.zeros((m, 0), dtype=np.int64), np.zeros((m, 0)), np.zeros((m, 0), dtype=bool)
    rows = np.flatnonzero(found > 0)
    every = len(rows) == m
    valid = valid[:, :width] if every else valid[rows, :width]
    safe_rows = np.where(valid, nbr[:, :width] if every else nbr[rows, :width], 0)
    p_rows, nrm_rows, c_rows = (p, nrm, centre_t) if every else (p[rows], nrm[rows], centre_t[rows])
    # np.take, not other[safe_rows]: the same rows, gathered several times faster.
    v = np.take(other, safe_rows, axis=0) - p_rows[:, None, :]      # (m, k, 3)
    t_rows = np.einsum("mkj,mj->mk", v, nrm_rows)
    lateral2 = np.einsum("mkj,mkj->mk", v, v) - t_rows * t_rows
    inside_rows = valid & (lateral2 <= radius * radius) & (np.abs(t_rows - c_rows[:, None]) <= half_length)
    if every:
        return safe_rows, t_rows, inside_rows
    safe = np.zeros((m, width), dtype=np.int64)
    t = np.zeros((m, width))
    inside = np.zeros((m, width), dtype=bool)
    safe[rows], t[rows], inside[rows] = safe_rows, t_rows, inside_rows
    return safe, t, inside


def _measure_chunk(idx: np.ndarray, centre_t: np.ndarray | float, half_length: float,
                   scan_points: np.ndarray, scan_normals: np.ndarray, reference_points: np.ndarray,
                   reference_normals: np.ndarray, reference_tree: cKDTree, radius: float, cos_min: float,
                   k_query: int, band: float) -> tuple[np.ndarray, ...]:
    """Compatible reference points in one cylinder segment per point.

    Returns ``(t, n_compatible, n_facing_away, mean_normal)``: the median
    axial offset of the compatible points (NaN if none), their count, the
    count of in-cylinder points facing away, and the compatible points'
    mean unit normal (m, 3), and their robust axial spread.
    """
    nbr, t, inside = cylinder_members(idx, centre_t, half_length, scan_points, scan_normals,
                                       reference_points, reference_tree, radius, k_query)
    m = len(idx)
    median, spread = np.full(m, np.nan), np.full(m, np.nan)
    n_ok, n_away = np.zeros(m, dtype=np.int64), np.zeros(m, dtype=np.int64)
    mean_n = np.zeros((m, 3))
    # An empty cylinder has no median, no count and a zero mean normal.
    rows = np.flatnonzero(inside.any(axis=1))
    if len(rows) == 0:
        return median, n_ok, n_away, mean_n, spread
    at = idx[rows]
    width = int(inside.sum(axis=1).max(initial=0))
    order = np.argsort(~inside[rows], axis=1, kind="stable")[:, :width]
    nbr, t, inside = (np.take_along_axis(a[rows], order, axis=1) for a in (nbr, t, inside))
    ref_n = np.take(reference_normals, nbr, axis=0)
    cos = np.einsum("mkj,mj->mk", ref_n, scan_normals[at])
    compatible = inside & (cos > cos_min)
    members = np.take(reference_points, nbr, axis=0)
    compatible &= ~_not_crossed(members, t, compatible, scan_points[at], scan_normals[at], cos_min, band)[:, None]
    n_ok[rows] = compatible.sum(axis=1)
    n_away[rows] = (inside & ~compatible).sum(axis=1)
    normal = np.einsum("mk,mkj->mj", compatible.astype(np.float64), ref_n)
    mean_n[rows] = normal / np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-300)
    median[rows] = _masked_median(t, compatible)
    spread[rows] = _masked_spread(t, compatible, median[rows])
    return median, n_ok, n_away, mean_n, spread


def _not_crossed(members: np.ndarray, t: np.ndarray, mask: np.ndarray, start: np.ndarray, axis: np.ndarray,
                 cos_min: float, band: float) -> np.ndarray:
    """True where the masked points lie on a clear plane that the cylinder's axis does not pierce among them.

    Near a sharp edge the cylinder reaches the adjacent face, and normals
    estimated over a neighbourhood that spans the edge lean toward it far
    enough to pass the compatibility test (both clouds' normals: the scan
    point's own leans too): the median offset of those points is a place
    along that face, not a distance to this point's surface (the wall of a
    bore or a channel just below its rim came out "added" by half the
    wall's width). Their *positions* do not lean: fitted with a plane they
    give the adjacent face's true orientation, and the axis either runs
    along that plane or meets it away from where its points lie along the
    axis. A surface the axis truly meets is met where its points are, to
    within their noise (half the ``band``) and the median's own scatter.
    A plane is judged only when clear, its thickness well under its
    extent (:data:`PLANE_CLARITY`); a noisy or two-faced patch is left to
    the normals as before.

    Parameters
    ----------
    members : (m, k, 3) float
        Cylinder neighbours' positions.
    t : (m, k) float
        Their axial coordinates.
    mask : (m, k) bool
        The compatible ones.
    start, axis : (m, 3) float
        The cylinders' scan points and unit axes.
    band : float
        The noise band of a distance (both clouds).

    Returns
    -------
    (m,) bool
    """
    out = np.zeros(len(mask), dtype=bool)
    # Fewer than three points make no plane: only the other rows are fitted.
    rows = np.flatnonzero(mask.sum(axis=1) >= 3)
    if len(rows) == 0:
        return out
    members, t, mask, start, axis = members[rows], t[rows], mask[rows], start[rows], axis[rows]
    weight = mask.astype(np.float64)
    count = weight.sum(axis=1)
    mean = np.einsum("mk,mkj->mj", weight, members) / np.maximum(count, 1.0)[:, None]
    centred = (members - mean[:, None, :]) * weight[..., None]
    values, vectors = np.linalg.eigh(np.einsum("mki,mkj->mij", centred, centred))
    plane = vectors[:, :, 0]
    clear = values[:, 1] > PLANE_CLARITY**2 * np.maximum(values[:, 0], 1e-300)
    facing = np.einsum("mj,mj->m", plane, axis)
    runs_along = np.abs(facing) <= cos_min
    # Where the axis meets the fitted plane, against where its points lie along it.
    with np.errstate(divide="ignore", invalid="ignore"):
        t_cross = np.einsum("mj,mj->m", mean - start, plane) / facing
    median = _masked_median(t, mask)
    spread = np.nan_to_num(_masked_spread(t, mask, median))
    tolerance = 0.5 * band + 2.0 * spread / np.sqrt(np.maximum(count, 1.0))
    elsewhere = ~(np.abs(t_cross - median) <= tolerance)
    out[rows] = clear & (runs_along | elsewhere)
    return out


def _scan_crossing_chunk(idx: np.ndarray, centre_t: np.ndarray | float, step: float,
                         scan_points: np.ndarray, scan_normals: np.ndarray, scan_tree: cKDTree,
                         radius: float, k_query: int, block_count: int, own_band: float) -> np.ndarray:
    """True where the scan's own surface crosses the segment (the line leaves free space).

    Own points within ``own_band`` of the point along the axis are its
    surface's scatter, not another surface.
    """
    _, t, inside = cylinder_members(idx, centre_t, step / 2.0, scan_points, scan_normals,
                                     scan_points, scan_tree, radius, k_query)
    return (inside & (np.abs(t) > own_band)).sum(axis=1) >= block_count


def _scan_side_chunk(idx: np.ndarray, centre_t: np.ndarray | float, half_length: float,
                     scan_points: np.ndarray, scan_normals: np.ndarray, scan_tree: cKDTree, radius: float,
                     cos_min: float, k_query: int) -> tuple[np.ndarray, ...]:
    """Median axial offset of each scan point's own compatible neighbours in its cylinder."""
    nbr, t, inside = cylinder_members(idx, centre_t, half_length, scan_points, scan_normals,
                                       scan_points, scan_tree, radius, k_query)
    cos = np.einsum("mkj,mj->mk", np.take(scan_normals, nbr, axis=0), scan_normals[idx])
    use = inside & (cos > cos_min)
    # Every point is its own neighbour, so the median always exists.
    median = np.nan_to_num(_masked_median(t, use))
    return median, np.maximum(use.sum(axis=1), 1), np.nan_to_num(_masked_spread(t, use, median))


def _chunked(func: Callable[..., tuple[np.ndarray, ...]],
             per_point_args: int = 1) -> Callable[..., tuple[np.ndarray, ...]]:
    """Run ``func(idx, *args)`` over slices of ``idx`` to bound the (m, k, 3) temporaries.

    The first ``per_point_args`` arguments after ``idx`` are sliced with it
    when they are arrays (a per-point ``centre_t``); the rest are shared.
    """
    def run(idx: np.ndarray, *args: Any) -> tuple[np.ndarray, ...]:
        parts = []
        for start in range(0, max(len(idx), 1), CHUNK):
            sl = slice(start, start + CHUNK)
            head = [a[sl] if isinstance(a, np.ndarray) else a for a in args[:per_point_args]]
            parts.append(func(idx[sl], *head, *args[per_point_args:]))
        return tuple(np.concatenate([p[i] for p in parts]) for i in range(len(parts[0])))
    return run


measure_cylinders = _chunked(_measure_chunk)
scan_crossings = _chunked(lambda *a: (_scan_crossing_chunk(*a),))
scan_sides = _chunked(_scan_side_chunk)


def masked_median(values: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Row-wise median of ``(m, k)`` ``values`` where ``mask`` holds; NaN for empty rows.

    One sort with the masked-out entries pushed to the end, then the middle
    of each row's valid prefix: several times faster than ``nanmedian``.
    """
    if values.shape[1] == 0:
        return np.full(len(values), np.nan)
    count = mask.sum(axis=1)
    ordered = np.sort(np.where(mask, values, np.inf), axis=1)
    rows = np.arange(len(values))
    lo = np.maximum((count - 1) // 2, 0)
    hi = np.minimum(count // 2, values.shape[1] - 1)
    out = 0.5 * (ordered[rows, lo] + ordered[rows, hi])
    out[count == 0] = np.nan
    return out


_masked_median = masked_median


def _masked_spread(values: np.ndarray, mask: np.ndarray, median: np.ndarray) -> np.ndarray:
    """Row-wise 1.4826 * median absolute deviation from ``median`` where ``mask`` holds."""
    return 1.4826 * _masked_median(np.abs(values - median[:, None]), mask)
