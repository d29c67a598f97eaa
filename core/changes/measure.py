"""One detection of the scan in one pose: distances, thresholds, changed points.

:class:`Comparison` holds the scan and the reference prepared once
(:func:`core.changes.detect.detect_changes` builds it); its
:meth:`~Comparison.measure` is called for each pose worth measuring (the
registration's, an ambiguous alternative, the stable-part refinement) and
returns a :class:`Pass`.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import TYPE_CHECKING

import numpy as np
from scipy.spatial import cKDTree

from core.changes.m3c2 import SurfaceOffsets, compare_clouds, query_size, surface_offsets
from core.changes.mesh_distance import MeshDistance, ScanNeighbours, mesh_distances, scan_neighbours
from core.points.noise import distance_spread, level_of_detection, registration_error

if TYPE_CHECKING:
    import trimesh  # a scan-to-scan diff never loads it (~0.9 s of imports)

#: Points an averaging neighbourhood should hold: the cylinder radius is
#: the distance that holds this many, so noise averages by sqrt(12).
NEIGHBOURHOOD_POINTS = 12
#: Scan points with fewer same-facing neighbours within the averaging
#: radius than the expected count over this are strays: no data.
STRAY_FRACTION = 4
#: After a small rigid correction (:meth:`Comparison.moved`), a point whose
#: predicted distance stays within this share of its LoD is not measured
#: again: its verdict cannot change by the correction's second-order terms.
CALM_LOD_SHARE = 0.6
#: A correction that moves some point by more than this share of the LoD
#: is no small one: the scan is measured again whole.
SMALL_MOTION_LOD_SHARE = 0.5


@dataclass(frozen=True)
class Scales:
    """Each input's noise and the averaging radius (data units)."""

    sigma_scan: float
    sigma_ref: float  # 0 for a model: it is exact
    radius: float  # holds NEIGHBOURHOOD_POINTS of the sparser input
    max_depth: float


@dataclass(frozen=True)
class Pass:
    """One measurement of the scan in one pose (arrays are per scan point)."""

    pose: np.ndarray
    points: np.ndarray
    normals: np.ndarray
    tree: cKDTree
    distance: np.ndarray
    ref_normals: np.ndarray
    lod: np.ndarray
    reg_error: float
    changed: np.ndarray
    thin: np.ndarray  # measured on a thin reference trace: may extend a region, not start one
    spread: np.ndarray  # each distance's standard deviation from noise alone
    #: (k, 2) point index pairs a region's components are joined by beyond the
    #: link radius (a stray and the change it joined, :mod:`core.changes.strays`).
    links: np.ndarray | None = None

    @property
    def lod_median(self) -> float:
        """The median level of detection (0 when no point has one)."""
        return float(np.nanmedian(self.lod)) if np.isfinite(self.lod).any() else 0.0


@dataclass(frozen=True)
class Comparison:
    """The scan and the reference prepared for measuring the scan in any pose.

    Normals are at the noise's scale (:func:`noise_scale_normals`); against a
    model ``mesh_query`` measures distances to its surface, against a scan
    ``ref_tree`` serves the cylinder comparison.
    """

    scan_points: np.ndarray
    scan_normals: np.ndarray
    ref_points: np.ndarray
    ref_normals: np.ndarray
    scales: Scales
    tolerance: float | None
    mesh_query: MeshDistance | None
    ref_tree: cKDTree | None
    mesh: trimesh.Trimesh | None  # the reference surface when it is a model

    @cached_property
    def scan_tree(self) -> cKDTree:
        """The scan's tree in its own pose: neighbourhoods within the scan do not depend on the pose."""
        return cKDTree(self.scan_points)

    @cached_property
    def scan_neighbours(self) -> ScanNeighbours:
        """The scan's averaging neighbourhoods, found once for every pose (rigid motion keeps them)."""
        return scan_neighbours(self.scan_points, self.scan_normals, self.scan_tree,
                               self.scales.radius, NEIGHBOURHOOD_POINTS)

    @property
    def _own_query(self) -> int:
        # Enough neighbours for the cylinder comparison and for the lines of
        # sight (core.changes.evidence fetches three neighbourhoods' worth).
        s = self.scales
        return max(query_size(s.radius, NEIGHBOURHOOD_POINTS, s.sigma_scan, s.sigma_ref),
                   3 * NEIGHBOURHOOD_POINTS)

    @cached_property
    def scan_surface(self) -> SurfaceOffsets:
        """Where each scan point's own surface lies along its normal, found once for every pose."""
        return surface_offsets(self.scan_points, self.scan_normals, radius=self.scales.radius,
                               sigma=self.scales.sigma_scan, k_query=self._own_query, tree=self.scan_tree)

    @cached_property
    def reference_surface(self) -> SurfaceOffsets:
        """The reference scan's own surface likewise (lines of sight start on it)."""
        return surface_offsets(self.ref_points, self.ref_normals, radius=self.scales.radius,
                               sigma=self.scales.sigma_ref, k_query=self._own_query, tree=self.ref_tree)

    def measure(self, pose: np.ndarray, only: np.ndarray | None = None) -> Pass:
        """Distances, thresholds and changed points with the scan in ``pose``.

        ``only`` (k,) int: against a scan, measure just these points (the
        rest without data, their LoD meaningless); the whole scan otherwise.
        """
        return self._measured(pose, *self._posed(pose), only=only)

    def _posed(self, pose: np.ndarray) -> tuple[np.ndarray, np.ndarray, cKDTree]:
        """The scan's points, normals and their tree in ``pose``."""
        points = self.scan_points @ pose[:3, :3].T + pose[:3, 3]
        return points, self.scan_normals @ pose[:3, :3].T, cKDTree(points)

    def _measured(self, pose: np.ndarray, points: np.ndarray, normals: np.ndarray, tree: cKDTree,
                  only: np.ndarray | None = None) -> Pass:
        """The pass of the scan already put in ``pose`` (:meth:`_posed`)."""
        distance, ref_nrm, spread, thin = self._distances(points, normals, tree, only=only)
        return self._pass(pose, points, normals, tree, distance, ref_nrm, spread, thin)

    def moved(self, previous: Pass, step: np.ndarray) -> Pass:
        """``previous`` after the small rigid correction ``step`` (4, 4), applied after its pose.

        Against a scan, a point that lay well within its level of detection
        on a surface found at once is not measured again: moving the scan
        by ``d`` moves its distance along its normal by ``d . n`` (the
        reference stands still; the cylinder's members change only at its
        rim), and a gap stays a gap. Only changed points, thin traces and
        points near their threshold are measured again. A correction larger than
        :data:`SMALL_MOTION_LOD_SHARE` of the LoD, or a model reference
        (whose distances are a neighbourhood's median), is measured whole.
        """
        pose = step @ previous.pose
        if self.mesh_query is not None or self.tolerance is not None:
            return self.measure(pose)
        points, normals, tree = self._posed(pose)
        shift = np.einsum("ij,ij->i", points - previous.points, previous.normals)
        if not float(np.max(np.abs(shift), initial=0.0)) < SMALL_MOTION_LOD_SHARE * previous.lod_median:
            return self._measured(pose, points, normals, tree)
        predicted = previous.distance + shift
        # A gap stays one: a line that met no surface within the search
        # depth meets none a fraction of the LoD away (bench/diff_speed seed
        # 932114848: of 27,137 gaps, measured again, 242 found data and 15
        # a change, lone points none of which makes a region).
        calm = (~previous.changed & ~previous.thin
                & (np.isnan(predicted) | (np.abs(predicted) < CALM_LOD_SHARE * previous.lod)))
        distance, ref_nrm, spread, thin = self._distances(points, normals, tree, only=np.flatnonzero(~calm))
        distance[calm], ref_nrm[calm] = predicted[calm], previous.ref_normals[calm]
        spread[calm] = previous.spread[calm]
        return self._pass(pose, points, normals, tree, distance, ref_nrm, spread, thin)

    def _distances(self, points: np.ndarray, normals: np.ndarray, tree: cKDTree,
                   only: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Distance, reference normal, noise spread and thin flag of each point in this pose.

        ``only``: against a scan, the points to measure (the rest without data).
        """
        s = self.scales
        if self.mesh_query is not None:
            distance, n_ref, n_scan, ref_nrm, spread_scan = mesh_distances(
                self.mesh_query, points, normals, tree, s.radius, NEIGHBOURHOOD_POINTS,
                self.scan_neighbours)
            spread_ref = np.zeros(len(points))
            thin = np.zeros(len(points), dtype=bool)
        else:
            cmp = compare_clouds(points, normals, self.ref_points, self.ref_normals, radius=s.radius,
                                 max_depth=s.max_depth, expected_count=NEIGHBOURHOOD_POINTS,
                                 sigma_scan=s.sigma_scan, sigma_reference=s.sigma_ref,
                                 scan_tree=tree, reference_tree=self.ref_tree,
                                 scan_surface=self.scan_surface, only=only)
            distance, n_ref, n_scan, ref_nrm = (cmp.distance, cmp.n_reference, cmp.n_scan,
                                                cmp.reference_normals)
            spread_ref, spread_scan, thin = cmp.spread_reference, cmp.spread_scan, cmp.thin
        # A point with hardly any neighbours of its own is an outlier or a
        # stray: its distance cannot be averaged, so it is not measured.
        distance = np.where(n_scan < NEIGHBOURHOOD_POINTS // STRAY_FRACTION, np.nan, distance)
        # M3C2 uses each cylinder's own roughness; never less than the
        # cloud-wide noise, so a lucky quiet neighbourhood is not trusted more.
        local_ref = np.fmax(np.nan_to_num(spread_ref), s.sigma_ref)
        local_scan = np.fmax(np.nan_to_num(spread_scan), s.sigma_scan)
        return distance, ref_nrm, distance_spread(local_ref, n_ref, local_scan, n_scan), thin

    def _pass(self, pose: np.ndarray, points: np.ndarray, normals: np.ndarray, tree: cKDTree,
              distance: np.ndarray, ref_nrm: np.ndarray, spread: np.ndarray, thin: np.ndarray) -> Pass:
        """The pass of these distances: thresholds and changed points."""
        lod, reg_error = threshold(distance, spread, self.tolerance)
        changed = np.abs(np.nan_to_num(distance)) > lod
        return Pass(pose, points, normals, tree, distance, ref_nrm, lod, reg_error, changed, thin, spread)


def threshold(distance: np.ndarray, spread: np.ndarray,
              tolerance: float | None) -> tuple[np.ndarray, float]:
    """Per-point level of detection (or the tolerance) and the registration error.

    ``spread``: each distance's standard deviation from noise alone (:func:`distance_spread`).
    """
    reg_error = registration_error(distance, spread)
    if tolerance is not None:
        return np.full(len(distance), float(tolerance)), reg_error
    return level_of_detection(spread, reg_error), reg_error
