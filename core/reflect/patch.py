"""Surface patches: the scanned (new) surface near one changed region, as a field.

A changed region is a set of scan points that left the model's surface.
Instead of triangulating those points (ball pivoting leaves holes and
seams), the patch is an implicit surface: the signed distance to the scan
surface estimated from oriented scan points, as the algebraic sphere fitted
to the ``k`` nearest points and their normals with Gaussian weights
(Guennebaud and Gross, "Algebraic point set surfaces", 2007), so scanner
noise averages out and the surface keeps its curvature across gaps in the
points; on flat parts it is Hoppe et al.'s blend of tangent planes ("Surface
reconstruction from unorganized points", 1992). The delta solid
(:mod:`core.reflect.delta`) blends this field with the model's own signed distance,
so only the region's footprint takes the scanned shape.

The footprint is measured on the *old* surface: every region point has a
foot point (its closest point on the model), and a query point belongs to
the region when its own foot point lies near the region's foot points. That
covers the whole carved-out (or glued-on) volume, however deep, without
spilling sideways onto the unchanged surface.

Convention here: signed distances are positive INSIDE the material.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

logger = logging.getLogger(__name__)

#: Scan points averaged for each value of the field; with Gaussian weights
#: this divides the scanner's noise by roughly sqrt(k / 2).
FIELD_NEIGHBOURS = 16
#: Fewer region points than this cannot describe a surface.
MIN_PATCH_POINTS = 12


@dataclass(frozen=True)
class SurfacePatch:
    """Oriented scan points around one changed region.

    Attributes
    ----------
    points : (m, 3) float64
        Scan points in the model's frame: the region's points and the
        unchanged points around them (the rim that keeps the patch
        continuous with the kept surface).
    normals : (m, 3) float64
        Unit normals facing out of the material.
    spacing : float
        Typical distance between neighbouring scan points (model units).
    """

    points: np.ndarray
    normals: np.ndarray
    spacing: float
    tree: cKDTree = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if self.points.ndim != 2 or self.points.shape[1] != 3:
            raise ValueError(f"points must be (m, 3), got {self.points.shape}")
        if self.normals.shape != self.points.shape:
            raise ValueError(f"normals must match points {self.points.shape}, got {self.normals.shape}")
        if len(self.points) < MIN_PATCH_POINTS:
            raise ValueError(f"a patch needs at least {MIN_PATCH_POINTS} points, got {len(self.points)}")
        if not self.spacing > 0:
            raise ValueError(f"spacing must be positive, got {self.spacing}")
        object.__setattr__(self, "tree", cKDTree(self.points))

    def _neighbours(self, query: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Weights ``(q, k)``, offsets from each query ``(q, k, 3)`` and normals of the nearest points."""
        query = np.asarray(query, dtype=np.float64).reshape(-1, 3)
        k = int(min(k, len(self.points)))
        dist, index = self.tree.query(query, k=k, workers=-1)
        dist = dist.reshape(len(query), k)
        index = index.reshape(len(query), k)
        # The bandwidth grows with the distance to the nearest point, so far
        # queries (the middle of a deep carve) still average several points.
        bandwidth = 2.0 * self.spacing + dist[:, :1]
        weight = np.exp(-((dist**2 - dist[:, :1] ** 2) / bandwidth**2))
        return weight, self.points[index] - query[:, None, :], self.normals[index]

    def plane_distance(self, query: np.ndarray, *, k: int = FIELD_NEIGHBOURS) -> np.ndarray:
        """Signed distance from ``query`` to the blended tangent planes, positive inside.

        Parameters
        ----------
        query : (q, 3) float
        k : int
            Scan points averaged per query point.

        Returns
        -------
        distance : (q,) float64
            The Gaussian-weighted mean of the distances to the tangent
            planes of the ``k`` nearest scan points.
        """
        weight, offset, normals = self._neighbours(query, k)
        return _plane_blend(weight, offset, normals)

    def signed_distance(self, query: np.ndarray, *, k: int = FIELD_NEIGHBOURS) -> np.ndarray:
        """Signed distance from ``query`` to the scanned surface, positive inside.

        The surface near each query is the algebraic sphere fitted to its
        ``k`` nearest points and their normals by weighted least squares
        (algebraic point set surfaces, Guennebaud and Gross, 2007). Where the points are silent (a gap no
        view saw) it carries the surface on with its curvature: a tangent
        plane leaves a concave carve's wall, or a convex bump's side, in a
        straight line, which reaches into material (or out of it) as far
        as the gap is wide. On a flat patch the sphere is a plane.

        Parameters
        ----------
        query : (q, 3) float
        k : int

        Returns
        -------
        distance : (q,) float64
            :meth:`plane_distance`'s value where the fit is degenerate.
        """
        weight, p, n = self._neighbours(query, k)
        out = _plane_blend(weight, p, n)
        weight = weight / weight.sum(axis=1, keepdims=True)
        # Coordinates are relative to each query: the query is the origin.
        sp = np.einsum("qk,qkj->qj", weight, p)
        sn = np.einsum("qk,qkj->qj", weight, n)
        spn = np.einsum("qk,qkj,qkj->q", weight, p, n)
        spp = np.einsum("qk,qkj,qkj->q", weight, p, p)
        spread = spp - np.einsum("qj,qj->q", sp, sp)
        ok = spread > 1e-12 * (self.spacing**2)
        u4 = np.zeros(len(out))
        u4[ok] = 0.5 * (spn[ok] - np.einsum("qj,qj->q", sp[ok], sn[ok])) / spread[ok]
        linear = sn - 2.0 * u4[:, None] * sp
        u0 = -np.einsum("qj,qj->q", linear, sp) - u4 * spp
        # s(x) = u0 + linear . x + u4 |x|^2 grows outward (normals face out).
        gradient = np.linalg.norm(linear, axis=1)
        # A radius beyond a thousand spacings is a plane to grid precision.
        flat = ok & (np.abs(u4) * 1e3 * self.spacing <= gradient) & (gradient > 0)
        out[flat] = -u0[flat] / gradient[flat]
        round_ = ok & ~flat & (np.abs(u4) > 0)
        centre = -linear[round_] / (2.0 * u4[round_, None])
        radius2 = np.einsum("qj,qj->q", centre, centre) - u0[round_] / u4[round_]
        good = radius2 > 0
        value = np.sign(u4[round_]) * (np.sqrt(np.where(good, radius2, 0.0)) - np.linalg.norm(centre, axis=1))
        target = np.flatnonzero(round_)[good]
        out[target] = value[good]
        return out


def _plane_blend(weight: np.ndarray, offset: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """Weighted mean distance to the neighbours' tangent planes, ``(q,)``."""
    plane = np.einsum("qkj,qkj->qk", offset, normals)
    return (weight * plane).sum(axis=1) / weight.sum(axis=1)


def refit_normals(points: np.ndarray, normals: np.ndarray, *, k: int = FIELD_NEIGHBOURS) -> np.ndarray:
    """Plane-fit normals over the ``k`` nearest points, each signed like its given normal.

    A scanner's own normals come from a small window of its range image:
    noisy on steep walls and at edges, where a carve's shape is decided.
    The tangent planes of the patch field average over ``k`` points anyway,
    so the normals should too; the given normals only choose the side.

    Parameters
    ----------
    points : (m, 3) float
    normals : (m, 3) float
        Outward, roughly right (within 90 degrees).
    k : int

    Returns
    -------
    normals : (m, 3) float64, unit length
    """
    points = np.asarray(points, dtype=np.float64)
    given = np.asarray(normals, dtype=np.float64)
    if len(points) < 3:
        return given.copy()
    k = int(min(k, len(points)))
    _, index = cKDTree(points).query(points, k=k, workers=-1)
    local = points[index] - points[index].mean(axis=1, keepdims=True)
    # Smallest-eigenvalue eigenvector of each 3x3 scatter matrix.
    _, vectors = np.linalg.eigh(np.einsum("mki,mkj->mij", local, local))
    fitted = vectors[:, :, 0]
    fitted[np.einsum("ij,ij->i", fitted, given) < 0] *= -1.0
    return fitted


def footprint_weight(query_feet: np.ndarray, region_feet: np.ndarray, *,
                     full_radius: float, band: float) -> np.ndarray:
    """How much each query point belongs to a region, from 1 inside to 0 outside.

    Parameters
    ----------
    query_feet : (q, 3) float
        Closest points on the model of the query points.
    region_feet : (r, 3) float
        Closest points on the model of the region's scan points.
    full_radius : float
        Within this distance of a region foot point the weight is 1.
    band : float
        Over this further distance the weight falls smoothly to 0.

    Returns
    -------
    weight : (q,) float64 in [0, 1]
    """
    if not band > 0:
        raise ValueError(f"band must be positive, got {band}")
    gap, _ = cKDTree(np.asarray(region_feet, dtype=np.float64)).query(
        np.asarray(query_feet, dtype=np.float64), k=1, distance_upper_bound=full_radius + band, workers=-1)
    t = np.clip((np.asarray(gap) - full_radius) / band, 0.0, 1.0)  # inf beyond the bound -> 1
    # Smoothstep, so the blended surface has no crease where the weight ends.
    return 1.0 - t * t * (3.0 - 2.0 * t)


def orient_like_model(points: np.ndarray, normals: np.ndarray, model_normals: np.ndarray,
                      unchanged: np.ndarray) -> np.ndarray:
    """Flip a patch's normals as a whole so its unchanged points face like the model.

    Parameters
    ----------
    points : (m, 3) float
    normals : (m, 3) float
        Consistently oriented among themselves, but perhaps all inward.
    model_normals : (m, 3) float
        Outward normal of the model at each point's foot point.
    unchanged : (m,) bool
        Points that lie on the old surface (their normals are comparable).

    Returns
    -------
    normals : (m, 3) float64
    """
    normals = np.asarray(normals, dtype=np.float64)
    if not np.any(unchanged):
        return normals
    agree = np.einsum("ij,ij->i", normals[unchanged], model_normals[unchanged])
    if np.count_nonzero(agree > 0) < np.count_nonzero(agree < 0):
        logger.debug("patch of %d points had inward normals; flipped", len(points))
        return -normals
    return normals


def grow_region(points: np.ndarray, depth: np.ndarray, labels: np.ndarray, region_id: int,
                kind: str, *, threshold: float, radius: float) -> np.ndarray:
    """A region's points plus the unlabelled changed points connected to it.

    Change detection labels a point only when a whole neighbourhood agrees,
    so a region's edges, and thinly scanned walls of a slot or a hole, are
    often left out. The footprint should cover every scanned point that has
    left the old surface the same way, as long as it joins the region.

    Parameters
    ----------
    points : (n, 3) float
        Scan points in the model's frame.
    depth : (n,) float
        Signed distance to the old model, positive inside (NaN: unusable).
    labels : (n,) int
        Region ids, -1 for none.
    region_id : int
    kind : str
        ``"removed"`` (grow into points inside the old model) or ``"added"``.
    threshold : float
        Least depth (model units) of a point that may join.
    radius : float
        Points closer than this are neighbours.

    Returns
    -------
    mask : (n,) bool
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    seed = labels == region_id
    signed = depth if kind == "removed" else -depth
    candidate = (labels < 0) & np.isfinite(signed) & (signed > threshold)
    index = np.flatnonzero(seed | candidate)
    if not candidate.any() or len(index) < 2:
        return seed
    pairs = cKDTree(points[index]).query_pairs(radius, output_type="ndarray")
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])),
                       shape=(len(index), len(index)))
    _, component = connected_components(graph, directed=False)
    joined = np.isin(component, np.unique(component[seed[index]]))
    mask = seed.copy()
    mask[index[joined]] = True
    return mask
