"""What changed between a reference (previous scan or model) and a new scan.

The paper's step 4, made trustworthy:

1. Align the scan to the reference with the registration core (or take the
   alignment given), then refine the pose on the *stable* part only, so the
   change itself cannot pull the fit: align, detect, re-align without the
   changed points, detect again.
2. Signed distances, negative inside the old surface (material removed):
   against a mesh (or a B-rep's triangulation) the point-to-surface
   distance, smoothed over each point's neighbourhood; against a scan the
   normal-directed cylinder comparison of :mod:`core.changes.m3c2`.
3. **Coverage is not change**: a scan point where the reference has no data
   gets NaN, never a label.
4. The threshold is the level of detection (:mod:`core.points.noise`) from each
   input's measured noise and the registration error, unless a tolerance
   is given; changed points are grouped into regions (:mod:`core.changes.regions`).
5. **A guess proved wrong is not a change**: against a model that says
   how well each of its faces was measured (:mod:`core.mesh.provenance`), a
   region whose points mostly differ from the old surface by no more than
   its uncertainty plus their level of detection (inferred surface: the face a reconstruction closed
   where the part stood on the table; surface seen only at a grazing
   angle) is a *refinement*: reported apart, carried into the model,
   never a region the user made.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from core.changes.m3c2 import compare_clouds
from core.changes.mesh_distance import MeshDistance, mesh_distances
from core.changes.regions import Region, area_per_point, group_regions
from core.errors import InputError
from core.mesh.provenance import uncertainty_at
from core.points.noise import (
    distance_spread,
    level_of_detection,
    neighbourhood_radius,
    plane_fit_noise,
    registration_error,
)
from core.points.sampling import bounding_diagonal, point_spacing, sample_mesh
from core.types import Geometry, PointCloud

logger = logging.getLogger(__name__)

__all__ = ["ChangeResult", "Region", "detect_changes"]

#: Points an averaging neighbourhood should hold: the cylinder radius is
#: the distance that holds this many, so noise averages by sqrt(12).
NEIGHBOURHOOD_POINTS = 12
#: Surfaces are looked for this far along the normal, as a fraction of
#: the object's size: deeper carves than that are not expected.
MAX_DEPTH_FRACTION = 0.2
#: A region's footprint must cover this many independent neighbourhoods
#: (discs of the cylinder radius): smaller clusters are what noise makes.
MIN_REGION_DISCS = 4.0
#: Components of one sign this many averaging radii apart are one region
#: when no measured unchanged surface lies between them (a slot's walls and
#: floor, parted by what no view saw).
BRIDGE_RADII = 4.0
MIN_SCAN_POINTS = 50
#: Scan points with fewer same-facing neighbours within the averaging
#: radius than the expected count over this are strays: no data.
STRAY_FRACTION = 4
#: When the stable-part refinement moves no point by more than this
#: fraction of the LoD, the second detection pass would change nothing.
REFINE_SKIP_FRACTION = 0.1
#: When the registration is ambiguous, at most this many of its poses are measured.
AMBIGUOUS_POSES = 3
#: Normals are fitted over balls of this many noise sigmas (angle error
#: about 2 sigma / (R sqrt(m)): a degree or two).
NORMAL_BALL_SIGMAS = 5.0
#: ... unless the given normals' likely scale, this many neighbours (a
#: scanner's few-pixel window, our own 16-neighbour fits), reaches as far.
NORMAL_POINTS = 32
#: Points per normal fit at most (bounds the cost at high noise).
NORMAL_MAX_POINTS = 300
#: The stable-part ICP uses at most this many scan points.
REFINE_MAX_POINTS = 10_000


@dataclass(frozen=True)
class ChangeResult:
    """Everything :func:`detect_changes` found.

    Attributes
    ----------
    transform : (4, 4) float64
        SCAN to REFERENCE, refined on the stable part.
    rmse : float
        RMS of the distances over unchanged points with data.
    fitness : float
        Fraction of scan points the reference has data for.
    level_of_detection : float
        Median threshold a distance had to pass (the tolerance when given).
    units : str or None
    noise : dict
        ``sigma_reference``, ``sigma_scan``, ``registration_error``,
        ``radius`` (averaging scale), ``tolerance_given``.
    aligned_points, aligned_normals : (n, 3) float64
        Scan points in the reference frame, in input order.
    distance : (n,) float64
        Signed, NaN where the reference has no data.
    region : (n,) int64
        Region id, -1 for unchanged or no data.
    regions : tuple of Region
    registration : object
        The registration core's result for the initial alignment (None when
        a transform was given).
    seconds : float
    refinement : (n,) int64 or None
        Refinement id per scan point, -1 for none (None when the reference
        had no provenance).
    refinements : tuple of Region
        Differences from inferred surface, ids indexing this tuple.
    """

    transform: np.ndarray
    rmse: float
    fitness: float
    level_of_detection: float
    units: str | None
    noise: dict[str, Any]
    aligned_points: np.ndarray
    aligned_normals: np.ndarray
    distance: np.ndarray
    region: np.ndarray
    regions: tuple[Region, ...]
    registration: Any = None
    seconds: float = 0.0
    reference_kind: str = field(default="cloud")
    refinement: np.ndarray | None = None
    refinements: tuple[Region, ...] = ()

    @property
    def no_data(self) -> np.ndarray:
        """(n,) bool: scan points the reference has no data for."""
        return np.isnan(self.distance)

    def to_dict(self) -> dict[str, Any]:
        """The content of ``changes.json``."""
        reg = self.registration
        counts = {"scan": len(self.distance), "no_data": int(self.no_data.sum()),
                  "changed": int((self.region >= 0).sum())}
        return {
            "transform": np.asarray(self.transform).tolist(),
            "rmse": float(self.rmse),
            "fitness": float(self.fitness),
            "level_of_detection": float(self.level_of_detection),
            "units": self.units,
            "reference_kind": self.reference_kind,
            "noise": dict(self.noise),
            "points": counts,
            "regions": [r.to_dict() for r in self.regions],
            "refinements": [r.to_dict() for r in self.refinements],
            "registration": reg.to_dict() if hasattr(reg, "to_dict") else None,
            "seconds": float(self.seconds),
        }


def detect_changes(reference: Geometry, scan: PointCloud, *, tolerance: float | None = None,
                   seed: int = 0, registration: Any = None,
                   transform: np.ndarray | None = None,
                   provenance: np.ndarray | None = None) -> ChangeResult:
    """Find material removed and added between ``reference`` and ``scan``.

    Parameters
    ----------
    reference : Geometry
        The previous scan (cloud) or model (mesh; a B-rep's ``mesh``).
    scan : PointCloud
        The new scan, in any pose.
    tolerance : float, optional
        Fixed threshold in data units, replacing the level of detection.
    seed : int
        Passed to the registration.
    registration : Registration, optional
        An alignment already computed (its ``.transform`` maps SCAN to
        REFERENCE); skips the registration core.
    transform : (4, 4) float, optional
        A known SCAN to REFERENCE pose, e.g. ground truth in tests.
    provenance : (f,) float, optional
        Per face of a mesh reference, the uncertainty of its position
        (:mod:`core.mesh.provenance`, infinite where inferred); regions that
        mostly stay within it become refinements. None: the model is exact.

    Returns
    -------
    ChangeResult

    Raises
    ------
    InputError
        Too few points, a bad tolerance, an unusable reference.
    RegistrationError
        From the registration core, when no alignment can be trusted.
    """
    started = time.perf_counter()
    if tolerance is not None and not (np.isfinite(tolerance) and tolerance > 0):
        raise InputError(f"tolerance must be a positive number, got {tolerance}")
    if len(scan) < MIN_SCAN_POINTS:
        raise InputError(f"only {len(scan)} points, change detection needs at least {MIN_SCAN_POINTS}",
                         scan.source)
    if not np.isfinite(np.asarray(scan.points, dtype=np.float64)).all():
        raise InputError("the scan has non-finite coordinates (NaN or infinity)", scan.source)
    scan_normals = outward_normals(scan)
    mesh = reference.mesh if reference.kind in ("mesh", "brep") else None
    if mesh is None and reference.cloud is None:
        raise InputError("reference holds neither a cloud nor a mesh", reference.path)
    if mesh is None:
        assert reference.cloud is not None
        ref_cloud = reference.cloud
        if len(ref_cloud) < MIN_SCAN_POINTS:
            raise InputError(f"only {len(ref_cloud)} points, too few to compare against",
                             reference.path)
        ref_points = np.asarray(ref_cloud.points, dtype=np.float64)
        if not np.isfinite(ref_points).all():
            raise InputError("the reference has non-finite coordinates (NaN or infinity)", reference.path)
        ref_normals = outward_normals(ref_cloud)
    else:
        # A dense sample of the model stands in for it in registration
        # and in the pose refinement; distances use the surface itself.
        sample = sample_mesh(mesh, count=int(min(max(len(scan), 20_000), 200_000)), seed=seed)
        ref_points, ref_normals = sample.points, sample.normals
    reference_cloud = PointCloud(points=ref_points, normals=ref_normals, source=reference.path)

    reg_result = registration
    if transform is not None:
        pose = np.asarray(transform, dtype=np.float64)
        if pose.shape != (4, 4) or not np.isfinite(pose).all():
            raise InputError(f"transform must be a finite (4, 4) matrix, got shape {pose.shape}")
    elif registration is not None:
        pose = np.asarray(registration.transform, dtype=np.float64)
    else:
        from core.registration.align import register

        moving = PointCloud(points=scan.points, normals=scan_normals, source=scan.source)
        reg_result = register(moving, reference_cloud, seed=seed)
        pose = np.asarray(reg_result.transform, dtype=np.float64)

    scan_points = np.asarray(scan.points, dtype=np.float64)
    sigma_scan = plane_fit_noise(scan_points, seed=seed)
    sigma_ref = 0.0 if mesh is not None else plane_fit_noise(ref_points, seed=seed)
    # The averaging disc holds a neighbourhood's worth of points. (Widening
    # it with the noise lowers the LoD below the scanner's local systematic
    # errors, which do not average out: large false regions at 0.5 mm.)
    count_radius = max(neighbourhood_radius(scan_points, NEIGHBOURHOOD_POINTS, seed=seed),
                       neighbourhood_radius(ref_points, NEIGHBOURHOOD_POINTS, seed=seed)
                       if mesh is None else 0.0)
    radius = count_radius
    # About how many points a disc of that radius holds (sizes the queries).
    expected = int(np.ceil(NEIGHBOURHOOD_POINTS * (radius / count_radius) ** 2)) if count_radius > 0 \
        else NEIGHBOURHOOD_POINTS
    # Normals at the noise's scale: a cylinder tilted by a noisy normal cuts
    # through the surface and its medians measure the tilt, not the change.
    scan_normals = noise_scale_normals(scan_points, scan_normals, sigma_scan, seed=seed)
    if mesh is None:
        ref_normals = noise_scale_normals(ref_points, ref_normals, sigma_ref, seed=seed)
    max_depth = MAX_DEPTH_FRACTION * bounding_diagonal(ref_points)
    ref_tree = cKDTree(ref_points) if mesh is None else None
    mesh_query = MeshDistance(mesh) if mesh is not None else None

    def measure(pose: np.ndarray) -> _Pass:
        points = scan_points @ pose[:3, :3].T + pose[:3, 3]
        normals = scan_normals @ pose[:3, :3].T
        tree = cKDTree(points)
        if mesh_query is not None:
            distance, n_ref, n_scan, ref_nrm, spread_scan = mesh_distances(
                mesh_query, points, normals, tree, radius, expected)
            spread_ref = np.zeros(len(points))
            thin = np.zeros(len(points), dtype=bool)
        else:
            cmp = compare_clouds(points, normals, ref_points, ref_normals, radius=radius,
                                 max_depth=max_depth, expected_count=expected,
                                 sigma_scan=sigma_scan, sigma_reference=sigma_ref,
                                 scan_tree=tree, reference_tree=ref_tree)
            distance, n_ref, n_scan, ref_nrm = (cmp.distance, cmp.n_reference, cmp.n_scan,
                                                cmp.reference_normals)
            spread_ref, spread_scan, thin = cmp.spread_reference, cmp.spread_scan, cmp.thin
        # A point with hardly any neighbours of its own is an outlier or a
        # stray: its distance cannot be averaged, so it is not measured.
        distance = np.where(n_scan < expected // STRAY_FRACTION, np.nan, distance)
        # M3C2 uses each cylinder's own roughness; never less than the
        # cloud-wide noise, so a lucky quiet neighbourhood is not trusted more.
        local_ref = np.fmax(np.nan_to_num(spread_ref), sigma_ref)
        local_scan = np.fmax(np.nan_to_num(spread_scan), sigma_scan)
        lod, reg_error = _threshold(distance, local_ref, n_ref, local_scan, n_scan, tolerance)
        changed = np.abs(np.nan_to_num(distance)) > lod
        return _Pass(pose, points, normals, tree, distance, ref_nrm, lod, reg_error, changed, thin)

    current = measure(pose)
    # Near-symmetric parts: the registration core reports poses that fit
    # almost equally well. The right one explains more of the object as
    # unchanged, so the pose with the fewest changed points wins.
    alternatives = getattr(reg_result, "alternatives", ()) if getattr(reg_result, "ambiguous", False) else ()
    for alt in alternatives[1:AMBIGUOUS_POSES]:
        other = measure(np.asarray(alt["transform"], dtype=np.float64))
        logger.info("ambiguous pose %s: %d changed points against %d", alt.get("candidate"),
                    int(other.changed.sum()), int(current.changed.sum()))
        if other.changed.sum() < current.changed.sum():
            current = other

    # Refine on the stable part and measure again, unless the refinement
    # moved no point by more than a small part of the LoD.
    stable = _stable(current.points, current.distance, current.changed, radius, current.tree)
    lod_median = float(np.nanmedian(current.lod)) if np.isfinite(current.lod).any() else 0.0
    kernel = max(3.0 * float(np.hypot(sigma_scan, sigma_ref)), lod_median)
    step = refine_on_stable(current.points[stable], current.normals[stable], ref_points, ref_normals,
                            max_distance=radius, kernel=kernel, seed=seed)
    moved = _largest_motion(step, current.points[stable]) if stable.any() else 0.0
    if moved >= REFINE_SKIP_FRACTION * lod_median:
        current = measure(step @ current.pose)
    pose, points, normals, tree = current.pose, current.points, current.normals, current.tree
    distance, ref_nrm, lod, reg_error, changed = (current.distance, current.ref_normals, current.lod,
                                                  current.reg_error, current.changed)

    # Distances along the scan normal (cylinders) are projected onto the
    # old surface's normal; closest-point distances already are along it.
    # Footprints carry the signed cosine so that overhangs, seen from
    # below, subtract what their top side added.
    cos_signed = np.nan_to_num(np.einsum("ij,ij->i", normals, ref_nrm), nan=1.0)
    depth = np.nan_to_num(distance) * (1.0 if mesh_query is not None else np.abs(cos_signed))
    footprint = area_per_point(points, tree=tree) * cos_signed
    labels, regions = group_regions(points, distance, changed, footprint, depth,
                                    link_radius=radius, min_area=MIN_REGION_DISCS * np.pi * radius**2,
                                    min_points=expected,
                                    reference_normals=ref_nrm, cell=2.0 * point_spacing(points),
                                    bridge_radius=BRIDGE_RADII * radius,
                                    column=mesh_query.column if mesh_query is not None else None,
                                    seeds=~current.thin)
    refinement, refinements = None, ()
    if provenance is not None and mesh is not None:
        # The old surface was known to within its uncertainty, the new
        # distance to within its LoD: only beyond both is it contradicted.
        within = np.abs(np.nan_to_num(distance)) <= uncertainty_at(mesh, provenance, points) + lod
        labels, regions, refinement, refinements = split_refinements(labels, regions, within)
    has_data = ~np.isnan(distance)
    calm = has_data & (labels < 0) & ~changed
    rmse = float(np.sqrt(np.mean(distance[calm] ** 2))) if calm.any() else float("nan")
    lod_value = float(tolerance) if tolerance is not None else float(np.nanmedian(
        np.where(has_data, lod, np.nan))) if has_data.any() else float("nan")
    noise = {"sigma_reference": sigma_ref, "sigma_scan": sigma_scan, "registration_error": reg_error,
             "radius": radius, "max_depth": max_depth, "tolerance_given": tolerance is not None}
    units = reference.meta.get("units") if reference.meta else None
    seconds = time.perf_counter() - started
    logger.info("changes: %d regions, %d refinements, LoD %.4g, %d of %d points without reference data, %.2f s",
                len(regions), len(refinements), lod_value, int((~has_data).sum()), len(distance), seconds)
    return ChangeResult(transform=pose, rmse=rmse, fitness=float(has_data.mean()),
                        level_of_detection=lod_value, units=units, noise=noise,
                        aligned_points=points, aligned_normals=normals, distance=distance,
                        region=labels, regions=regions, registration=reg_result, seconds=seconds,
                        reference_kind=reference.kind, refinement=refinement, refinements=refinements)


def split_refinements(labels: np.ndarray, regions: tuple[Region, ...], within: np.ndarray,
                      ) -> tuple[np.ndarray, tuple[Region, ...], np.ndarray, tuple[Region, ...]]:
    """Regions whose points mostly stay within the old surface's uncertainty become refinements.

    Parameters
    ----------
    labels : (n,) int
        Region id per scan point, -1 for none.
    regions : tuple of Region
    within : (n,) bool
        Each scan point's distance is within the uncertainty of its closest
        model face plus its level of detection (always for inferred faces).

    Returns
    -------
    labels : (n,) int64
        The remaining regions, renumbered from 0.
    regions : tuple of Region
    refinement : (n,) int64
        Refinement id per point, -1 for none.
    refinements : tuple of Region
    """
    labels = np.asarray(labels)
    new_labels = np.full(len(labels), -1, dtype=np.int64)
    refinement = np.full(len(labels), -1, dtype=np.int64)
    kept: list[Region] = []
    refined: list[Region] = []
    for region in regions:
        mask = labels == region.id
        # The majority decides: a carve's rim on measured surface does not
        # make a refinement a change, nor the reverse.
        to, out = (refinement, refined) if within[mask].mean() > 0.5 else (new_labels, kept)
        to[mask] = len(out)
        out.append(dataclasses.replace(region, id=len(out)))
    return new_labels, tuple(kept), refinement, tuple(refined)


@dataclass(frozen=True)
class _Pass:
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


def _threshold(distance: np.ndarray, sigma_ref: np.ndarray, n_ref: np.ndarray,
               sigma_scan: np.ndarray, n_scan: np.ndarray,
               tolerance: float | None) -> tuple[np.ndarray, float]:
    """Per-point level of detection (or the tolerance) and the registration error."""
    spread = distance_spread(sigma_ref, n_ref, sigma_scan, n_scan)
    reg_error = registration_error(distance, spread)
    if tolerance is not None:
        return np.full(len(distance), float(tolerance)), reg_error
    return level_of_detection(spread, reg_error), reg_error


def _stable(points: np.ndarray, distance: np.ndarray, changed: np.ndarray, radius: float,
            tree: cKDTree) -> np.ndarray:
    """Points with data that are neither changed nor within ``radius`` of a change."""
    stable = ~np.isnan(distance) & ~changed
    idx = np.flatnonzero(changed)
    if len(idx):
        near = tree.query_ball_point(points[idx], r=radius, workers=-1, return_sorted=False)
        touched = np.unique(np.concatenate([np.asarray(n, dtype=np.int64) for n in near]))
        stable[touched] = False
    return stable


def outward_normals(cloud: PointCloud) -> np.ndarray:
    """The cloud's unit normals, estimated and oriented outward when it has none.

    Returns
    -------
    normals : (n, 3) float64
    """
    if cloud.normals is not None and len(cloud.normals) == len(cloud):
        normals = np.asarray(cloud.normals, dtype=np.float64)
        norm = np.linalg.norm(normals, axis=1, keepdims=True)
        if np.all(np.isfinite(normals)) and np.all(norm > 0):
            return normals / norm
    from core.points.normals import estimate_normals

    return estimate_normals(np.asarray(cloud.points, dtype=np.float64), k=16)


def noise_scale_normals(points: np.ndarray, normals: np.ndarray, sigma: float, *,
                        seed: int = 0) -> np.ndarray:
    """Normals re-fitted over balls of :data:`NORMAL_BALL_SIGMAS` noise sigmas when the given ones are finer.

    A plane through the few neighbours within the point spacing tilts with
    every noisy point once the noise is comparable to the spacing (M3C2's
    normal scale is set from the roughness for the same reason). Where the
    given normals' likely scale (the ``NORMAL_POINTS``-th neighbour) already
    reaches that ball, they are kept. The ball is several spacings wide, so
    the plane is fitted at seeds a third of a ball apart and each point
    takes its nearest seed's normal.

    Parameters
    ----------
    points, normals : (n, 3) float
        ``normals`` unit and oriented outward; only their side is kept.
    sigma : float
        The cloud's noise normal to the surface.

    Returns
    -------
    normals : (n, 3) float64
    """
    ball = NORMAL_BALL_SIGMAS * float(sigma)
    n = len(points)
    if n <= NORMAL_POINTS:
        return normals
    fine = neighbourhood_radius(points, NORMAL_POINTS, seed=seed)
    if ball <= fine:
        return normals
    # A disc of `fine` holds NORMAL_POINTS points; seeds a third of a ball apart.
    seeds_wanted = int(np.clip(n * np.pi * (3.0 * fine / ball) ** 2 / NORMAL_POINTS, 1000, n))
    rng = np.random.default_rng(seed)
    seeds = np.sort(rng.choice(n, seeds_wanted, replace=False)) if seeds_wanted < n else np.arange(n)
    tree = cKDTree(points)
    fitted = np.empty((len(seeds), 3))
    for start in range(0, len(seeds), 4000):
        part = seeds[start:start + 4000]
        dist, nbr = tree.query(points[part], k=min(NORMAL_MAX_POINTS, n), distance_upper_bound=ball,
                               workers=-1)
        weight = np.isfinite(dist).astype(np.float64)
        x = points[np.where(np.isfinite(dist), nbr, 0)]
        mean = np.einsum("mk,mkj->mj", weight, x) / weight.sum(axis=1, keepdims=True)
        centred = (x - mean[:, None, :]) * weight[..., None]
        cov = np.einsum("mki,mkj->mij", centred, centred)
        fitted[start:start + len(part)] = np.linalg.eigh(cov)[1][:, :, 0]
    _, nearest = cKDTree(points[seeds]).query(points, workers=-1)
    out = fitted[nearest]
    out[np.einsum("ij,ij->i", out, normals) < 0] *= -1
    return out


def refine_on_stable(points: np.ndarray, normals: np.ndarray, ref_points: np.ndarray,
                     ref_normals: np.ndarray, *, max_distance: float, kernel: float,
                     seed: int = 0) -> np.ndarray:
    """Point-to-plane ICP of the stable scan points onto the reference.

    Parameters
    ----------
    points, normals : (n, 3) float
        Stable scan points already in the reference frame.
    ref_points, ref_normals : (m, 3) float
    max_distance : float
        Pairs farther apart are not the same surface.
    kernel : float
        Tukey width: residuals beyond it carry no weight.

    Returns
    -------
    step : (4, 4) float64
        The correction to apply after the current pose (identity when there
        are too few stable points to trust a fit).
    """
    import open3d as o3d

    if len(points) < MIN_SCAN_POINTS:
        return np.eye(4)
    if len(points) > REFINE_MAX_POINTS:
        keep = np.random.default_rng(seed).choice(len(points), REFINE_MAX_POINTS, replace=False)
        points, normals = points[keep], normals[keep]
    reg = o3d.pipelines.registration
    source = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    source.normals = o3d.utility.Vector3dVector(normals)
    target = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(ref_points))
    target.normals = o3d.utility.Vector3dVector(ref_normals)
    result = reg.registration_icp(
        source, target, float(max_distance), np.eye(4),
        reg.TransformationEstimationPointToPlane(reg.TukeyLoss(k=float(kernel))),
        reg.ICPConvergenceCriteria(relative_fitness=1e-8, relative_rmse=1e-8, max_iteration=30))
    if len(result.correspondence_set) < MIN_SCAN_POINTS:
        return np.eye(4)
    return np.asarray(result.transformation, dtype=np.float64)


def _largest_motion(step: np.ndarray, points: np.ndarray) -> float:
    """Largest displacement ``step`` (4, 4) gives any of ``points`` (n, 3)."""
    moved = points @ step[:3, :3].T + step[:3, 3] - points
    return float(np.sqrt(np.max(np.einsum("ij,ij->i", moved, moved))))
