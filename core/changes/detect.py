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
   gets NaN, never a label. Between two scans that say where their sensor
   was, **evidence, not coverage** (:mod:`core.changes.evidence`): a gap
   whose lines of sight prove material removed or added is filled, and a
   region no line of sight vouches for is dropped (no data).
4. The threshold is the level of detection (:mod:`core.points.noise`) from each
   input's measured noise and the registration error, unless a tolerance
   is given; each change's outline is then grown at a finer scale
   (:mod:`core.changes.rim`), and changed points are grouped into regions
   (:mod:`core.changes.regions`): large enough to be more than noise, or
   small but standing several levels of detection off the old surface.
5. **A guess proved wrong is not a change**: against a model that says
   how well each of its faces was measured (:mod:`core.mesh.provenance`), a
   region whose points mostly differ from the old surface by no more than
   its uncertainty plus their level of detection (inferred surface: the face a reconstruction closed
   where the part stood on the table; surface seen only at a grazing
   angle) is a *refinement*: reported apart, carried into the model,
   never a region the user made.

:func:`detect_changes` reads as those steps: :func:`_check_inputs`,
:func:`_initial_pose`, :func:`_scales`, :func:`_comparison` (whose
:meth:`Comparison.measure` is one detection in one pose),
:func:`_least_changed_pose`, :func:`_refined`, :func:`_sharpened`, :func:`_sight_evidence`,
:func:`_group` and :func:`_result`, each handing the next a frozen dataclass.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from scipy.spatial import cKDTree

from core.changes.evidence import FRONT_SIGMAS, Evidence, between_scans
from core.changes.measure import NEIGHBOURHOOD_POINTS, Comparison, Pass, Scales
from core.changes.mesh_distance import MeshDistance
from core.changes.normals import noise_scale_normals, outward_normals
from core.changes.refine import largest_motion, refine_on_stable, stable_points
from core.changes.refinements import split_refinements
from core.changes.regions import Region, area_per_point, group_regions
from core.changes.result import ChangeResult, NoiseFigures
from core.changes.rim import plane_distances, sharpen_outline
from core.changes.strays import STRAY_SIGMAS, join_strays
from core.changes.witness import EarlierScan
from core.errors import InputError
from core.mesh.provenance import uncertainty_seen
from core.points.noise import (
    neighbourhood_radius,
    plane_fit_noise,
)
from core.points.sampling import bounding_diagonal, point_spacing, sample_mesh
from core.registration.align import AMBIGUOUS_RATIO, register
from core.registration.result import Alternative, Registration
from core.types import Geometry, PointCloud

if TYPE_CHECKING:
    import trimesh  # a scan-to-scan diff never loads it (~0.9 s of imports)

logger = logging.getLogger(__name__)

__all__ = ["ChangeResult", "Region", "detect_changes"]

#: Surfaces are looked for this far along the normal, as a fraction of
#: the object's size: deeper carves than that are not expected.
MAX_DEPTH_FRACTION = 0.2
#: A region's footprint must cover this many independent neighbourhoods
#: (discs of the cylinder radius): smaller clusters are what noise makes.
MIN_REGION_DISCS = 4.0
#: ... unless its points stand this many levels of detection off the old
#: surface: the averaged distance's noise is about half the LoD, so noise
#: does not reach six of its standard deviations; a carve does.
STRONG_LODS = 3.0
#: A point whose new normal is turned further than this (cosine) from the
#: old surface's faces back at it: an overhang's underside. Sideways (a
#: boss's or a handle's upright wall) is neither way: its sign is noise.
UNDERSIDE_COS = 0.5
#: A region made of strong points needs only this many discs (one full
#: averaging neighbourhood and its rim).
MIN_STRONG_DISCS = 1.5
#: Components of one sign this many averaging radii apart are one region
#: when no measured unchanged surface lies between them (a slot's walls and
#: floor, parted by what no view saw).
BRIDGE_RADII = 4.0
MIN_SCAN_POINTS = 50
#: When the stable-part refinement moves no point by more than this
#: fraction of the LoD, the second detection pass would change nothing.
REFINE_SKIP_FRACTION = 0.1
#: When the registration is ambiguous, at most this many of its poses are
#: measured: a turned part's winner, its rival turn, the rival end over
#: end (core.registration.spin) and one more.
AMBIGUOUS_POSES = 4
#: Another of the registration's poses is taken only when it contradicts the
#: reference less than this share of what the registration's pose does: a
#: few per cent is noise (unchanged pair 914075388 scan to scan, counted in
#: changed points then, 1,300 against 1,355, took the wrong flip and four
#: false regions), while a near-symmetric part's wrong pose is wrong by
#: several times (4,029 against 413).
CLEARLY_FEWER = 0.9
#: A point's say in judging a pose is its distance past the LoD, up to this
#: many LoDs: beyond that it is as likely the measurement's artefact as the
#: pose's fault (a scan-to-scan cylinder inside a bore reaching the far wall).
#: Uncapped, 162 such points of an unchanged turned part in its true pose
#: (2,679 of its 2,937) outweighed the 414 region points a turn of 111°
#: made, whose distances were mostly unmeasured before the lines of sight
#: filled them in (423551228: 4 false regions, 1,778 mm3).
EXCESS_CAP_LODS = 5.0
#: Against a scan, poses are judged on every this-many-th point...
JUDGE_STRIDE = 4
#: ...when that leaves at least this many.
MIN_JUDGED = 5_000
#: A rival pose from another target (:func:`core.registration.result.with_rival`)
#: is taken only when it leaves at most this share of the changed points.
RIVAL_SHARE = 0.5
#: ...and so is a pose whose lines of sight (the registration's
#: ``seen_through`` share) contradict the reference at least this many times
#: as much as the registration's pose, and by this share of the points: a
#: chamfered block 90 x 63 x 24 with a ball carve, scan to scan, was put in a
#: half turn whose distances past the LoD were 81 against the true pose's
#: 105, while the lines of sight put 0.32 % of its points where the other
#: scan looked through against 0.016 % (four false regions).
SEEN_THROUGH_FACTOR = 2.0
SEEN_THROUGH_MIN_SHARE = 0.002


def detect_changes(reference: Geometry, scan: PointCloud, *, tolerance: float | None = None,
                   seed: int = 0, registration: Registration | None = None,
                   transform: np.ndarray | None = None,
                   provenance: np.ndarray | None = None,
                   witness: EarlierScan | None = None) -> ChangeResult:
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
    witness : EarlierScan, optional
        With ``provenance``: the scan the model was last measured from
        (:mod:`core.changes.witness`). An addition standing where it saw
        empty space (its lines of sight, below its table) is a change even
        on inferred surface: it is regrouped out of its refinement.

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
    inputs = _check_inputs(reference, scan, seed)
    pose, reg_result = _initial_pose(inputs, scan, seed, registration, transform)
    comparison = _comparison(inputs, _scales(inputs, seed), tolerance, seed)
    current, reg_result = _least_changed_pose(comparison, comparison.measure(pose), reg_result, provenance,
                                              scan.sensor_positions())
    current = _refined(comparison, current, seed)
    current = _sharpened(comparison, current)
    evidence = _sight_evidence(reference, scan, comparison, current)
    if evidence is not None:
        current = _with_evidence(current, evidence)
    if comparison.mesh_query is not None:
        # Only against a model: its surface is everywhere, so a stray's own distance is to
        # what stood there. An old scan has holes of its own (the face it never saw), and a
        # chain of strays walked into one: 7,000 points of unseen surface joined a file
        # stroke of 200 and sank it. Between scans the lines of sight fill such gaps.
        current = _strays_joined(comparison, current)
    grouping = _group(comparison, current, provenance, evidence, _sensors_in_reference(scan, current.pose),
                      witness)
    if evidence is not None:
        labels, regions = evidence.keep(grouping.labels, grouping.regions)
        grouping = dataclasses.replace(grouping, labels=labels, regions=regions)
    return _result(reference, comparison, current, grouping, reg_result, started)


@dataclass(frozen=True)
class _Inputs:
    """The checked inputs as points with outward unit normals (arrays float64).

    ``mesh`` is the reference surface when it is a model (a B-rep's
    triangulation); its dense sample then stands in for it as
    ``ref_points``, ``ref_normals`` in registration and the pose refinement.
    """

    scan_points: np.ndarray  # (n, 3)
    scan_normals: np.ndarray  # (n, 3)
    ref_points: np.ndarray  # (m, 3)
    ref_normals: np.ndarray  # (m, 3)
    mesh: trimesh.Trimesh | None
    reference_cloud: PointCloud


def _check_inputs(reference: Geometry, scan: PointCloud, seed: int) -> _Inputs:
    """Refuse unusable inputs (:class:`InputError`); the reference as points and normals."""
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
    if mesh is not None:
        # face_id marks a sample of a surface (registration does not ask whether it is scatter).
        fields: Mapping[str, np.ndarray] = {"face_id": sample.face_index}
    else:
        fields = reference.cloud.fields if reference.cloud is not None else {}
    return _Inputs(scan_points=np.asarray(scan.points, dtype=np.float64), scan_normals=scan_normals,
                   ref_points=ref_points, ref_normals=ref_normals, mesh=mesh,
                   reference_cloud=PointCloud(points=ref_points, normals=ref_normals, fields=fields,
                                              source=reference.path))


def _initial_pose(inputs: _Inputs, scan: PointCloud, seed: int, registration: Registration | None,
                  transform: np.ndarray | None) -> tuple[np.ndarray, Registration | None]:
    """SCAN to REFERENCE as given, or from the registration core; and the registration behind it."""
    if transform is not None:
        pose = np.asarray(transform, dtype=np.float64)
        if pose.shape != (4, 4) or not np.isfinite(pose).all():
            raise InputError(f"transform must be a finite (4, 4) matrix, got shape {pose.shape}")
        return pose, registration
    if registration is not None:
        return np.asarray(registration.transform, dtype=np.float64), registration
    # The fields go along: sensor positions let registration tell a
    # near-symmetric part's flip by its lines of sight.
    moving = PointCloud(points=scan.points, normals=inputs.scan_normals, fields=scan.fields,
                        source=scan.source)
    reg_result = register(moving, inputs.reference_cloud, seed=seed)
    return np.asarray(reg_result.transform, dtype=np.float64), reg_result


def _scales(inputs: _Inputs, seed: int) -> Scales:
    """Noise from plane fits; the averaging disc holds a neighbourhood's worth of points.

    (Widening the disc with the noise lowers the LoD below the scanner's
    local systematic errors, which do not average out: large false regions
    at 0.5 mm.)
    """
    model = inputs.mesh is not None
    radius = max(neighbourhood_radius(inputs.scan_points, NEIGHBOURHOOD_POINTS, seed=seed),
                 0.0 if model else neighbourhood_radius(inputs.ref_points, NEIGHBOURHOOD_POINTS,
                                                         seed=seed))
    return Scales(sigma_scan=plane_fit_noise(inputs.scan_points, seed=seed),
                  sigma_ref=0.0 if model else plane_fit_noise(inputs.ref_points, seed=seed),
                  radius=radius,
                  max_depth=MAX_DEPTH_FRACTION * bounding_diagonal(inputs.ref_points))


def _comparison(inputs: _Inputs, scales: Scales, tolerance: float | None, seed: int) -> Comparison:
    """The inputs ready to measure, their normals re-fitted at the noise's scale.

    A cylinder tilted by a noisy normal cuts through the surface and its
    medians measure the tilt, not the change; a model's normals are exact.
    """
    mesh = inputs.mesh
    ref_normals = inputs.ref_normals
    if mesh is None:
        ref_normals = noise_scale_normals(inputs.ref_points, ref_normals, scales.sigma_ref, seed=seed)
    return Comparison(
        scan_points=inputs.scan_points,
        scan_normals=noise_scale_normals(inputs.scan_points, inputs.scan_normals, scales.sigma_scan,
                                         seed=seed),
        ref_points=inputs.ref_points, ref_normals=ref_normals, scales=scales, tolerance=tolerance,
        mesh_query=MeshDistance(mesh) if mesh is not None else None,
        ref_tree=cKDTree(inputs.ref_points) if mesh is None else None,
        mesh=mesh)


def _least_changed_pose(comparison: Comparison, current: Pass, reg_result: Registration | None,
                        provenance: np.ndarray | None = None, sensors: np.ndarray | None = None,
                        ) -> tuple[Pass, Registration | None]:
    """Near-symmetric parts: the registration core reports poses that fit
    almost equally well. The right one explains more of the object as
    unchanged, so the pose that contradicts the reference least wins.
    Against a scan the poses are judged on every
    :data:`JUDGE_STRIDE`-th point (the cylinder comparison is the cost);
    the chosen one, if not the registration's, is then measured whole.

    Against a model that knows where it was only inferred, only changes
    of its measured surface count: a wrong pose that lays the scan's
    newly seen surface onto measured surface and its measured surface
    into the guessed underside would otherwise win by hiding differences
    in the guess.

    Returns the pass in the chosen pose, and the registration saying so
    (its transform, candidate and reason those of the chosen pose).
    """
    if reg_result is None:
        return current, reg_result
    mesh = comparison.mesh
    measured = provenance is not None and mesh is not None and not np.isfinite(provenance).all()
    scene = None if comparison.mesh_query is None else comparison.mesh_query.scene  # the model's, built once
    # A rival from another target (core.registration.result.with_rival) is
    # judged even when the registration itself was sure of its pose. Other
    # poses only when they fit about as well as the winner and the lines of
    # sight did not rule them out: a pose that lays half the scan where the
    # reference has no surface contradicts little of it (a block's quarter
    # turn, scan to scan, 0.42 against the winner's 0.65, half its points
    # without data, was taken and made a 90,000 mm3 "addition").
    alternatives = reg_result.alternatives
    best_score = float(alternatives[0]["score"]) if alternatives else 0.0
    others = [alt for alt in alternatives[1:]
              if alt.get("rival", False) or alt.get("sighted", False)
              or (not alt["contradicted"] and float(alt["score"]) >= AMBIGUOUS_RATIO * best_score)]
    # A turn the lines of sight offered (core.registration.turn_evidence) is
    # judged before runners-up that merely fit as well.
    others = sorted(others, key=lambda alt: not alt.get("sighted", False))[:AMBIGUOUS_POSES - 1]
    if not (reg_result.ambiguous or any(alt.get("rival", False) or alt.get("sighted", False) for alt in others)):
        return current, reg_result

    # What a pose contradicts: the distances' excess over one LoD for every
    # pose, the best-fitting pose's, summed. A count of points past each
    # pose's own LoD misled twice: that LoD grows with the pose's misfit
    # (the registration error is in it), so a wrong pose, off everywhere,
    # counted few (a flanged shaft a quarter turn off, against its
    # reconstruction, 1,164 points against the true pose's 3,475); and one
    # point in twenty of an unchanged surface passes the LoD, noise that
    # drowned a small mark telling two halves apart (a shaft whose cross
    # holes repeat under half a turn: the true pose 2,248 points, the half
    # turn 1,816). Counting only points well past the LoD lost the other
    # way: at 0.5 mm noise a smooth blob upside down is off by a millimetre
    # or two everywhere, under three LoDs. The excess weighs each point by
    # how far past the LoD it lies: noise adds little, a mark its depth.
    n = len(current.points)
    judged = (np.arange(0, n, JUDGE_STRIDE) if comparison.mesh_query is None and n >= JUDGE_STRIDE * MIN_JUDGED
              else np.arange(n))
    sample = None if len(judged) == n else judged
    passes = [(None, current), *[(alt, comparison.measure(np.asarray(alt["transform"], dtype=np.float64),
                                                          only=sample)) for alt in others]]
    lods = [float(np.nanmedian(p.lod[judged])) for _, p in passes if np.isfinite(p.lod[judged]).any()]
    level = min(lods) if lods else 0.0

    def contradicted(candidate: Pass) -> float:
        excess = np.zeros(n)
        excess[judged] = np.clip(np.abs(np.nan_to_num(candidate.distance[judged])) - level, 0.0,
                                 EXCESS_CAP_LODS * level)
        if measured:
            assert mesh is not None and provenance is not None
            at = np.flatnonzero(excess > 0.0)
            seen_from = None if sensors is None else _moved(sensors[at], candidate.pose)
            excess[at[~np.isfinite(uncertainty_seen(mesh, provenance, candidate.points[at],
                                                    candidate.distance[at], seen_from,
                                                    scene=scene))]] = 0.0
        return float(excess.sum())

    count = first = contradicted(current)
    sighted_winner = bool(alternatives and alternatives[0].get("sighted", False))
    winner_seen = alternatives[0].get("seen_through") if alternatives else None

    def seen_more(alt: Alternative) -> bool:
        """The lines of sight contradict ``alt`` clearly more than the registration's pose."""
        theirs = alt.get("seen_through")
        return (winner_seen is not None and theirs is not None
                and theirs >= SEEN_THROUGH_FACTOR * winner_seen and theirs - winner_seen >= SEEN_THROUGH_MIN_SHARE)

    chosen = None
    for alt, other in passes[1:]:
        assert alt is not None
        other_count = contradicted(other)
        logger.info("other pose %s: %.1f of distance past the LoD%s against %.1f", alt.get("candidate"),
                    other_count, " on measured surface" if measured else "", count)
        # A rival registered on a guess must be clearly better: on a turned
        # part the whole model's pose, turned about the axis, hides some of
        # the carve in the guessed underside (2199 changed points against
        # the true pose's 2702); a part turned over, registered on its
        # measured top, is wrong by thousands (801 against 3989).
        # A pose the registration's features turned away from likewise.
        # And a winner the lines of sight chose over the other turns of a
        # turned part (core.registration.turn_evidence): distances scan to
        # scan cannot see a hole's mouth laid on surface the other scan never
        # saw, which is what they ruled out. And a pose the lines of sight
        # contradict clearly more (SEEN_THROUGH_FACTOR).
        clearly = alt.get("rival", False) or alt.get("overruled", False) or sighted_winner or seen_more(alt)
        needed = count * (RIVAL_SHARE if clearly else CLEARLY_FEWER)
        if other_count < needed:
            current, count, chosen = other, other_count, alt
    if chosen is None:
        return current, reg_result
    if sample is not None:
        current = comparison.measure(current.pose)
    where = " of measured surface" if measured else ""
    reason = (f"{chosen['candidate']} leaves {count:.4g} of distance past the LoD{where}, "
              f"{reg_result.candidate} {first:.4g} ({reg_result.reason})")
    logger.info("pose %s chosen: %s", chosen["candidate"], reason)
    return current, dataclasses.replace(
        reg_result, transform=np.asarray(chosen["transform"], dtype=np.float64),
        candidate=chosen["candidate"], fitness=chosen["fitness"], rmse=chosen["rmse"],
        decided_by="changes", reason=reason)


def _refined(comparison: Comparison, current: Pass, seed: int) -> Pass:
    """Refine on the stable part and measure again, unless the refinement
    moved no point by more than a small part of the LoD."""
    s = comparison.scales
    stable = stable_points(current.points, current.distance, current.changed, s.radius, current.tree)
    lod_median = current.lod_median
    kernel = max(3.0 * float(np.hypot(s.sigma_scan, s.sigma_ref)), lod_median)
    step = refine_on_stable(current.points[stable], current.normals[stable], comparison.ref_points,
                            comparison.ref_normals, max_distance=s.radius, kernel=kernel, seed=seed)
    moved = largest_motion(step, current.points[stable]) if stable.any() else 0.0
    if moved >= REFINE_SKIP_FRACTION * lod_median:
        return comparison.moved(current, step)
    return current


def _raw(comparison: Comparison, current: Pass) -> Callable[[np.ndarray], np.ndarray]:
    """``raw(indices)``: those points' own signed distances, not averaged (NaN: none).

    Against a model to the closest face; against a scan to the nearest
    reference point facing the same way.
    """
    s = comparison.scales
    points, normals = current.points, current.normals
    mesh_query, ref_tree = comparison.mesh_query, comparison.ref_tree

    def raw(indices: np.ndarray) -> np.ndarray:
        if mesh_query is not None:
            distance, _, beyond = mesh_query.signed(points[indices])
            return np.where(beyond, np.nan, distance)
        assert ref_tree is not None
        return plane_distances(points[indices], normals[indices], comparison.ref_points,
                               comparison.ref_normals, ref_tree, s.max_depth)

    return raw


def _sharpened(comparison: Comparison, current: Pass) -> Pass:
    """``current`` with each change's outline decided at a finer scale (:mod:`core.changes.rim`)."""
    s = comparison.scales
    changed = sharpen_outline(current.tree, current.normals, _raw(comparison, current), current.distance,
                              current.changed, current.lod, s.radius, NEIGHBOURHOOD_POINTS)
    return dataclasses.replace(current, changed=changed)


def _strays_joined(comparison: Comparison, current: Pass) -> Pass:
    """``current`` with the sparse points deep in a change joined to it (:mod:`core.changes.strays`)."""
    s = comparison.scales
    floor = current.lod_median + STRAY_SIGMAS * float(np.hypot(s.sigma_scan, s.sigma_ref)) + current.reg_error
    # Against a model only (see detect_changes): a stray's own distance is to its
    # closest face, whose normal ``ref_normals`` holds already.
    distance, changed, links = join_strays(current.tree, current.distance, current.changed,
                                           _raw(comparison, current), radius=s.radius, floor=floor)
    joined = np.flatnonzero(changed & ~current.changed)
    # A stray extends a change, never makes one: it counts towards no region's minimums.
    thin = current.thin.copy()
    thin[joined] = True
    return dataclasses.replace(current, distance=distance, changed=changed, thin=thin, links=links)


def _sight_evidence(reference: Geometry, scan: PointCloud, comparison: Comparison,
                    current: Pass) -> Evidence | None:
    """Lines-of-sight evidence when both are scans with sensor positions (:mod:`core.changes.evidence`)."""
    if reference.cloud is None or comparison.mesh_query is not None:
        return None
    s = comparison.scales
    return between_scans(reference.cloud, scan, current.pose, current.points, current.normals,
                         comparison.ref_normals, current.distance, current.changed, radius=s.radius,
                         max_depth=s.max_depth, sigma_scan=s.sigma_scan, sigma_reference=s.sigma_ref,
                         level=current.lod_median,
                         tree=current.tree, reference_tree=comparison.ref_tree,
                         scan_offset=comparison.scan_surface[0],
                         reference_offset=comparison.reference_surface[0])


def _with_evidence(current: Pass, evidence: Evidence) -> Pass:
    """``current`` with the gaps the lines of sight prove changed filled in."""
    distance, changed, ref_normals = evidence.merge(current.distance, current.changed, current.ref_normals,
                                                    current.normals)
    return dataclasses.replace(current, distance=distance, changed=changed, ref_normals=ref_normals)


@dataclass(frozen=True)
class _Grouping:
    """Regions and refinements (per scan point ids, -1 for none)."""

    labels: np.ndarray
    regions: tuple[Region, ...]
    refinement: np.ndarray | None
    refinements: tuple[Region, ...]


def _group(comparison: Comparison, current: Pass, provenance: np.ndarray | None,
           evidence: Evidence | None = None, sensors: np.ndarray | None = None,
           witness: EarlierScan | None = None) -> _Grouping:
    """Changed points grouped into regions; those within a model's uncertainty become refinements.

    ``sensors`` ``(n, 3)``: where each point was seen from, in the
    reference's frame (None: unknown); a point inside the old model is then
    judged by the face its line of sight left the model through.
    """
    radius = comparison.scales.radius
    mesh_query = comparison.mesh_query
    points, distance = current.points, current.distance
    # Distances along the scan normal (cylinders) are projected onto the
    # old surface's normal; closest-point distances already are along it.
    # Footprints carry the signed cosine so that overhangs, seen from
    # below, subtract what their top side added.
    cos_signed = np.nan_to_num(np.einsum("ij,ij->i", current.normals, current.ref_normals), nan=1.0)
    depth = np.nan_to_num(distance) * (1.0 if mesh_query is not None else np.abs(cos_signed))
    area = area_per_point(points, tree=current.tree)
    footprint = area * cos_signed
    # A change's own surface where the lines of sight prove it: a handle's
    # rod stands across the old surface, its footprint a thin strip; so does
    # a pocket's wall, seen as a sparse line of points 4 mm deep that the
    # floor's region did not reach (a removal's floor faces as the old
    # surface did: its footprint is its area already).
    signed = np.nan_to_num(distance)
    proven = None if evidence is None else np.where((evidence.added & (signed > 0))
                                                    | (evidence.removed & (signed < 0)), area, 0.0)
    cell = 2.0 * point_spacing(points)

    def grouped(changed: np.ndarray) -> tuple[np.ndarray, tuple[Region, ...]]:
        return group_regions(points, distance, changed, footprint, depth,
                             link_radius=radius, min_area=MIN_REGION_DISCS * np.pi * radius**2,
                             min_points=NEIGHBOURHOOD_POINTS,
                             reference_normals=current.ref_normals,
                             cell=cell, bridge_radius=BRIDGE_RADII * radius,
                             column=mesh_query.column if mesh_query is not None else None,
                             seeds=~current.thin,
                             strong=np.abs(np.nan_to_num(distance)) > STRONG_LODS * current.lod,
                             min_strong_area=MIN_STRONG_DISCS * np.pi * radius**2,
                             facing_back=cos_signed < -UNDERSIDE_COS, proven_area=proven,
                             links=current.links)

    mesh = comparison.mesh
    if provenance is None or mesh is None:
        return _Grouping(*grouped(current.changed), None, ())
    # The old surface was known to within its uncertainty, the new
    # distance to within its LoD: only beyond both is it contradicted.
    scene = None if mesh_query is None else mesh_query.scene  # the model's, built once
    within = np.abs(np.nan_to_num(distance)) <= uncertainty_seen(mesh, provenance, points, distance,
                                                                 sensors, scene=scene) + current.lod
    labels, regions = grouped(current.changed)
    labels, regions, refinement, refinements = split_refinements(labels, regions, within)
    if witness is None or not any(r.kind == "added" for r in refinements):
        return _Grouping(labels, regions, refinement, refinements)
    # New surface standing clearly proud of guessed surface where the earlier
    # scan saw empty space was put there since: within an added refinement it
    # is regrouped as a change of its own, and the rest, first-seen surface
    # joined to it (the rest of a base a block was glued on), as refinements.
    open_ = np.isin(refinement, [r.id for r in refinements if r.kind == "added"])
    proud = np.flatnonzero(open_ & (signed > radius + current.lod))
    emptied = np.zeros(len(points), dtype=bool)
    if len(proud):
        emptied[proud] = witness.empty_at(points[proud], margin=radius,
                                          noise=FRONT_SIGMAS * comparison.scales.sigma_scan)
    added_labels, added = grouped(emptied)
    if not added:
        return _Grouping(labels, regions, refinement, refinements)
    taken = added_labels >= 0
    rest_labels, rest = grouped(open_ & ~taken)
    labels = labels.copy()
    labels[taken] = added_labels[taken] + len(regions)
    regions = (*regions, *(dataclasses.replace(r, id=r.id + len(regions)) for r in added))
    kept = [r for r in refinements if r.kind != "added"]
    renumber = np.full(len(refinements) + 1, -1, dtype=np.int64)  # the last entry: no refinement
    renumber[np.array([r.id for r in kept], dtype=np.int64)] = np.arange(len(kept))
    refinement = renumber[np.where(refinement >= 0, refinement, -1)]
    refinement[rest_labels >= 0] = rest_labels[rest_labels >= 0] + len(kept)
    refinements = (*(dataclasses.replace(r, id=int(renumber[r.id])) for r in kept),
                   *(dataclasses.replace(r, id=r.id + len(kept)) for r in rest))
    logger.info("%d addition(s) where the earlier scan saw empty space: changes, not refinements",
                len(added))
    return _Grouping(labels, regions, refinement, refinements)


def _sensors_in_reference(scan: PointCloud, pose: np.ndarray) -> np.ndarray | None:
    """``(n, 3)`` the scan's sensor positions moved by ``pose`` (SCAN to REFERENCE), or None."""
    sensors = scan.sensor_positions()
    return None if sensors is None else _moved(sensors, pose)


def _moved(points: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """``(n, 3)`` points under a ``(4, 4)`` pose."""
    return points @ pose[:3, :3].T + pose[:3, 3]


def _result(reference: Geometry, comparison: Comparison, current: Pass, grouping: _Grouping,
            reg_result: Registration | None, started: float) -> ChangeResult:
    """The figures of the final pass and its grouping, logged once."""
    s, tolerance, distance = comparison.scales, comparison.tolerance, current.distance
    has_data = ~np.isnan(distance)
    calm = has_data & (grouping.labels < 0) & ~current.changed
    rmse = float(np.sqrt(np.mean(distance[calm] ** 2))) if calm.any() else float("nan")
    if tolerance is not None:
        lod_value = float(tolerance)
    elif has_data.any():
        lod_value = float(np.nanmedian(np.where(has_data, current.lod, np.nan)))
    else:
        lod_value = float("nan")
    noise: NoiseFigures = {"sigma_reference": s.sigma_ref, "sigma_scan": s.sigma_scan,
                           "registration_error": current.reg_error, "radius": s.radius,
                           "max_depth": s.max_depth, "tolerance_given": tolerance is not None}
    units = reference.meta.get("units") if reference.meta else None
    seconds = time.perf_counter() - started
    logger.info("changes: %d regions, %d refinements, LoD %.4g, %d of %d points without reference data, %.2f s",
                len(grouping.regions), len(grouping.refinements), lod_value, int((~has_data).sum()),
                len(distance), seconds)
    return ChangeResult(transform=current.pose, rmse=rmse, fitness=float(has_data.mean()),
                        level_of_detection=lod_value, units=units, noise=noise,
                        aligned_points=current.points, aligned_normals=current.normals,
                        distance=distance, region=grouping.labels, regions=grouping.regions,
                        registration=reg_result, seconds=seconds, reference_kind=reference.kind,
                        refinement=grouping.refinement, refinements=grouping.refinements)
