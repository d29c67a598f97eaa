"""Grouping changed points into regions and measuring them.

A region is a connected set of changed points of one sign: ``removed``
(the scan lies inside the old surface) or ``added`` (outside). Its area is
the footprint on the old surface, its volume the displacement integrated
over that footprint.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree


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
                  cell: float = 0.0) -> tuple[np.ndarray, tuple[Region, ...]]:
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

    Returns
    -------
    region : (n,) int64
        Region id per point, -1 for unchanged, no data and dropped.
    regions : tuple of Region
        Largest volume first.
    """
    n = len(points)
    labels = np.full(n, -1, dtype=np.int64)
    candidates: list[tuple[float, str, np.ndarray, float]] = []
    for kind, mask in (("removed", changed & (distance < 0)), ("added", changed & (distance > 0))):
        idx = np.flatnonzero(mask)
        if len(idx) == 0:
            continue
        pairs = cKDTree(points[idx]).query_pairs(link_radius, output_type="ndarray")
        graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(len(idx), len(idx)))
        count, comp = connected_components(graph, directed=False)
        area = np.bincount(comp, weights=np.maximum(footprint[idx], 0.0), minlength=count)
        sizes = np.bincount(comp, minlength=count)
        for c in np.flatnonzero((area >= min_area) & (sizes >= min_points)):
            members = idx[comp == c]
            measured = None
            if reference_normals is not None and cell > 0:
                measured = grid_measure(points[members], reference_normals[members],
                                        depth[members], cell)
            if measured is None:
                measured = (float(np.maximum(footprint[members], 0.0).sum()),
                            abs(float(np.sum(footprint[members] * np.abs(depth[members])))))
            elif measured[0] < min_area:
                # The height grid sees the footprint's true extent: per-point
                # discs overstate it for a strip of overlapping views along an
                # edge, where stray far matches cluster.
                continue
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


def grid_measure(points: np.ndarray, normals: np.ndarray, depth: np.ndarray,
                 cell: float) -> tuple[float, float] | None:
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

    Returns
    -------
    (area, volume), or None when the old surface is too curved under the
    region for one plane (the caller then sums per-point footprints).
    """
    ok = np.isfinite(normals).all(axis=1)
    if ok.sum() < 3:
        return None
    mean = normals[ok].mean(axis=0)
    if np.linalg.norm(mean) < FLAT_RESULTANT:
        return None
    axis = mean / np.linalg.norm(mean)
    feet = points[ok] - depth[ok, None] * normals[ok]
    u = np.cross(axis, [1.0, 0.0, 0.0] if abs(axis[0]) < 0.9 else [0.0, 1.0, 0.0])
    u /= np.linalg.norm(u)
    v = np.cross(axis, u)
    ij = np.floor(np.column_stack([feet @ u, feet @ v]) / cell).astype(np.int64)
    ij -= ij.min(axis=0)
    shape = tuple(ij.max(axis=0) + 1)
    height = np.zeros(shape)
    np.maximum.at(height, (ij[:, 0], ij[:, 1]), np.abs(depth[ok]))
    occupied = np.zeros(shape, dtype=bool)
    occupied[ij[:, 0], ij[:, 1]] = True
    # Close one-cell gaps left by the sampling, then weight the outline by half.
    from scipy import ndimage

    filled = ndimage.binary_closing(np.pad(occupied, 1), iterations=1)[1:-1, 1:-1] | occupied
    if (filled & ~occupied).any():
        grown = ndimage.grey_dilation(height, size=3)
        height = np.where(occupied, height, np.where(filled, grown, 0.0))
    interior = ndimage.binary_erosion(np.pad(filled, 1))[1:-1, 1:-1]
    weight = np.where(interior, 1.0, 0.5) * filled
    return float(weight.sum() * cell**2), float((weight * height).sum() * cell**2)
