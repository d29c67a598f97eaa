"""Grouping changed points into regions and measuring them.

A region is a connected set of changed points of one sign: ``removed``
(the scan lies inside the old surface) or ``added`` (outside). Its area is
the footprint on the old surface, its volume the displacement integrated
over that footprint: by the height grid of :mod:`core.changes.grid` where
the old surface under it is flat enough, else by summing each point's
footprint. Components parted by surface no view saw are joined by
:mod:`core.changes.bridge`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from core.changes.bridge import bridge_components
from core.changes.grid import ColumnDepth, GridMeasure, grid_measure

__all__ = ["ColumnDepth", "Region", "area_per_point", "group_regions"]

#: A region over a curved old surface is cut into at most this many patches
#: of like normals, each measured on its own height grid.
MAX_PATCHES = 6
#: Fewer points than this make no patch worth a grid.
MIN_PATCH_POINTS = 12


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
                  seeds: np.ndarray | None = None, strong: np.ndarray | None = None,
                  min_strong_area: float | None = None,
                  facing_back: np.ndarray | None = None,
                  proven_area: np.ndarray | None = None,
                  links: np.ndarray | None = None) -> tuple[np.ndarray, tuple[Region, ...]]:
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
    strong : (n,) bool, optional
        Points displaced far beyond their level of detection. With
        ``min_strong_area``, a component smaller than ``min_area`` is still a
        region when its strong points' footprint reaches ``min_strong_area``:
        the area minimum is there against noise, whose clusters barely clear
        the threshold, and would otherwise hide a small deep carve that a
        sparse scan sees with a few dozen points.
    min_strong_area : float, optional
        See ``strong``.
    facing_back : (n,) bool, optional
        Points whose new surface clearly faces back towards the old one (the
        underside of an overhang); the height grid counts the air under them
        as no material (see :func:`grid_measure`).
    proven_area : (n,) float, optional
        The new surface's own area at points whose change the lines of
        sight prove (:mod:`core.changes.evidence`), zero elsewhere. Such a
        point is no noise, and where its area exceeds its footprint (a
        glued handle's rod stands across the old surface, projecting onto
        it as a thin strip) that area counts towards the minimums. A
        component whose strong points' proven area alone reaches
        ``min_strong_area`` needs no ``min_points``: a drilled hole's wall
        5-7 mm down is seen as fragments of 6-8 points that the lines of
        sight each prove, beyond a bridge from the hole's mouth.
    links : (k, 2) int, optional
        Point index pairs that are connected whatever their distance (a
        sparse stray and the change it joined, :mod:`core.changes.strays`).

    Returns
    -------
    region : (n,) int64
        Region id per point, -1 for unchanged, no data and dropped.
    regions : tuple of Region
        Largest volume first.
    """
    quiet = ~np.isnan(distance) & ~changed
    quiet_idx = np.flatnonzero(quiet)
    grouping = _Grouping(
        points=points, distance=distance, footprint=footprint, depth=depth,
        weight=np.ones(len(points)) if seeds is None else np.asarray(seeds, dtype=np.float64),
        strong=(np.zeros(len(points), dtype=bool) if strong is None or min_strong_area is None
                else np.asarray(strong, dtype=bool)),
        min_strong_area=min_area if min_strong_area is None else float(min_strong_area),
        facing_back=(np.zeros(len(points), dtype=bool) if facing_back is None
                     else np.asarray(facing_back, dtype=bool)),
        proven=(np.zeros(len(points)) if proven_area is None
                else np.asarray(proven_area, dtype=np.float64)),
        quiet=quiet, quiet_idx=quiet_idx,
        quiet_tree=cKDTree(points[quiet_idx]) if len(quiet_idx) else None,
        link_radius=link_radius, min_area=min_area, min_points=min_points,
        reference_normals=reference_normals, cell=cell, bridge_radius=bridge_radius, column=column,
        links=np.zeros((0, 2), dtype=np.int64) if links is None else np.asarray(links, dtype=np.int64))
    candidates: list[_Candidate] = []
    for kind, mask in (("removed", changed & (distance < 0)), ("added", changed & (distance > 0))):
        idx = np.flatnonzero(mask)
        if len(idx):
            candidates += grouping.candidates(kind, idx)
    return grouping.labelled(sorted(candidates, key=lambda c: -c.volume))


@dataclass(frozen=True)
class _Candidate:
    """A component big enough to be a region, measured."""

    volume: float
    kind: str
    members: np.ndarray  # indices into the points
    area: float


@dataclass(frozen=True)
class _Grouping:
    """One call's inputs (see :func:`group_regions`) and the unchanged measured points."""

    points: np.ndarray
    distance: np.ndarray
    footprint: np.ndarray
    depth: np.ndarray
    weight: np.ndarray  # 1 where a point may start a region, 0 where it only extends one
    strong: np.ndarray  # (n,) bool: far beyond the level of detection
    min_strong_area: float
    facing_back: np.ndarray  # (n,) bool: an overhang's underside
    proven: np.ndarray  # (n,) float: own surface area where lines of sight prove the change, else 0
    quiet: np.ndarray  # (n,) bool: unchanged, with data
    quiet_idx: np.ndarray
    quiet_tree: cKDTree | None
    link_radius: float
    min_area: float
    min_points: int
    reference_normals: np.ndarray | None
    cell: float
    bridge_radius: float
    column: ColumnDepth | None
    links: np.ndarray  # (k, 2) point pairs connected whatever their distance

    def candidates(self, kind: str, idx: np.ndarray) -> list[_Candidate]:
        """The measured components of the changed points ``idx`` (all of ``kind``) that pass the minimums."""
        count, comp = self._components(idx)
        own = self._own(idx)
        area = np.bincount(comp, weights=own, minlength=count)
        strong = np.bincount(comp, weights=own * self.strong[idx], minlength=count)
        sizes = np.bincount(comp, weights=self.weight[idx], minlength=count)
        # A component whose deep points alone make a region is held to the
        # smaller minimum; any other to the area minimum.
        minimum = np.where(strong >= self.min_strong_area, self.min_strong_area, self.min_area)
        proven = np.bincount(comp, weights=self.proven[idx] * self.strong[idx], minlength=count)
        enough = (sizes >= self.min_points) | (proven >= self.min_strong_area)
        passing = ((area >= self.min_area) | (strong >= self.min_strong_area)) & enough
        found = (self._measured(kind, idx[comp == c], float(minimum[c])) for c in np.flatnonzero(passing))
        return [c for c in found if c is not None]

    def _components(self, idx: np.ndarray) -> tuple[int, np.ndarray]:
        """Components of points closer than the link radius, bridged across unseen gaps."""
        pairs = cKDTree(self.points[idx]).query_pairs(self.link_radius, output_type="ndarray")
        if len(self.links):
            position = np.full(len(self.points), -1, dtype=np.int64)
            position[idx] = np.arange(len(idx))
            linked = position[self.links]
            pairs = np.vstack([pairs.reshape(-1, 2), linked[(linked >= 0).all(axis=1)]])
        graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(len(idx), len(idx)))
        count, comp = connected_components(graph, directed=False)
        if self.bridge_radius > self.link_radius and count > 1:
            # Every join takes in a component that is a change on its own:
            # joining fragments below the minimum to each other would let
            # noise pass it, so no join can make a region of its own.
            count, comp = bridge_components(self.points, idx, comp, self.bridge_radius,
                                            self.link_radius, self.quiet_tree, self._big(idx, count, comp))
            # A chain of fragments down a wall joins one link at a time.
            while True:
                joined, comp = self._proven_fragments_joined(idx, count, comp)
                if joined == count:
                    break
                count = joined
        return int(count), comp

    def _proven_fragments_joined(self, idx: np.ndarray, count: int, comp: np.ndarray) -> tuple[int, np.ndarray]:
        """Components whose points the lines of sight all prove, far past the LoD, joined to the change beside them.

        The bridge's quiet-surface test keeps two changes apart across stable
        surface; a drilled hole's wall seen in fragments beyond the rim of
        its mouth fails it, though every one of its points is proven removed
        5-7 mm down: each such fragment joins the nearest component that is
        a change on its own, within the bridge radius.
        """
        if count < 2 or not self.proven[idx].any():
            return count, comp
        big = self._big(idx, count, comp)
        sure = (self.proven[idx] > 0) & self.strong[idx]
        all_sure = np.bincount(comp, weights=sure, minlength=count) == np.bincount(comp, minlength=count)
        fragments = np.flatnonzero(all_sure & ~big)
        if not big.any() or len(fragments) == 0:
            return count, comp
        anchors = np.flatnonzero(big[comp])
        members = np.flatnonzero(np.isin(comp, fragments))
        gap, nearest = cKDTree(self.points[idx[anchors]]).query(self.points[idx[members]], k=1,
                                                                 distance_upper_bound=self.bridge_radius)
        target = np.arange(count)
        close = np.isfinite(gap)
        # Each fragment goes whole to the component of its closest anchor.
        order = np.argsort(np.where(close, gap, np.inf))
        for i in order[close[order]]:
            fragment = comp[members[i]]
            if target[fragment] == fragment:
                target[fragment] = comp[anchors[nearest[i]]]
        _, comp = np.unique(target[comp], return_inverse=True)
        return int(comp.max()) + 1, comp.astype(np.int64)

    def _big(self, idx: np.ndarray, count: int, comp: np.ndarray) -> np.ndarray:
        """(count,) bool: components of the points ``idx`` that are a change on their own (area and points)."""
        own = np.bincount(comp, weights=self._own(idx), minlength=count)
        return (own >= self.min_area) & (np.bincount(comp, weights=self.weight[idx], minlength=count)
                                         >= self.min_points)

    def _own(self, idx: np.ndarray) -> np.ndarray:
        """(m,) area each of the points ``idx`` adds to its component's minimums."""
        return np.maximum(np.maximum(self.footprint[idx], 0.0) * self.weight[idx], self.proven[idx])

    def _measured(self, kind: str, members: np.ndarray, min_area: float) -> _Candidate | None:
        """Area and volume by the height grid where it applies, else by per-point footprints.

        Over an old surface too curved for one grid (a file stroke round a
        figure's neck) the region is cut into patches of like normals, each
        measured on its own grid, before falling back to footprints.
        """
        fp, depth = self.footprint[members], self.depth[members]
        if self.reference_normals is not None and self.cell > 0:
            grids = self._patch_grids(kind, members)
            if grids is not None:
                # The height grid sees the footprint's true extent: per-point
                # discs overstate it for a strip of overlapping views along an
                # edge, where stray far matches cluster. Only what was seen
                # counts here: filling the unseen in would let scattered
                # noise clusters grow past the minimum.
                if sum(g.seen_area for g in grids) < min_area and self.proven[members].sum() < min_area:
                    return None
                return _Candidate(sum(g.volume for g in grids), kind, members,
                                  sum(g.area for g in grids))
        return _Candidate(abs(float(np.sum(fp * np.abs(depth)))), kind, members,
                          float(np.maximum(fp, 0.0).sum()))

    def _patch_grids(self, kind: str, members: np.ndarray) -> list[GridMeasure] | None:
        """One grid for the region, else the fewest patches (up to :data:`MAX_PATCHES`) that each take one."""
        assert self.reference_normals is not None
        whole = self._grid(kind, members)
        if whole is not None:
            return [whole]
        normals = self.reference_normals[members]
        finite = np.isfinite(normals).all(axis=1)
        for count in range(2, MAX_PATCHES + 1):
            if finite.sum() < count * MIN_PATCH_POINTS:
                return None
            label = _normal_clusters(normals[finite], count)
            parts = [members[finite][label == j] for j in range(count)]
            grids = [self._grid(kind, part) for part in parts]
            if all(g is not None for g in grids):
                return [g for g in grids if g is not None]
        return None

    def _grid(self, kind: str, members: np.ndarray) -> GridMeasure | None:
        """The height grid of these points (None: too curved under them for one plane)."""
        assert self.reference_normals is not None
        if len(members) < MIN_PATCH_POINTS:
            return None
        rim = _rim(self.points, members, self.quiet_idx, self.quiet_tree, self.link_radius)
        return grid_measure(self.points[members], self.reference_normals[members], self.depth[members],
                            self.cell, column=self.column, sign=1.0 if kind == "removed" else -1.0,
                            gap=self.bridge_radius,
                            quiet=_quiet_near(self.points, self.quiet, members, self.link_radius),
                            rim_normals=self.reference_normals[rim],
                            facing_back=self.facing_back[members])

    def labelled(self, candidates: list[_Candidate]) -> tuple[np.ndarray, tuple[Region, ...]]:
        """Region ids per point and the regions, in the order given."""
        labels = np.full(len(self.points), -1, dtype=np.int64)
        regions = []
        for rid, c in enumerate(candidates):
            labels[c.members] = rid
            pts = self.points[c.members]
            centroid = pts.mean(axis=0)
            regions.append(Region(
                id=rid, kind=c.kind, points=len(c.members), area=c.area, volume=c.volume,
                max_depth=float(np.abs(self.depth[c.members]).max()),
                centroid=(float(centroid[0]), float(centroid[1]), float(centroid[2])),
                bbox={"min": pts.min(axis=0).tolist(), "max": pts.max(axis=0).tolist()},
                mean_distance=float(self.distance[c.members].mean())))
        return labels, tuple(regions)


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


def _normal_clusters(normals: np.ndarray, count: int, iterations: int = 12) -> np.ndarray:
    """Spherical k-means of unit normals into ``count`` clusters (labels (m,) int64).

    Seeded deterministically: the normal nearest the mean, then each next
    seed the normal farthest from those chosen.
    """
    unit = normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    seeds = [int(np.argmax(unit @ unit.mean(axis=0)))]
    for _ in range(count - 1):
        closeness = np.max(unit @ unit[seeds].T, axis=1)
        seeds.append(int(np.argmin(closeness)))
    centres = unit[seeds]
    label = np.zeros(len(unit), dtype=np.int64)
    for _ in range(iterations):
        label = np.argmax(unit @ centres.T, axis=1)
        sums = np.zeros_like(centres)
        np.add.at(sums, label, unit)
        lengths = np.linalg.norm(sums, axis=1, keepdims=True)
        centres = np.where(lengths > 0, sums / np.maximum(lengths, 1e-12), centres)
    return label
