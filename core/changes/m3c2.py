"""Normal-directed comparison of a scan with a reference scan (after M3C2).

For every scan point ``p`` with outward normal ``n`` the reference surface
is looked for along the line ``p + t n`` with a *true cylinder* query: a
reference point ``q`` belongs to the cylinder when its distance to the line
is at most ``radius`` and its axial coordinate ``t = (q - p) . n`` lies in
the segment searched. A k-nearest-neighbour patch is not enough: on the
tilted wall of a carve the foot of the normal line lies far from the
nearest points (FINDINGS, "Change detection").

The search starts at ``t = 0`` and walks outward in both directions, one
segment at a time, and each direction stops at the first surface it meets:

* points of the scan itself (the line would pass through the scan's own
  surface, e.g. across a hole or a slot): blocked, no data that way, even
  where compatible reference points lie there too (they are that other
  surface's old state, e.g. the far face of a wall across a slot);
* reference points facing the same way as ``p`` (normal compatibility):
  found, the distance is the median axial offset there;
* reference points facing away (the opposite wall of a hole, the back of a
  thin plate): blocked.

Where neither direction finds a compatible surface within ``max_depth``
the reference has no data for that point: coverage, not change. A
reference seen at a grazing angle can hold fewer points per cylinder than a
surface needs (``min_count``); where a line met only such a thin trace and
nothing better, the trace is measured after all (its fewer points raise the
level of detection through ``n_reference``).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from core.changes.cylinders import Reach, measure_cylinders, scan_crossings, scan_sides

# Re-exported: mesh distances and the noise figures take their median from here.
from core.changes.cylinders import masked_median as masked_median

logger = logging.getLogger(__name__)

#: Reference normals within this angle of the scan normal are compatible.
#: Wide enough for the tilted walls of a carve, narrow enough to reject a
#: face at right angles (a side face at an edge) and the opposite wall.
COMPATIBLE_ANGLE_DEG = 75.0
#: At most this many segments are walked in each direction.
MAX_STEPS = 16
#: Axial offsets within this many noise sigmas are the surface's own scatter.
NOISE_BAND_SIGMAS = 3.0
#: Neighbour queries grow with the noise band by at most this factor.
MAX_BAND_QUERY_FACTOR = 4.0
#: Where a line met fewer reference points than a surface needs and no
#: surface at all, this many are measured after all (a grazing view samples
#: a surface sparsely; the points are flagged ``thin``).
THIN_MIN_COUNT = 1


@dataclass(frozen=True)
class CylinderComparison:
    """Per scan point results of :func:`compare_clouds`.

    Attributes
    ----------
    distance : (n,) float64
        Signed distance along the scan normal from the reference surface to
        the scan surface (positive: the scan lies outside, material added);
        NaN where the reference has no data.
    n_reference, n_scan : (n,) int64
        Points the median used on each side (0 where no data).
    spread_reference, spread_scan : (n,) float64
        Robust standard deviation (1.4826 MAD) of the axial offsets in each
        cylinder: M3C2's local roughness. Large where a cylinder straddles a
        sharp edge, so the level of detection rises there.
    thin : (n,) bool
        Measured on a thin reference trace (fewer points than a surface
        needs): grazing views, whose errors exceed the cloud's noise, so
        such points may extend a changed region but not start one.
    reference_normals : (n, 3) float64
        Mean unit normal of the reference points at the hit (NaN where no
        data): the old surface's orientation, onto which distances and areas
        are projected.
    """

    distance: np.ndarray
    n_reference: np.ndarray
    n_scan: np.ndarray
    reference_normals: np.ndarray
    spread_reference: np.ndarray
    spread_scan: np.ndarray
    thin: np.ndarray


def compare_clouds(scan_points: np.ndarray, scan_normals: np.ndarray,
                   reference_points: np.ndarray, reference_normals: np.ndarray, *,
                   radius: float, max_depth: float, min_count: int = 3,
                   expected_count: int = 12, sigma_scan: float = 0.0,
                   sigma_reference: float = 0.0,
                   scan_tree: cKDTree | None = None,
                   reference_tree: cKDTree | None = None,
                   scan_surface: SurfaceOffsets | None = None,
                   only: np.ndarray | None = None) -> CylinderComparison:
    """Signed scan-to-reference distances by cylinders along the scan normals.

    Parameters
    ----------
    scan_points, scan_normals : (n, 3) float
        Scan in the reference frame, unit normals facing outward.
    reference_points, reference_normals : (m, 3) float
        Reference cloud, unit normals facing outward.
    radius : float
        Cylinder radius (data units), the averaging scale.
    max_depth : float
        How far along each normal a surface is looked for.
    min_count : int
        Reference points needed in a segment to call it a surface.
    expected_count : int
        About how many points a disc of ``radius`` holds; sizes the queries.
    sigma_scan, sigma_reference : float
        Each cloud's noise normal to the surface. Within
        :data:`NOISE_BAND_SIGMAS` of it, points are the surface's own
        scatter: the first window reaches that far, and the scan's own
        points there do not block the walk.
    scan_tree, reference_tree : cKDTree, optional
        Each cloud's tree, when the caller has it.
    scan_surface : SurfaceOffsets, optional
        The scan's own :func:`surface_offsets` (with at least
        :func:`query_size` neighbours), when several poses of one scan are
        compared: a rigid motion keeps them, so they are found once.
    only : (k,) int, optional
        Measure only these scan points; the others are left without data
        (their own surface and lines still block the walk of the rest).

    Returns
    -------
    CylinderComparison
    """
    scan_points = np.asarray(scan_points, dtype=np.float64)
    scan_normals = np.asarray(scan_normals, dtype=np.float64)
    reference_points = np.asarray(reference_points, dtype=np.float64)
    reference_normals = np.asarray(reference_normals, dtype=np.float64)
    n = len(scan_points)
    scan_tree = scan_tree if scan_tree is not None else cKDTree(scan_points)
    reference_tree = reference_tree if reference_tree is not None else cKDTree(reference_points)
    cos_min = float(np.cos(np.radians(COMPATIBLE_ANGLE_DEG)))
    # The segment length grows for deep searches so the walk stays short.
    step = max(radius, max_depth / MAX_STEPS)
    # A difference of two noisy points scatters by sqrt(2) sigma for one
    # cloud, sqrt(s1^2 + s2^2) across the two.
    band = NOISE_BAND_SIGMAS * float(np.hypot(sigma_scan, sigma_reference))
    own_band = NOISE_BAND_SIGMAS * float(np.sqrt(2.0)) * float(sigma_scan)
    first_half = max(step, band)
    k_query = query_size(radius, expected_count, sigma_scan, sigma_reference)

    # The scan's own surface: the median of its neighbours' axial offsets in
    # a window that spans the noise band, then again in a window centred on
    # that median, so that an outlying point does not drag its own window.
    if scan_surface is None:
        scan_surface = surface_offsets(scan_points, scan_normals, radius=radius, sigma=sigma_scan,
                                       k_query=k_query, tree=scan_tree)
    scan_offset, n_scan, spread_scan = scan_surface

    search = _ReferenceSearch(scan_points, scan_normals, reference_points, reference_normals,
                              reference_tree, scan_tree, scan_offset, radius=radius, step=step,
                              first_half=first_half, band=band, own_band=own_band,
                              max_depth=max_depth, min_count=min_count,
                              block_count=max(min_count, expected_count // 4), k_query=k_query,
                              cos_min=cos_min)
    (distance, n_reference, ref_normal, spread_ref), thin_t = search.run(
        np.arange(n) if only is None else np.asarray(only, dtype=np.int64))
    # A line that met only a thin trace of the reference is measured on it;
    # a line that met none stays a gap.
    trace = search.measure_thin(np.flatnonzero(np.isnan(distance)), thin_t, THIN_MIN_COUNT)
    thin = ~np.isnan(trace[0])
    distance[thin], n_reference[thin] = trace[0][thin], trace[1][thin]
    ref_normal[thin], spread_ref[thin] = trace[2][thin], trace[3][thin]
    n_scan = np.where(np.isnan(distance), 0, n_scan)
    logger.debug("cylinder comparison: %d of %d points have reference data (radius %.4g, depth %.4g)",
                 int(np.count_nonzero(~np.isnan(distance))), n, radius, max_depth)
    return CylinderComparison(distance=distance, n_reference=n_reference, n_scan=n_scan,
                              reference_normals=ref_normal, spread_reference=spread_ref,
                              spread_scan=spread_scan, thin=thin)


def query_size(radius: float, expected_count: int, sigma_scan: float, sigma_reference: float) -> int:
    """Neighbours a cylinder query of :func:`compare_clouds` fetches.

    Noisy points of the axis' neighbourhood lie up to the noise band away
    from a window's centre, with surface points laterally as near: more
    neighbours are needed to catch them (bounded, the cost grows with it).
    """
    band = NOISE_BAND_SIGMAS * float(np.hypot(sigma_scan, sigma_reference))
    return int(max(int(2.5 * expected_count), 16) * np.clip(band / radius, 1.0, MAX_BAND_QUERY_FACTOR))


#: A cloud's own surface along each normal: offset, count, spread (:func:`surface_offsets`).
SurfaceOffsets = tuple[np.ndarray, np.ndarray, np.ndarray]


def surface_offsets(points: np.ndarray, normals: np.ndarray, *, radius: float, sigma: float,
                    k_query: int, tree: cKDTree | None = None,
                    ) -> SurfaceOffsets:
    """Where each point's own surface lies along its normal: a cloud's points with the noise averaged out.

    The median of the axial offsets of the point's same-facing neighbours
    in its cylinder, in a window that spans the noise band, then again in a
    window centred on that median, so that an outlying point does not drag
    its own window. ``points + offset * normals`` are the denoised points.

    Parameters
    ----------
    points, normals : (n, 3) float
        Unit normals, oriented.
    radius : float
        Cylinder radius.
    sigma : float
        The cloud's noise normal to the surface.
    k_query : int
        Neighbours fetched per cylinder.

    Returns
    -------
    offset : (n,) float64
    count : (n,) int64
        Neighbours the median used (at least 1: the point itself).
    spread : (n,) float64
        Their robust axial spread (1.4826 MAD).
    """
    points = np.asarray(points, dtype=np.float64)
    normals = np.asarray(normals, dtype=np.float64)
    tree = tree if tree is not None else cKDTree(points)
    cos_min = float(np.cos(np.radians(COMPATIBLE_ANGLE_DEG)))
    own_band = NOISE_BAND_SIGMAS * float(np.sqrt(2.0)) * float(sigma)
    own_half = max(radius, own_band)
    n = len(points)
    offset = np.zeros(n)
    count, spread = np.ones(n, dtype=np.int64), np.zeros(n)
    for _ in range(2 if own_band > radius else 1):
        offset, count, spread = scan_sides(np.arange(n), offset, own_half, points, normals, tree, radius,
                                           cos_min, min(k_query, n))
    return offset, count, spread


#: Per scan point: distance, reference count, reference normal (n, 3), spread.
_Found = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]


def _no_data(n: int) -> _Found:
    """``_Found`` arrays for ``n`` points, all without data."""
    return (np.full(n, np.nan), np.zeros(n, dtype=np.int64), np.full((n, 3), np.nan), np.full(n, np.nan))


class _ReferenceSearch:
    """The reference surface along each scan point's normal line (see the module docstring).

    Holds what every search shares; :meth:`run` searches for some of the
    points, :meth:`measure_thin` measures where :meth:`run` met too few.
    """

    def __init__(self, scan_points: np.ndarray, scan_normals: np.ndarray, reference_points: np.ndarray,
                 reference_normals: np.ndarray, reference_tree: cKDTree, scan_tree: cKDTree,
                 scan_offset: np.ndarray, *, radius: float, step: float, first_half: float, band: float,
                 own_band: float, max_depth: float, min_count: int, block_count: int,
                 k_query: int, cos_min: float) -> None:
        self.scan_points, self.scan_normals = scan_points, scan_normals
        self.reference_points, self.reference_normals = reference_points, reference_normals
        self.reference_tree, self.scan_tree, self.scan_offset = reference_tree, scan_tree, scan_offset
        self.radius, self.step, self.first_half, self.band = radius, step, first_half, band
        self.own_band, self.max_depth = own_band, max_depth
        self.min_count, self.block_count, self.k_query = min_count, block_count, k_query
        self.cos_min = cos_min
        # No reference point lies outside its bounding box: segments there need no query.
        self.box_lo = reference_points.min(axis=0) - radius
        self.box_hi = reference_points.max(axis=0) + radius

    def run(self, points: np.ndarray) -> tuple[_Found, np.ndarray]:
        """Distance, reference count, reference normal and spread for scan points ``points``.

        Returns
        -------
        found : tuple of (n,) distance, (n,) count, (n, 3) normal, (n,) spread
            Full-length arrays (one row per scan point), NaN / 0 except where
            a point of ``points`` found the reference surface.
        thin_t : (n,) float64
            Where a line met the reference too thinly to count, the axial
            offset of the nearest such place (NaN elsewhere), for
            :meth:`measure_thin`.
        """
        found = _no_data(len(self.scan_points))
        thin_t = np.full(len(self.scan_points), np.nan)
        if len(points) == 0:
            return found, thin_t
        step, min_count = self.step, self.min_count
        # The first window spans a whole step (or the noise band) either side of
        # the scan's surface: most points lie on an unchanged surface and are
        # settled here.
        t0, count0 = self._settle(found, points, self.scan_offset[points], self.first_half, min_count)
        ok = count0 >= min_count
        thin = (count0 > 0) & ~ok
        thin_t[points[thin]] = t0[thin]

        # Walk outward only for points with nothing near t = 0.
        hit_t = np.full(len(self.scan_points), np.nan)
        open_dirs = {+1.0: points[~ok], -1.0: points[~ok]}
        steps = int(np.ceil(max(self.max_depth - self.first_half, 0.0) / step)) + 1
        # A segment's queries reach this far from its centre: where neither
        # cloud has a point that near, the segment is empty space.
        ball = float(np.hypot(self.radius, step / 2.0))
        near_reference, near_scan = Reach(self.reference_points, ball), Reach(self.scan_points, ball)
        for k in range(1, steps + 1):
            for sign in (+1.0, -1.0):
                idx = open_dirs[sign]
                idx = idx[np.isnan(hit_t[idx])]
                if len(idx) == 0:
                    open_dirs[sign] = idx
                    continue
                # Segments tile the line beyond the first window (overlapping it by half a step).
                centre_t = sign * (self.first_half + (k - 1) * step)
                centres = self.scan_points[idx] + centre_t * self.scan_normals[idx]
                in_box = ((centres >= self.box_lo) & (centres <= self.box_hi)).all(axis=1)
                waiting = idx[~in_box]  # outside for now; a walk may still enter the box later
                idx = idx[in_box]
                if len(idx) == 0:
                    open_dirs[sign] = waiting
                    continue
                t_seg, n_ok, n_away, blocked_scan = self._segment(
                    idx, centre_t, near_reference.near(centres[in_box]), near_scan.near(centres[in_box]))
                # Where the scan's own surface crosses the segment too, the
                # reference points there are that surface's old state (the
                # far face of a wall across a slot), not this point's.
                hit = (n_ok >= min_count) & ~blocked_scan
                hit_t[idx[hit]] = t_seg[hit]
                thin = (n_ok > 0) & ~hit & ~blocked_scan & np.isnan(thin_t[idx])
                thin_t[idx[thin]] = t_seg[thin]
                blocked = ~hit & ((n_away >= min_count) | blocked_scan)
                open_dirs[sign] = np.concatenate([idx[~hit & ~blocked], waiting])

        # Re-measure each far hit with a window centred on it, so a surface
        # that straddled two segments is not cut in half.
        hit = np.flatnonzero(~np.isnan(hit_t))
        if len(hit):
            self._settle(found, hit, hit_t[hit], max(step, self.band), min_count)
        return found, thin_t

    def _segment(self, idx: np.ndarray, centre_t: float, near_reference: np.ndarray, near_scan: np.ndarray,
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """One segment of each line of ``idx``: the reference's median offset, compatible and
        facing-away counts there, and whether the scan's own surface crosses it.

        Queried only where each cloud has points within reach of the segment
        (``near_reference``, ``near_scan``): elsewhere it is empty.
        """
        m = len(idx)
        t_seg, n_ok, n_away = np.full(m, np.nan), np.zeros(m, dtype=np.int64), np.zeros(m, dtype=np.int64)
        blocked_scan = np.zeros(m, dtype=bool)
        if near_reference.any():
            t_seg[near_reference], n_ok[near_reference], n_away[near_reference], _, _ = measure_cylinders(
                idx[near_reference], centre_t, self.step / 2.0, *self._shared())
        if near_scan.any():
            (blocked_scan[near_scan],) = scan_crossings(
                idx[near_scan], centre_t, self.step, self.scan_points, self.scan_normals, self.scan_tree,
                self.radius, self.k_query, self.block_count, self.own_band)
        return t_seg, n_ok, n_away, blocked_scan

    def measure_thin(self, points: np.ndarray, thin_t: np.ndarray, min_count: int) -> _Found:
        """Measure, with ``min_count`` points enough, where :meth:`run` met the reference too thinly.

        Only at the place along each line (``thin_t`` from :meth:`run`)
        where some compatible reference points were found but fewer than a
        surface needs (a grazing view samples a surface sparsely). Lines
        that met no reference point at all stay without data (coverage is
        not change). Returns like :meth:`run`'s ``found``.
        """
        found = _no_data(len(self.scan_points))
        points = points[~np.isnan(thin_t[points])]
        if len(points):
            self._settle(found, points, thin_t[points], max(self.step, self.band), min_count)
        return found

    def _settle(self, found: _Found, points: np.ndarray, centre_t: np.ndarray, half_length: float,
                min_count: int) -> tuple[np.ndarray, np.ndarray]:
        """Measure one window per point; where ``min_count`` compatible points lie in it, record them in ``found``.

        Returns the window's median axial offsets and compatible counts.
        """
        t_ref, count, _, normal_ref, spread = measure_cylinders(points, centre_t, half_length, *self._shared())
        keep = count >= min_count
        good = points[keep]
        distance, n_reference, ref_normal, spread_ref = found
        distance[good] = self.scan_offset[good] - t_ref[keep]
        n_reference[good], ref_normal[good], spread_ref[good] = count[keep], normal_ref[keep], spread[keep]
        return t_ref, count

    def _shared(self) -> tuple:
        """The arguments of :func:`measure_cylinders` after the per-point ones."""
        return (self.scan_points, self.scan_normals, self.reference_points, self.reference_normals,
                self.reference_tree, self.radius, self.cos_min, self.k_query, self.band)
