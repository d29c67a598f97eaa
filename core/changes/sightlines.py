"""Lines of sight walked through a cloud: the cells they pass and the surface they cross.

The geometric kernel of :mod:`core.changes.evidence`: a cell index over a cloud's
points and the walk of each line from a point to its sensor through it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from core.changes.cylinders import cylinder_members, masked_median

#: Surface points crossed count only when they face the sensor at least
#: this well (cosine of 75°): at more grazing angles a surface patch is a
#: sliver along the line, indistinguishable from passing beside it.
FACING_COS = float(np.cos(np.radians(75.0)))
#: A crossing's points must be centred on the line to within this fraction
#: of the radius (see the module docstring: a skimmed edge gives ~0.42).
BALANCE_FRACTION = 0.25
#: Candidates judged along one line at most (each rejected one an edge skimmed).
MAX_TRIES = 3
#: A cell's mean normal shorter than this (of unit normals) means two sides
#: of a wall share it: no plane.
COHERENT = 0.5
#: Line samples held at once (memory, not results).
CHUNK_SAMPLES = 2_000_000
#: Points per vectorised query, bounding the (m, k, 3) temporaries.
CHUNK = 20_000
#: Cells.lookup reads a dense table of the grid up to this many cells (8 bytes each).
MAX_TABLE_CELLS = 16_000_000



@dataclass(frozen=True)
class Cells:
    """A surface summarised per cubic cell: the mean of its points and their mean normal.

    Lines of sight are sampled through these cells first; only where a
    sample falls in a cell whose plane faces the sensor in front of the
    line's origin is the exact cylinder test run (:meth:`Walk.crossings`).
    """

    cell: float
    corner: np.ndarray      # (3,) the grid's lower corner
    dims: np.ndarray        # (3,) int64 cells per axis
    keys: np.ndarray        # (c,) int64 sorted flat indices of occupied cells
    mean: np.ndarray        # (c, 3)
    normal: np.ndarray      # (c, 3) unit, zero where the normals cancel (two sides of a wall)

    @classmethod
    def of(cls, points: np.ndarray, normals: np.ndarray, cell: float) -> Cells:
        corner = points.min(axis=0) - cell
        ijk = np.floor((points - corner) / cell).astype(np.int64)
        dims = ijk.max(axis=0) + 2
        keys, inverse, count = np.unique(np.ravel_multi_index(ijk.T, dims), return_inverse=True,
                                         return_counts=True)
        inverse = inverse.reshape(-1)
        mean = np.column_stack([np.bincount(inverse, weights=points[:, j]) for j in range(3)]) / count[:, None]
        total = np.column_stack([np.bincount(inverse, weights=normals[:, j]) for j in range(3)])
        length = np.linalg.norm(total, axis=1, keepdims=True)
        # Normals that mostly cancel (a wall's two faces in one cell) give no plane.
        coherent = length[:, 0] > COHERENT * count
        normal = np.where(coherent[:, None], total / np.maximum(length, 1e-300), 0.0)
        return cls(cell=float(cell), corner=corner, dims=dims, keys=keys, mean=mean, normal=normal)

    def lookup(self, x: np.ndarray) -> np.ndarray:
        """Index into ``keys`` of the cell holding each of ``x`` (..., 3), -1 where empty."""
        ijk = np.floor((x - self.corner) / self.cell).astype(np.int64)
        inside = ((ijk >= 0) & (ijk < self.dims)).all(axis=-1)
        flat = np.where(inside, np.ravel_multi_index(tuple(np.moveaxis(np.clip(ijk, 0, self.dims - 1), -1, 0)),
                                                     self.dims), -1)
        table = self._table()
        if table is not None:
            return np.where(inside, table[np.maximum(flat, 0)], -1)
        pos = np.clip(np.searchsorted(self.keys, flat), 0, len(self.keys) - 1)
        return np.where(inside & (self.keys[pos] == flat), pos, -1)

    def along(self, origins: np.ndarray, directions: np.ndarray, t: np.ndarray) -> np.ndarray:
        """:meth:`lookup` of the samples ``origins + t * directions``, (o, s) for (o, 3) lines and (s,) ``t``.

        The same cells as ``lookup`` of those points, computed one axis at a
        time on contiguous (o, s) arrays: several times faster than the
        (o, s, 3) samples.
        """
        table = self._table()
        if table is None:
            return self.lookup(origins[:, None, :] + t[None, :, None] * directions[:, None, :])
        inside = np.ones((len(origins), len(t)), dtype=bool)
        flat = np.zeros((len(origins), len(t)), dtype=np.int64)
        for j in range(3):
            q = ((origins[:, j, None] + t[None, :] * directions[:, j, None]) - self.corner[j]) / self.cell
            # Truncation is the floor where q >= 0, and q < 0 is outside anyway.
            ij = q.astype(np.int64)
            inside &= (q >= 0) & (ij < self.dims[j])
            flat = flat * int(self.dims[j]) + ij
        return np.where(inside, table[np.where(inside, flat, 0)], -1)

    def _table(self) -> np.ndarray | None:
        """Every cell's index into ``keys`` (-1 empty) as one array, when the grid is small enough.

        A direct read instead of a binary search per sample; made once per
        Cells (a frozen dataclass: kept in its ``__dict__``).
        """
        cells = int(np.prod(self.dims))
        if cells > MAX_TABLE_CELLS:
            return None
        table = self.__dict__.get("_lookup_table")
        if table is None:
            table = np.full(cells, -1, dtype=np.int64)
            table[self.keys] = np.arange(len(self.keys))
            object.__setattr__(self, "_lookup_table", table)
        return table


def _plane_crossing(cells: Cells, origins: np.ndarray, directions: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Where each line meets the plane of the cell its sample at ``t`` fell in, (c,) along the line.

    A candidate is the first sample of a line inside an occupied cell, up to
    a cell short of where the line crosses that cell's surface. The
    crossing is judged on the surface points nearest the window's centre:
    centred on the sample, a dense surface's nearest points all lay on the
    near side of the crossing, and a line through the middle of a pocket's
    old opening looked like one skimming its edge (814108984: 97 of 100
    such lines unbalanced). Kept within a cell of the sample.
    """
    at = cells.lookup(origins + t[:, None] * directions)
    found = at >= 0
    centre = np.array(t, dtype=np.float64)
    if found.any():
        k = at[found]
        normal, mean = cells.normal[k], cells.mean[k]
        along = np.einsum("ij,ij->i", directions[found], normal)
        start = origins[found] + t[found, None] * directions[found]
        with np.errstate(divide="ignore", invalid="ignore"):
            shift = np.einsum("ij,ij->i", mean - start, normal) / along
        shift = np.where(np.isfinite(shift), np.clip(shift, -cells.cell, cells.cell), 0.0)
        centre[found] = t[found] + shift
    return centre


def sight_directions(points: np.ndarray, sensors: np.ndarray) -> np.ndarray:
    """Unit vectors from each point toward its sensor, (n, 3); zero where they coincide."""
    offset = np.asarray(sensors, dtype=np.float64) - points
    length = np.linalg.norm(offset, axis=1, keepdims=True)
    return np.where(length > 0, offset / np.where(length > 0, length, 1.0), 0.0)


@dataclass(frozen=True)
class Walk:
    """Lines of sight followed for surface crossed in front of their origins."""

    radius: float
    max_depth: float
    margin: float
    min_count: int
    k_query: int

    def crossings(self, origins: np.ndarray, directions: np.ndarray, cells: Cells, surface: np.ndarray,
                  surface_normals: np.ndarray, surface_tree: cKDTree,
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The first crossing of ``surface`` along each line from ``origins`` toward the sensor.

        Each line is sampled every half cell up to ``max_depth``; a sample
        in a cell whose plane faces the line and lies in front of the origin
        by more than the margin is a candidate, judged by the exact cylinder
        test (:meth:`_crossing`); a rejected candidate (an edge skimmed)
        lets the next one along the line be tried.

        Returns
        -------
        hit : (o,) bool
        depth : (o,) float64
            How far the origin lies behind the crossed surface (median over
            its points, positive), NaN without a crossing.
        pairs : (p, 2) int64
            ``(origin, surface point)`` for every surface point of every crossing.
        """
        o = len(origins)
        hit = np.zeros(o, dtype=bool)
        depth = np.full(o, np.nan)
        pairs: list[np.ndarray] = []
        if o == 0 or len(surface) == 0:
            return hit, depth, np.zeros((0, 2), dtype=np.int64)
        t_samples = np.arange(0.5 * cells.cell, self.max_depth, 0.5 * cells.cell)
        first = np.full(o, -1, dtype=np.int64)
        candidate_at = np.zeros((o, len(t_samples)), dtype=bool)
        lines = max(1, CHUNK_SAMPLES // max(len(t_samples), 1))
        for start in range(0, o, lines):
            sl = slice(start, start + lines)
            at = cells.along(origins[sl], directions[sl], t_samples)
            # Most samples fall in empty space: the planes are read only where a cell is.
            line, sample = np.nonzero(at >= 0)
            line += start
            occupied = at[line - start, sample]
            normal = cells.normal[occupied]
            ahead = np.einsum("ij,ij->i", cells.mean[occupied] - origins[line], normal)
            facing = np.einsum("ij,ij->i", normal, directions[line]) > FACING_COS
            keep = facing & (ahead > self.margin)
            candidate_at[line[keep], sample[keep]] = True
        for _ in range(MAX_TRIES):
            # The next candidate of each undecided line, past the last one tried.
            past = np.arange(len(t_samples))[None, :] > first[:, None]
            remaining = candidate_at & past & ~hit[:, None]
            has = remaining.any(axis=1)
            if not has.any():
                break
            idx = np.flatnonzero(has)
            first[idx] = np.argmax(remaining[idx], axis=1)
            centre = _plane_crossing(cells, origins[idx], directions[idx], t_samples[first[idx]])
            ok, med, members = self._crossing(idx, centre, origins, directions, surface,
                                              surface_normals, surface_tree)
            hit[idx[ok]] = True
            depth[idx[ok]] = med[ok]
            pairs += [np.column_stack([np.full(len(m), c, dtype=np.int64), m])
                      for c, m, good in zip(idx, members, ok, strict=True) if good]
            # A rejected candidate's neighbours along the line are the same patch: skip past it.
            first[idx[~ok]] += int(np.ceil(self._half() / (0.5 * cells.cell)))
        return hit, depth, np.concatenate(pairs) if pairs else np.zeros((0, 2), dtype=np.int64)

    def _half(self) -> float:
        """Half-length of the window a candidate is judged on: a surface met at the most
        grazing angle still counted spans ``r * tan(75°)`` along the line either side."""
        return self.radius * float(np.sqrt(1.0 - FACING_COS**2) / FACING_COS) + self.margin

    def _crossing(self, idx: np.ndarray, centre_t: np.ndarray, origins: np.ndarray, directions: np.ndarray,
                  surface: np.ndarray, surface_normals: np.ndarray, surface_tree: cKDTree,
                  ) -> tuple[np.ndarray, np.ndarray, list[np.ndarray]]:
        """Judge candidate crossings on a window of each line centred on them.

        A crossing holds at least ``min_count`` surface points in the
        line's cylinder that face the sensor with the origin behind their
        tangent plane by more than the margin, more of them than lie level
        with the origin, centred on the line (:data:`BALANCE_FRACTION`).

        Returns
        -------
        ok : (c,) bool
        depth : (c,) float64
            Median distance of the origin behind those points' planes (NaN where not ok).
        members : list of (k_i,) int64
            The surface points of each candidate's crossing.
        """
        half = self._half()
        k_long = min(int(self.k_query * np.ceil(half / self.radius)), len(surface))
        ok = np.zeros(len(idx), dtype=bool)
        depth = np.full(len(idx), np.nan)
        members: list[np.ndarray] = []
        for start in range(0, len(idx), CHUNK):
            part = idx[start:start + CHUNK]
            nbr, t, inside = cylinder_members(part, centre_t[start:start + CHUNK], half, origins, directions,
                                              surface, surface_tree, self.radius, k_long)
            normal = np.take(surface_normals, nbr, axis=0)
            facing = np.einsum("mkj,mj->mk", normal, directions[part]) > FACING_COS
            offset = np.take(surface, nbr, axis=0) - origins[part][:, None, :]
            # How far the origin lies behind each surface point's tangent plane.
            behind = np.einsum("mkj,mkj->mk", offset, normal)
            front = inside & facing & (t > 0) & (behind > self.margin)
            # Surface level with the origin is evidence of sameness (a line
            # grazing its own surface has its noise all along it).
            level = inside & (np.abs(behind) <= self.margin)
            count = front.sum(axis=1)
            # Mean lateral offset of the front points from the line: near
            # zero when the line passes through them, not beside them.
            lateral = offset - t[:, :, None] * directions[part][:, None, :]
            mean_lateral = np.einsum("mk,mkj->mj", front.astype(np.float64), lateral) \
                / np.maximum(count, 1)[:, None]
            balanced = np.linalg.norm(mean_lateral, axis=1) <= BALANCE_FRACTION * self.radius
            good = (count >= self.min_count) & (count > level.sum(axis=1)) & balanced
            ok[start:start + len(part)] = good
            depth[start:start + len(part)] = np.where(good, masked_median(behind, front), np.nan)
            members += [nbr[i][front[i]] if good[i] else nbr[i][:0] for i in range(len(part))]
        return ok, depth, members
