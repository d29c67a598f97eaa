"""Evidence of change between two scans that say where their sensor was.

A range scanner measured a point by looking at it: the segment from the
sensor to the point crossed nothing solid (:mod:`core.points.freespace`
uses the same fact for reflection). Two scans of a part therefore testify
against each other, and a distance alone does not:

* **removed**: the new scan's line of sight to a point passes through
  surface the reference measured, facing that sensor, with the point
  behind it: the material that stood between is gone;
* **added**: a new point stands in front of reference surface on the
  reference's line of sight to it: the old scanner looked through space
  where the new surface now stands;
* **added** too: a new point stands below the table the reference scan's
  part rested on (a scan is reported in the turntable frame, the table
  top the plane z = 0): that space was the table's, never the part's, so
  whatever stands there now was glued on the face that stood on it;
* the same change: new surface joined to proven change that the comparison
  found no old surface for and that no old line of sight passed or old
  surface lies near (a handle's rod before the background, a carve's
  steep walls): nothing says it was there before, and it is one piece
  with what is proven;
* neither: no line of sight of one scan meets the other's surface, so
  neither can vouch for a difference there (the inside of a bore the old
  scan never looked into, the face that stood on the table): **no data**,
  whatever a distance along the normal says.

A line of sight that only *skims* a surface (past the rim of a bore seen
from its floor, past the top edge of a boss) comes within the search
radius of it without passing through: the surface points near the line
then lie all on one side of it. A crossing needs surface *around* the
line: the mean lateral offset of the crossing points from the line must be
small against the radius (a full disc has mean 0, a half disc 4r/3π ≈
0.42 r; :data:`BALANCE_FRACTION`).

:func:`sight_evidence` measures both kinds for every point of the new scan;
:meth:`Evidence.merge` and :meth:`Evidence.keep` are what change detection
(:mod:`core.changes.detect`) does with them: fill gaps of the distance
comparison where the lines of sight prove a change, and drop regions that
no line of sight vouches for.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from core.changes.cylinders import cylinder_members
from core.changes.m3c2 import surface_offsets
from core.changes.regions import Region
from core.changes.sightlines import CHUNK, FACING_COS, Cells, Walk, sight_directions
from core.changes.table import table_height, table_witness
from core.points.freespace import LinesOfSight
from core.points.kdtree import KDTree
from core.points.sampling import bounding_diagonal
from core.types import PointCloud

logger = logging.getLogger(__name__)

#: A point lies in front of (behind) a surface point when it is this many
#: single-point noise sigmas (both scans' combined) off its tangent plane.
FRONT_SIGMAS = 2.0
#: Lines that must cross for a point to count (one line is one noisy witness).
MIN_LINES = 3
#: A region is kept when at least this share of its points has evidence of
#: its kind (its rim, shallower than the evidence margin, rides along).
KEEP_SHARE = 0.2
#: An added region short of that share is judged again on the points the
#: reference could have vouched for at all (:meth:`Evidence.keep`), when at
#: least this many of its points are proven (a disc's worth: one crossing).
WITNESS_MIN_PROVEN = 12
#: The grid those points are looked up on: this many cells per cylinder
#: radius, and at most this many cells (a region the size of the part).
WITNESS_CELLS_PER_RADIUS = 2.0
WITNESS_MAX_CELLS = 2_000_000
#: Proven changed points spread to new points joined to them within this many
#: radii (the scan's own spacing, a few points per radius) that the comparison
#: could not measure and no reference line or surface could have vouched for
#: (:func:`_grown`).
GROW_LINK_RADII = 1.0
#: A removal grows only this many radii from its proven points, and no deeper
#: than they are: the new scan's view of surface the old one never saw (a
#: blob's underside curving away) lies behind the old surface's last ring,
#: and a carve joined to it through its unmeasured wall spread over the
#: underside (a 156 mm3 file stroke became 881 mm3). An addition is not
#: bounded: a handle's rod stands far past its proven foot, and unseen
#: convex surface is never in front of the old.
GROW_REMOVED_RADII = 3.0


@dataclass(frozen=True)
class Evidence:
    """Lines-of-sight evidence per point of the new scan.

    Attributes
    ----------
    removed : (n,) bool
        The new line of sight to the point crossed reference surface in front of it.
    added : (n,) bool
        The point stands in front of reference surface on a reference line of sight.
    depth : (n,) float64
        Signed offset from the old surface where there is evidence
        (negative: removed), NaN elsewhere.
    normal : (n, 3) float64
        The old surface's mean unit normal where the evidence was found
        (the crossed surface; the surface the old lines started from), NaN elsewhere.
    on_table : (n,) bool
        The point lies on the face the reference's part stood on (at the
        table, facing it): the reference scanner never saw that face, so
        any distance there was measured to some other surface.
    origins : (n, 3) float64, optional
        The new points on their own surface, in the reference frame.
    reference_lines : LinesOfSight, optional
        The reference's lines of sight, each used from ``margin`` short of
        its point: where they passed, the reference could vouch for new
        surface (:meth:`keep`).
    reference_tree : cKDTree, optional
        Over the reference's points: where it measured surface, it could too.
    radius, margin : float
        The cylinder radius and the evidence margin the evidence was found with.
    """

    removed: np.ndarray
    added: np.ndarray
    depth: np.ndarray
    normal: np.ndarray
    on_table: np.ndarray | None = None
    origins: np.ndarray | None = None
    reference_lines: LinesOfSight | None = None
    reference_tree: cKDTree | None = None
    radius: float = 0.0
    margin: float = 0.0

    @property
    def any(self) -> np.ndarray:
        """(n,) bool: evidence of either kind."""
        return self.removed | self.added

    def merge(self, distance: np.ndarray, changed: np.ndarray, reference_normals: np.ndarray,
              normals: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Fill the distance comparison's gaps where the lines of sight prove a change.

        A point the comparison found no reference surface for (NaN), or
        matched to old surface facing against the surface the evidence
        found, but whose line of sight proves a change takes the evidence's depth and
        counts as changed, with the old surface's orientation the evidence
        found (a glued block's side stands at right angles to the old
        surface: its footprint there is nil); every other point keeps its
        distance, label and match.

        Parameters
        ----------
        distance : (n,) float
            Signed distances, NaN where the reference had no data.
        changed : (n,) bool
            Beyond the level of detection.
        reference_normals, normals : (n, 3) float
            The old surface's normal at each point's match (NaN where none)
            and the point's own.

        Returns
        -------
        distance : (n,) float64
        changed : (n,) bool
        reference_normals : (n, 3) float64
        """
        distance = np.array(distance, dtype=np.float64)
        changed = np.array(changed, dtype=bool)
        reference_normals = np.array(reference_normals, dtype=np.float64)
        # A match whose old surface faces against the one the evidence found
        # is the far side of a thin wall (a bracket's top, 3 mm over the
        # blob glued under it): the lines of sight found the near one.
        with np.errstate(invalid="ignore"):
            against = np.einsum("ij,ij->i", np.nan_to_num(reference_normals), np.nan_to_num(self.normal)) < 0
        gap = (np.isnan(distance) | against) & self.any
        distance[gap] = self.depth[gap]
        changed[gap] = True
        reference_normals[gap] = self.normal[gap]
        if self.on_table is not None:
            # Matched through the part's material (a cross bore's ceiling
            # above the old bottom): no data, whatever the distance says.
            unseen = self.on_table & ~self.any
            distance[unseen] = np.nan
            changed[unseen] = False
            reference_normals[unseen] = np.nan
        return distance, changed, reference_normals

    def keep(self, labels: np.ndarray, regions: Sequence[Region]) -> tuple[np.ndarray, tuple[Region, ...]]:
        """Only the regions a line of sight vouches for (:data:`KEEP_SHARE` of their points), renumbered.

        An added point is proven by the reference's lines of sight, and
        those may never have come near it: a block glued where the old scan
        did not look (its flanks low on a blob, facing the table) is proven
        only on its top. Unproven points no reference line passed are no
        evidence either way; unproven points a line passed are evidence
        against. So an added region short of the share, with at least
        :data:`WITNESS_MIN_PROVEN` proven points, is kept when its proven
        points are that share of the points a line passed or proved
        (:meth:`witnessed`). On unchanged surface that slipped, the lines
        that measured it pass just in front of it: the share stays low.

        Returns
        -------
        labels : (n,) int64
            Region id per point, -1 for none.
        regions : tuple of Region
        """
        labels = np.asarray(labels)
        out = np.full(len(labels), -1, dtype=np.int64)
        kept: list[Region] = []
        for region in regions:
            members = labels == region.id
            proof = self.removed if region.kind == "removed" else self.added
            share = float(proof[members].mean()) if members.any() else 0.0
            proven = int(proof[members].sum())
            if region.kind == "added" and share < KEEP_SHARE and proven >= WITNESS_MIN_PROVEN:
                could = self.witnessed(members)
                if could is not None:
                    share = proven / max(int((could | proof[members]).sum()), 1)
                    logger.info("evidence: added region of %d points: %d proven, %d a reference line "
                                "passed or proved", int(members.sum()), proven,
                                int((could | proof[members]).sum()))
            if members.any() and share >= KEEP_SHARE:
                out[members] = len(kept)
                kept.append(dataclasses.replace(region, id=len(kept)))
            else:
                logger.info("evidence: %s region of %d points dropped, no line of sight vouches for it "
                            "(%.0f %% of its points)", region.kind, int(members.sum()),
                            100.0 * float(proof[members].mean()) if members.any() else 0.0)
        return out, tuple(kept)

    def witnessed(self, members: np.ndarray) -> np.ndarray | None:
        """Which of the masked new points the reference could have vouched for.

        Those a reference line of sight passed (from two views) and those
        within the radius of surface the reference measured. The lines: on
        a grid over the points' box (:data:`WITNESS_CELLS_PER_RADIUS`),
        marked as in :meth:`core.points.freespace.LinesOfSight.crossed`; a
        point takes its nearest grid point's mark (a point on unchanged
        surface is passed only by a third of the time: the lines that
        measured it start a margin in front of it; the surface test
        catches the rest). None without the reference's lines.

        Returns
        -------
        (k,) bool
            One per point of ``members`` (an (n,) bool mask).
        """
        if self.reference_lines is None or self.origins is None or not self.radius > 0:
            return None
        return witnessed_points(self.origins[np.asarray(members, dtype=bool)], self.reference_lines,
                                self.reference_tree, radius=self.radius, margin=self.margin)


def witnessed_points(points: np.ndarray, reference_lines: LinesOfSight, reference_tree: cKDTree | None, *,
                     radius: float, margin: float) -> np.ndarray:
    """Which of ``(k, 3)`` points (reference frame) the reference could have vouched for.

    See :meth:`Evidence.witnessed`: a reference line of sight (used from
    ``margin`` short of its point) passed them, from two views, or
    reference surface lies within ``radius``.

    Returns
    -------
    (k,) bool
    """
    if len(points) == 0:
        return np.zeros(0, dtype=bool)
    lo, hi = points.min(axis=0) - radius, points.max(axis=0) + radius
    cell = radius / WITNESS_CELLS_PER_RADIUS
    cell = max(cell, float(np.prod(hi - lo) / WITNESS_MAX_CELLS) ** (1.0 / 3.0))
    axes = [np.arange(a, b + cell, cell) for a, b in zip(lo, hi, strict=True)]
    passed = reference_lines.crossed(axes, margin=margin)
    index = np.clip(np.rint((points - lo) / cell).astype(np.int64), 0, np.array(passed.shape) - 1)
    could = passed[index[:, 0], index[:, 1], index[:, 2]]
    if reference_tree is not None:
        gap, _ = reference_tree.query(points, k=1, distance_upper_bound=radius)
        could |= np.isfinite(gap)
    return could


#: The added walk reaches as far as this quantile of the candidate points'
#: distances to the reference (a stray point far off must not set it)...
ADDED_REACH_QUANTILE = 0.995
#: ...plus this many cylinder radii, and never beyond the reference's bounding diagonal.
ADDED_REACH_RADII = 2.0


def added_reach(candidates: np.ndarray, reference_points: np.ndarray, *, radius: float, max_depth: float,
                reference_index: KDTree | None = None) -> float:
    """How far along the reference's lines of sight new surface must be looked for.

    As far as the new points the comparison found changed or could not
    measure stand from the reference's surface (the top of a glued handle's
    rod, 12 mm over a 35 mm blob whose ``max_depth`` is 7 mm), at least
    ``max_depth``: an unchanged scan walks no farther than before.

    Parameters
    ----------
    candidates : (c, 3) float
        Those new points, in the reference frame.
    reference_points : (m, 3) float
    reference_index : KDTree, optional
        Open3D's index over ``reference_points`` (built when not given): not
        scipy's cKDTree, whose k = 1 query visits many leaves for points
        millimetres off the surface (52k such points of a 124k-point block:
        1.4 s against 0.15 s).
    """
    if len(candidates) == 0 or len(reference_points) == 0:
        return max_depth
    index = reference_index if reference_index is not None else KDTree(reference_points)
    diagonal = bounding_diagonal(reference_points)
    gap, _ = index.query(candidates, k=1, distance_upper_bound=diagonal)
    gap = np.where(np.isfinite(gap), gap, diagonal)
    reach = float(np.quantile(gap, ADDED_REACH_QUANTILE)) + ADDED_REACH_RADII * radius
    return float(np.clip(reach, max_depth, max(diagonal, max_depth)))


def sensors_of(cloud: PointCloud) -> np.ndarray | None:
    """``(n, 3)`` finite sensor positions of every point of ``cloud``, or None when it has none."""
    sensors = cloud.sensor_positions()
    if sensors is None or sensors.shape != (len(cloud), 3) or not np.isfinite(sensors).all():
        return None
    return sensors


def between_scans(reference: PointCloud, scan: PointCloud, pose: np.ndarray, points: np.ndarray,
                  normals: np.ndarray, reference_normals: np.ndarray, distance: np.ndarray,
                  changed: np.ndarray, *, radius: float, max_depth: float, sigma_scan: float,
                  sigma_reference: float, level: float = 0.0, tree: cKDTree | None = None,
                  reference_tree: cKDTree | None = None, scan_offset: np.ndarray | None = None,
                  reference_offset: np.ndarray | None = None) -> Evidence | None:
    """:func:`sight_evidence` for a scan compared with a reference scan, or None without sensor positions.

    Parameters
    ----------
    reference, scan : PointCloud
        As given to change detection; their ``sensor_x/y/z`` fields say
        where each point was seen from (None is returned when either lacks
        them: scans exported by other software keep the distance comparison
        alone).
    pose : (4, 4) float
        SCAN to REFERENCE.
    points, normals : (n, 3) float
        The scan in the reference frame (``scan`` moved by ``pose``), outward unit normals.
    reference_normals : (m, 3) float
        The reference's outward unit normals, one per point of ``reference``.
    distance, changed : (n,)
        The distance comparison's result: only points it found changed or
        had no data for are tested for removal.
    level : float
        The comparison's level of detection (registration error included):
        a point stands below the reference's table only by more than it.
    scan_offset, reference_offset : (n,), (m,) float, optional
        Each cloud's own surface along its normals
        (:func:`core.changes.m3c2.surface_offsets`), when the caller has
        found them already (a rigid motion keeps them).
    """
    reference_sensors, scan_sensors = sensors_of(reference), sensors_of(scan)
    if reference_sensors is None or scan_sensors is None or len(points) != len(scan):
        return None
    pose = np.asarray(pose, dtype=np.float64)
    sensors = scan_sensors @ pose[:3, :3].T + pose[:3, 3]
    reference_points = np.asarray(reference.points, dtype=np.float64)
    candidates = np.asarray(changed, dtype=bool) | np.isnan(distance)
    index = KDTree(reference_points)  # for points far off the reference (added_reach)
    return sight_evidence(points, normals, sensors, reference_points,
                          reference_normals, reference_sensors, radius=radius, max_depth=max_depth,
                          added_depth=added_reach(points[candidates], reference_points, radius=radius,
                                                  max_depth=max_depth, reference_index=index),
                          reference_index=index,
                          sigma_scan=sigma_scan, sigma_reference=sigma_reference,
                          candidates=candidates, tree=tree,
                          reference_tree=reference_tree, scan_offset=scan_offset,
                          reference_offset=reference_offset,
                          table=table_height(reference_points, reference_sensors,
                                             FRONT_SIGMAS * sigma_reference),
                          table_margin=float(level), reference_views=reference.fields.get("view"),
                          unmeasured=np.isnan(distance))


def sight_evidence(points: np.ndarray, normals: np.ndarray, sensors: np.ndarray,
                   reference_points: np.ndarray, reference_normals: np.ndarray,
                   reference_sensors: np.ndarray, *, radius: float, max_depth: float,
                   sigma_scan: float, sigma_reference: float, added_depth: float | None = None,
                   expected_count: int = 12,
                   min_count: int = 3, candidates: np.ndarray | None = None,
                   tree: cKDTree | None = None,
                   reference_tree: cKDTree | None = None, table: float | None = None,
                   table_margin: float = 0.0, scan_offset: np.ndarray | None = None,
                   reference_offset: np.ndarray | None = None,
                   reference_views: np.ndarray | None = None,
                   unmeasured: np.ndarray | None = None,
                   reference_index: KDTree | None = None) -> Evidence:
    """Removed and added evidence for the new scan's points (see the module docstring).

    Parameters
    ----------
    points, normals, sensors : (n, 3) float
        The new scan in the reference frame: points, outward unit normals,
        where the sensor saw each point from.
    reference_points, reference_normals, reference_sensors : (m, 3) float
        The reference scan likewise.
    radius : float
        Lines of sight are followed as cylinders of this radius.
    max_depth : float
        How far from a point along its line a crossing is looked for.
    sigma_scan, sigma_reference : float
        Each scan's noise normal to the surface.
    added_depth : float, optional
        How far along a reference line new surface is looked for (an
        addition can stand taller than any removal goes deep: a glued
        handle); ``max_depth`` when None (:func:`added_reach`).
    expected_count : int
        About how many points a disc of ``radius`` holds.
    min_count : int
        Surface points a crossing needs.
    candidates : (n,) bool, optional
        Only these new points are tested for removal (the rest cannot
        matter to the caller); all by default. Additions are looked for
        along every reference line.
    table : float, optional
        Height (z) of the table top the reference's part rested on, in the
        reference frame (:func:`table_height`); None when unknown.
    table_margin : float
        How far below the table, beyond the evidence margin, a new point
        must stand to count as added there (the registration's slack).
    scan_offset, reference_offset : (n,), (m,) float, optional
        Where each point's own surface lies along its normal
        (:func:`core.changes.m3c2.surface_offsets`); found here when not given.
    reference_views : (m,) int, optional
        The view (turntable stop) each reference point was seen in; each
        sensor position counts as its own view when not given.
    unmeasured : (n,) bool, optional
        New points the distance comparison found no reference surface for.
        Proven changes spread into those of them joined to one, standing in
        front of the old surface (added) or behind it (removed), that no
        reference line or surface could have vouched for (:func:`_grown`):
        a handle's rod, most of which stands before the background in every
        old view; a carve's steep walls.
    reference_index : KDTree, optional
        Open3D's index over ``reference_points`` for the growth's nearest
        old surface (:func:`added_reach`); built when needed and not given.

    Returns
    -------
    Evidence
    """
    points = np.asarray(points, dtype=np.float64)
    normals = np.asarray(normals, dtype=np.float64)
    reference_points = np.asarray(reference_points, dtype=np.float64)
    reference_normals = np.asarray(reference_normals, dtype=np.float64)
    n = len(points)
    tree = tree if tree is not None else cKDTree(points)
    reference_tree = reference_tree if reference_tree is not None else cKDTree(reference_points)
    k_query = max(int(3 * expected_count), 24)
    # A line starts at its point's own surface, not at the noisy point: one
    # outlying origin would otherwise see its whole neighbourhood in front.
    origin_new = _denoised(points, normals, tree, radius, sigma_scan, k_query, scan_offset)
    origin_ref = _denoised(reference_points, reference_normals, reference_tree, radius, sigma_reference,
                           k_query, reference_offset)
    margin = FRONT_SIGMAS * float(np.hypot(sigma_scan, sigma_reference))
    walk = Walk(radius=radius, max_depth=max_depth, margin=margin, min_count=min_count, k_query=k_query)

    removed = np.zeros(n, dtype=bool)
    depth = np.full(n, np.nan)
    normal = np.full((n, 3), np.nan)
    new_dirs = sight_directions(origin_new, np.asarray(sensors, dtype=np.float64))
    ref_dirs = sight_directions(origin_ref, np.asarray(reference_sensors, dtype=np.float64))
    # A line that grazes its own surface is a poor witness: its point's place
    # along it is uncertain by the range noise, and near an edge its own
    # surface blurs into the next. Both ends of the evidence must be seen
    # as well as a crossed surface must (FACING_COS).
    new_ok = np.einsum("ij,ij->i", normals, new_dirs) > FACING_COS
    ref_ok = np.einsum("ij,ij->i", reference_normals, ref_dirs) > FACING_COS
    test = np.flatnonzero(new_ok if candidates is None else new_ok & candidates)
    # Removed: the new line of sight meets old surface in front of the new point.
    ref_cells = Cells.of(reference_points, reference_normals, radius)
    hit, hit_depth, crossing = walk.crossings(origin_new[test], new_dirs[test], ref_cells, reference_points,
                                       reference_normals, reference_tree)
    # One line is one noisy witness: a point counts as removed when the
    # lines of at least MIN_LINES points around it (itself included) cross.
    crossed = test[hit]
    if len(crossed):
        support = cKDTree(origin_new[crossed]).query_ball_point(origin_new[crossed], r=radius,
                                                                 return_length=True)
        keep = support >= MIN_LINES
        removed[crossed[keep]] = True
        depth[crossed[keep]] = -hit_depth[hit][keep]
        normal[test[crossing[:, 0]]] = 0.0
        np.add.at(normal, test[crossing[:, 0]], reference_normals[crossing[:, 1]])
        normal[~removed] = np.nan

    # Added: an old line of sight meets new surface in front of the old point;
    # the new points crossed are the addition.
    witnesses = np.flatnonzero(ref_ok)
    new_cells = Cells.of(points, normals, radius)
    reach = walk if added_depth is None else dataclasses.replace(walk, max_depth=max(added_depth, max_depth))
    _, _, pairs = reach.crossings(origin_ref[witnesses], ref_dirs[witnesses], new_cells, points, normals,
                                  tree)
    added = np.zeros(n, dtype=bool)
    if len(pairs):
        pairs = np.concatenate([pairs, _inside_addition(pairs, origin_ref[witnesses], ref_dirs[witnesses], points,
                                                        tree, radius=radius, margin=margin, k_query=k_query)])
        members, origin = pairs[:, 1], witnesses[pairs[:, 0]]
        # How far each crossed point stands out of the old surface at the
        # line's origin (on a slope its own tangent plane would say more).
        height = np.einsum("ij,ij->i", points[members] - origin_ref[origin], reference_normals[origin])
        stands = height > margin
        members, origin, height = members[stands], origin[stands], height[stands]
        total = np.bincount(members, weights=height, minlength=n)
        # Each origin crosses once: the count is of distinct lines.
        count = np.bincount(members, minlength=n)
        added = count >= MIN_LINES
        fresh = added & ~removed
        depth[fresh] = total[fresh] / count[fresh]
        normal[fresh] = 0.0
        at = fresh[members]
        np.add.at(normal, members[at], reference_normals[origin[at]])
    on_table = None
    if table is not None:
        beneath, on_table = table_witness(origin_new, normals, reference_points, reference_normals,
                                          table=table, margin=margin + table_margin, radius=radius,
                                          company=MIN_LINES)
        beneath &= ~removed & ~added
        added |= beneath
        depth[beneath] = table - origin_new[beneath, 2]
        normal[beneath] = (0.0, 0.0, -1.0)
    reference_lines = LinesOfSight.of(reference_points, reference_sensors, reference_views)
    if unmeasured is not None:
        open_ = np.asarray(unmeasured, dtype=bool) & ~removed & ~added
        if on_table is not None:
            open_ &= ~on_table
        index = reference_index if reference_index is not None else KDTree(reference_points)
        for proven, sign in ((added & ~removed, 1.0), (removed & ~added, -1.0)):
            if not proven.any():
                continue
            grown, grown_depth, grown_normal = _grown(
                proven, open_, sign, origin_new, reference_points, reference_normals, reference_tree,
                reference_lines, index, radius=radius, margin=margin,
                bound=None if sign > 0 else (GROW_REMOVED_RADII * radius,
                                             float(np.nanmax(np.abs(depth[proven]))) + margin))
            (added if sign > 0 else removed)[grown] = True
            open_ &= ~grown
            depth[grown] = grown_depth[grown]
            normal[grown] = grown_normal[grown]
    # A point with evidence both ways (two layers, registration slack) keeps neither.
    both = removed & added
    removed[both] = added[both] = False
    depth[both] = np.nan
    normal[both] = np.nan
    with np.errstate(invalid="ignore", divide="ignore"):
        normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    logger.debug("evidence: %d removed, %d added of %d points (margin %.3g, radius %.3g)",
                 int(removed.sum()), int(added.sum()), n, margin, radius)
    return Evidence(removed=removed, added=added, depth=depth, normal=normal, on_table=on_table,
                    origins=origin_new, reference_tree=reference_tree,
                    reference_lines=reference_lines,
                    radius=float(radius), margin=margin)


def _grown(proven: np.ndarray, open_: np.ndarray, sign: float, origins: np.ndarray,
          reference_points: np.ndarray, reference_normals: np.ndarray,
          reference_tree: cKDTree, reference_lines: LinesOfSight | None, reference_index: KDTree, *,
          radius: float, margin: float,
          bound: tuple[float, float] | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Proven changes spread over the new surface joined to them that nothing could vouch for.

    A glued handle's rod stands, in most old views, before the background:
    no old line of sight ends behind it, so none crosses it, and only its
    foot and the stretch over the old surface are proven. A ball carve's
    steep walls are seen at angles where the new lines cross the old
    surface too obliquely to count. Either way the rest is new surface the
    comparison found no old surface for, joined to proven new surface.
    Where no old line passed it and no old surface lies within the radius
    (:meth:`Evidence.witnessed`), nothing says it was there before; it is
    the same change as the proven part, so it joins it. It must stand in
    front of the nearest old surface (``sign`` +1, added) or behind it
    (-1, removed) by more than the margin along that surface's normal,
    which also gives its signed depth.

    Parameters
    ----------
    proven : (n,) bool
        Points proven changed by the lines of sight, of one kind.
    open_ : (n,) bool
        Points it may spread to (unmeasured, not on the table, no evidence of their own).
    sign : float
        +1 for added, -1 for removed.
    origins : (n, 3) float
        The new points on their own surface, reference frame.
    bound : (distance, depth), optional
        Grow only this far from a proven point and this deep at most
        (:data:`GROW_REMOVED_RADII`); unbounded when None.

    Returns
    -------
    grown : (n,) bool
    depth : (n,) float64
        Signed offset from the nearest old surface where grown, NaN elsewhere.
    normal : (n, 3) float64
        That surface's normal where grown, NaN elsewhere.
    """
    n = len(origins)
    grown = np.zeros(n, dtype=bool)
    depth = np.full(n, np.nan)
    normal = np.full((n, 3), np.nan)
    candidates = np.flatnonzero(open_)
    if len(candidates) == 0 or len(reference_points) == 0:
        return grown, depth, normal
    _, nearest = reference_index.query(origins[candidates], k=1)  # far points: see added_reach
    height = np.einsum("ij,ij->i", origins[candidates] - reference_points[nearest], reference_normals[nearest])
    front = sign * height > margin
    if bound is not None:
        near_proven, _ = cKDTree(origins[proven]).query(origins[candidates], k=1, distance_upper_bound=bound[0])
        front &= np.isfinite(near_proven) & (np.abs(height) <= bound[1])
    candidates, nearest, height = candidates[front], nearest[front], height[front]

    def joined(allowed: np.ndarray) -> np.ndarray:
        """Of ``allowed`` (indices), those linked to a proven point through allowed points."""
        nodes = np.concatenate([np.flatnonzero(proven), allowed])
        if len(allowed) == 0:
            return allowed
        pairs = cKDTree(origins[nodes]).query_pairs(GROW_LINK_RADII * radius, output_type="ndarray")
        graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(len(nodes), len(nodes)))
        _, component = connected_components(graph, directed=False)
        seeded = np.zeros(component.max() + 1, dtype=bool)
        seeded[component[:int(proven.sum())]] = True
        return allowed[seeded[component[int(proven.sum()):]]]

    # Joined first (cheap), then only those no old line or surface could vouch for, joined again.
    reach = joined(candidates)
    if len(reach) and reference_lines is not None:
        could = witnessed_points(origins[reach], reference_lines, reference_tree, radius=radius, margin=margin)
        reach = joined(reach[~could])
    elif len(reach):
        gap, _ = reference_tree.query(origins[reach], k=1, distance_upper_bound=radius)
        reach = joined(reach[~np.isfinite(gap)])
    if len(reach) == 0:
        return grown, depth, normal
    grown[reach] = True
    at = np.searchsorted(candidates, reach)
    depth[reach] = height[at]
    normal[reach] = reference_normals[nearest[at]]
    logger.debug("evidence: %s grown by %d unmeasured points joined to %d proven",
                 "added" if sign > 0 else "removed", len(reach), int(proven.sum()))
    return grown, depth, normal


def _inside_addition(pairs: np.ndarray, origins: np.ndarray, directions: np.ndarray, points: np.ndarray,
                     tree: cKDTree, *, radius: float, margin: float, k_query: int) -> np.ndarray:
    """The new points along each crossing old line short of its crossing: the addition's far side.

    An old line that crossed new surface facing its sensor passed, before
    that, through all of the addition standing on its origin (a handle's
    underside and its flanks face away from that sensor, so the crossing
    test alone never marks them). Every new point within ``radius`` of the
    line between the origin (plus ``margin``) and the crossing's nearest
    point stood in space the old scanner looked through.

    Returns
    -------
    (p, 2) int64
        More ``(origin, new point)`` pairs, origins indexing ``origins``.
    """
    line = pairs[:, 0]
    t = np.einsum("ij,ij->i", points[pairs[:, 1]] - origins[line], directions[line])
    order = np.lexsort((t, line))
    first = order[np.r_[True, line[order][1:] != line[order][:-1]]]
    hit, near = line[first], t[first]
    keep = near > 2.0 * margin
    hit, near = hit[keep], near[keep]
    if len(hit) == 0:
        return np.zeros((0, 2), dtype=np.int64)
    half = 0.5 * (near - margin)
    out: list[np.ndarray] = []
    # Lines in groups of similar length, so each query fetches enough neighbours.
    for start in range(0, len(hit), CHUNK):
        idx, h = hit[start:start + CHUNK], half[start:start + CHUNK]
        k = min(int(k_query * np.ceil(float(h.max()) / radius + 1.0)), len(points))
        nbr, t_m, inside = cylinder_members(idx, margin + h, float(h.max()), origins, directions, points,
                                            tree, radius, k)
        inside &= (t_m > margin) & (t_m < (margin + 2.0 * h)[:, None])
        rows, cols = np.nonzero(inside)
        out.append(np.column_stack([idx[rows], nbr[rows, cols]]))
    return np.concatenate(out) if out else np.zeros((0, 2), dtype=np.int64)


def _denoised(points: np.ndarray, normals: np.ndarray, tree: cKDTree, radius: float, sigma: float,
              k_query: int, offset: np.ndarray | None = None) -> np.ndarray:
    """Each point moved onto its own surface along its normal (:func:`core.changes.m3c2.surface_offsets`)."""
    if offset is None:
        offset, _, _ = surface_offsets(points, normals, radius=radius, sigma=sigma, k_query=k_query, tree=tree)
    return points + offset[:, None] * normals
