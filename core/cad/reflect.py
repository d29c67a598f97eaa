"""The measured change carried into a B-rep as face offsets (the paper's step 5, CAD).

1. Detect changes against the model's triangulation (:mod:`core.changes.detect`:
   registration, stable-part refinement, level of detection, regions).
2. Assign every scan point to its closest compatible face with the exact
   point-to-face distance (:mod:`core.cad.assign`).
3. Per face, a robust peak of the signed distances (:mod:`core.cad.peak`).
   A face whose points agree on one value beyond the level of detection
   moved by it; planes move along their normal, cylinders, cones and
   spheres change radius (:mod:`core.cad.offset`), the rest stays.
4. Changed regions the offsets do not explain (a new face, a free-form
   carve) are listed as such, with where they are; the mesh path can carry
   them, this one does not force them into an offset.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from core.cad.assign import FaceAssignment, assign_to_faces
from core.cad.consensus import Consensus, find_consensus
from core.cad.faces import FaceInfo, describe_faces
from core.cad.figures import write_face_histogram
from core.cad.offset import offset_faces
from core.cad.peak import WINDOW_SIGMAS, Peak, robust_peak
from core.cad.step import bounding_diagonal_mm, write_step
from core.cad.step_attributes import StepAttributes
from core.changes.detect import ChangeResult, detect_changes
from core.errors import InputError, ReflectionError
from core.types import Geometry, PointCloud

logger = logging.getLogger(__name__)

#: Share of a face's points that must agree on one offset for the face to move.
MIN_SUPPORT = 0.6
#: Fewest points a face needs before its histogram means anything.
MIN_FACE_POINTS = 30
#: Share of a face's points that must be changed (and not one offset) for
#: the face to count as partly changed; fewer are edge effects, and any
#: real change among them still shows in the unexplained regions.
PARTLY_CHANGED_SHARE = 0.1
#: A face needs this share of the typical face's points per area to be judged.
MIN_COVERAGE = 0.2
#: Share of a changed region the accepted offsets must account for.
MIN_EXPLAINED = 0.5
#: How far from every face a point may be and still be assigned, as a share
#: of the part's size (deeper changes are not face offsets).
MAX_DISTANCE_FRACTION = 0.15
#: Surface types whose offset the solid can take.
OFFSETTABLE = ("plane", "cylinder", "cone", "sphere")


@dataclass
class CadReflection:
    """The updated B-rep and what was done to it.

    Attributes
    ----------
    shape : OCP TopoDS_Shape
        The model with the explained offsets applied (the input shape when
        nothing could be explained).
    report : dict
        JSON-ready: ``faces`` (per face: type, status, parameters before and
        after, offset, points used, peak confidence...), ``unexplained``
        (changed regions not accounted for), ``valid``, ``changes``.
    face_distances : dict of int to (m,) float64
        Signed distances of each affected face's points, for the histograms.
    histograms : list of Path
        PNGs written by :meth:`write`.
    """

    shape: Any
    report: dict[str, Any]
    face_distances: dict[int, np.ndarray] = field(default_factory=dict)
    histograms: list[Path] = field(default_factory=list)
    #: The model's product name, unit, colour and layers, written with the shape.
    attributes: StepAttributes | None = None

    def write(self, output_step_path: str | Path) -> Path:
        """Write the STEP and, beside it, one histogram PNG per affected face."""
        out = write_step(output_step_path, self.shape, self.attributes)
        paths: list[Path] = []
        faces = {f["face_id"]: f for f in self.report["faces"]}
        for face_id, distance in sorted(self.face_distances.items()):
            entry = faces[face_id]
            png = out.with_name(f"{out.stem}.face{face_id}-{entry['type']}.png")
            offset = entry.get("offset_mm") if entry["status"] == "offset" else None
            title = (f"face {face_id} ({entry['type']}): {entry['status']}, "
                     f"{entry.get('points_on_face', 0)} points{_change_text(entry)}")
            paths.append(write_face_histogram(png, distance, title=title, offset_mm=offset,
                                              spread_mm=entry.get("spread_mm") or 0.1))
        self.histograms = paths
        self.report["histograms"] = [str(p) for p in paths]
        self.report["output"] = str(out)
        return out


def reflect_step(model: Geometry, scan: PointCloud, *, seed: int = 0, tolerance: float | None = None,
                 transform: np.ndarray | None = None,
                 changes: ChangeResult | None = None) -> CadReflection:
    """Carry the change a scan shows into the B-rep ``model`` as face offsets.

    Parameters
    ----------
    model : Geometry
        A STEP model (``kind == "brep"``, from :func:`core.cad.step.read_step_geometry`).
    scan : PointCloud
        The scan of the changed part, in any pose, mm.
    seed : int
        For the registration and the change detector.
    tolerance : float, optional
        Fixed change threshold (mm) instead of the measured level of detection.
    transform : (4, 4) float, optional
        A known SCAN to MODEL pose (skips registration; tests, repeat runs).
    changes : ChangeResult, optional
        A change detection already run against ``model``.

    Returns
    -------
    CadReflection

    Raises
    ------
    InputError
        The model is not a B-rep.
    RegistrationError
        From the registration core.
    """
    if model.kind != "brep":
        raise InputError(f"is a {model.kind}, not a STEP model; CAD reflection needs a B-rep", model.path)
    if changes is None:
        changes = detect_changes(model, scan, tolerance=tolerance, seed=seed, transform=transform)
    shape = model.brep
    infos = describe_faces(shape)
    size_mm = bounding_diagonal_mm(shape)
    settled = _settle_pose(model, scan, changes, infos, size_mm, tolerance=tolerance, seed=seed)
    changes, assignment, consensus, correction = (settled.changes, settled.assignment, settled.consensus,
                                                  settled.consensus.transform)
    lod, bandwidth, sigma, redetected = settled.lod, settled.bandwidth, settled.sigma, settled.redetected
    faces = _judge_faces(infos, assignment, np.asarray(changes.region) >= 0, lod, bandwidth)
    entries, distances, peaks, offsets = faces.entries, faces.distances, faces.peaks, faces.offsets
    new_shape, failures = _apply(shape, offsets, entries)
    leftovers = unexplained_regions(changes, assignment, {f: peaks[f] for f in offsets if f not in failures})
    report = {
        "units": "mm",
        "faces": entries,
        "offsets": {str(f): v for f, v in offsets.items() if f not in failures},
        "unexplained": leftovers,
        "valid": _is_valid(new_shape),
        "level_of_detection_mm": lod,
        "noise_sigma_mm": sigma,
        "transform": (correction @ np.asarray(changes.transform)).tolist(),
        "consensus": {"moved": {str(f): v for f, v in consensus.moved.items()}, "hypotheses": consensus.tried,
                      "detected_again": redetected,
                      "pose_correction_mm": float(np.linalg.norm(correction[:3, 3])),
                      "pose_correction_deg": _angle_deg(correction)},
        "changes": {"transform": np.asarray(changes.transform).tolist(), "rmse": float(changes.rmse),
                    "fitness": float(changes.fitness), "regions": len(changes.regions)},
    }
    logger.info("CAD reflection: %d faces offset %s, %d unexplained regions",
                len(report["offsets"]), report["offsets"], len(leftovers))
    return CadReflection(shape=new_shape, report=report, face_distances=distances,
                         attributes=model.meta.get("step_attributes"))


@dataclass(frozen=True)
class _Settled:
    """The alignment the faces are judged under (see :func:`_settle_pose`)."""

    changes: ChangeResult
    assignment: FaceAssignment
    consensus: Consensus
    redetected: bool
    lod: float
    bandwidth: float
    sigma: float


def _settle_pose(model: Geometry, scan: PointCloud, changes: ChangeResult, infos: list[FaceInfo],
                 size_mm: float, *, tolerance: float | None, seed: int) -> _Settled:
    """Assign points to faces under the pose that explains the scan with the fewest moved faces.

    When the consensus moves the pose by more than half the level of
    detection, the registration had followed the changed face: the change
    detection is run again from the corrected pose (once), so its regions
    are those of the right alignment.

    Lengths in mm: ``lod`` the level of detection, ``sigma`` the scan noise
    with the registration error, ``bandwidth`` the kernel width for peaks.
    """
    max_distance = MAX_DISTANCE_FRACTION * size_mm
    redetected = False
    moved_first: list[int] | None = None
    while True:
        points = np.asarray(changes.aligned_points, dtype=np.float64)
        normals = np.asarray(changes.aligned_normals, dtype=np.float64)
        assignment = assign_to_faces(model, infos, points, normals, max_distance=max_distance)
        noise = changes.noise or {}
        sigma = math.hypot(float(noise.get("sigma_scan") or 0.0), float(noise.get("registration_error") or 0.0))
        lod = float(tolerance) if tolerance is not None else float(changes.level_of_detection)
        bandwidth = max(sigma, 0.25 * lod, 1e-6 * size_mm)
        # After a new detection only the hypothesis found first is refitted.
        consensus = find_consensus(points, np.where(assignment.on_face, assignment.face_id, -1), infos,
                                   sigma=bandwidth, seed=seed, candidates=moved_first)
        correction = consensus.transform
        shift_mm = float(np.linalg.norm(correction[:3, 3])) + math.radians(_angle_deg(correction)) * size_mm
        if shift_mm > 0.5 * lod and not redetected:
            logger.info("pose corrected by %.3g mm to explain the scan with faces %s moved; detecting again",
                        shift_mm, sorted(consensus.moved))
            changes = detect_changes(model, scan, tolerance=tolerance, seed=seed,
                                     transform=correction @ np.asarray(changes.transform))
            redetected, moved_first = True, sorted(consensus.moved)
            continue
        if not np.allclose(correction, np.eye(4), atol=1e-9):
            points = points @ correction[:3, :3].T + correction[:3, 3]
            normals = normals @ correction[:3, :3].T
            assignment = assign_to_faces(model, infos, points, normals, max_distance=max_distance)
        return _Settled(changes=changes, assignment=assignment, consensus=consensus, redetected=redetected,
                        lod=lod, bandwidth=bandwidth, sigma=sigma)


@dataclass(frozen=True)
class _Faces:
    """Every face judged (see :func:`_judge_faces`); dicts are keyed by face id."""

    entries: list[dict[str, Any]]  # the report's entry per face, in face order
    distances: dict[int, np.ndarray]  # the points' signed distances, for affected faces' histograms
    peaks: dict[int, Peak]
    offsets: dict[int, float]  # faces to offset, by their peak's value (mm)


def _judge_faces(infos: list[FaceInfo], assignment: FaceAssignment, changed: np.ndarray, lod: float,
                 bandwidth: float) -> _Faces:
    """Each face's entry and peak; which faces to offset, by how much (``changed``: (n,) bool)."""
    entries: list[dict[str, Any]] = []
    distances: dict[int, np.ndarray] = {}
    peaks: dict[int, Peak] = {}
    offsets: dict[int, float] = {}
    on_face = [(assignment.face_id == info.face_id) & assignment.on_face for info in infos]
    density = np.array([sel.sum() / max(info.area_mm2, 1e-12) for sel, info in zip(on_face, infos, strict=True)])
    seen = np.array([sel.sum() >= MIN_FACE_POINTS for sel in on_face])
    typical_density = float(np.median(density[seen])) if seen.any() else 0.0
    for info, sel, face_density in zip(infos, on_face, density, strict=True):
        entry, peak = _judge_face(info, assignment.distance[sel], int((sel & changed).sum()), lod, bandwidth,
                                  coverage=face_density / typical_density if typical_density > 0 else 0.0)
        entries.append(entry)
        if peak is not None:
            peaks[info.face_id] = peak
        if entry["status"] in ("offset", "partly changed", "not offsettable"):
            distances[info.face_id] = assignment.distance[sel]
        if entry["status"] == "offset" and peak is not None:  # an offset is always a peak's
            offsets[info.face_id] = peak.value
    return _Faces(entries=entries, distances=distances, peaks=peaks, offsets=offsets)


def _judge_face(info: FaceInfo, distance: np.ndarray, n_changed: int, lod: float,
                bandwidth: float, coverage: float) -> tuple[dict[str, Any], Peak | None]:
    """One face's report entry and its peak; the status says what it is.

    ``coverage`` is the face's points per area relative to the typical
    face's: a face the scanner hardly saw holds only strays from its
    neighbours, and its histogram says nothing about the face.
    """
    entry: dict[str, Any] = {"face_id": info.face_id, "type": info.kind, "area_mm2": info.area_mm2,
                             "points_on_face": len(distance), "changed_points": n_changed,
                             "coverage": coverage, "before": info.params}
    if len(distance) < MIN_FACE_POINTS or coverage < MIN_COVERAGE:
        entry["status"] = "unseen"
        return entry, None
    peak = robust_peak(distance, bandwidth)
    entry.update(peak.as_dict())
    moved = abs(peak.value) > lod
    if moved and peak.support >= MIN_SUPPORT and peak.inliers >= MIN_FACE_POINTS:
        entry["status"] = "offset" if info.kind in OFFSETTABLE else "not offsettable"
    elif n_changed >= max(MIN_FACE_POINTS, PARTLY_CHANGED_SHARE * len(distance)):
        entry["status"] = "partly changed"
    else:
        entry["status"] = "unchanged"
    return entry, peak


def _apply(shape: Any, offsets: dict[int, float], entries: list[dict[str, Any]]) -> tuple[Any, set[int]]:
    """Apply the offsets together; if OCP refuses, each alone; record what happened."""
    by_id = {e["face_id"]: e for e in entries}
    if not offsets:
        return shape, set()
    failures: set[int] = set()
    try:
        result = offset_faces(shape, offsets)
    except ReflectionError as exc:
        logger.warning("offsetting %s together failed (%s); trying faces one at a time", sorted(offsets), exc)
        result = None
        kept: dict[int, float] = {}
        for face_id, value in offsets.items():
            try:
                offset_faces(shape, {**kept, face_id: value})
                kept[face_id] = value
            except ReflectionError as one:
                failures.add(face_id)
                by_id[face_id]["status"] = "offset failed"
                by_id[face_id]["error"] = str(one)
        if kept:
            result = offset_faces(shape, kept)
    if result is None:
        return shape, failures
    after = describe_faces(result.shape)
    for face_id, entry in by_id.items():
        match = result.matches.get(face_id)
        entry["deviation_mm"] = result.deviation_mm.get(face_id)
        if face_id in offsets and face_id not in failures and match is not None:
            entry["after"] = after[match].params
            entry["after_face_id"] = match
    return result.shape, failures


def unexplained_regions(changes: ChangeResult, assignment: FaceAssignment,
                        accepted: dict[int, Peak]) -> list[dict[str, Any]]:
    """Changed regions the accepted face offsets do not account for.

    A point is explained when it lies on a face that was offset, within the
    inlier window of that face's peak.
    """
    explained = np.zeros(len(assignment.face_id), dtype=bool)
    for face_id, peak in accepted.items():
        on = (assignment.face_id == face_id) & assignment.on_face
        explained |= on & (np.abs(assignment.distance - peak.value) <= WINDOW_SIGMAS * peak.spread)
    out = []
    labels = np.asarray(changes.region)
    for region in changes.regions:
        members = labels == region.id
        if not members.any():
            continue
        share = float(explained[members].mean())
        if share >= MIN_EXPLAINED:
            continue
        faces, counts = np.unique(assignment.face_id[members], return_counts=True)
        item = region.to_dict()
        item.update({"explained_fraction": share, "reason": _reason(region.kind, faces),
                     "faces": {str(int(f)): int(c) for f, c in zip(faces, counts, strict=True) if f >= 0}})
        out.append(item)
    out.sort(key=lambda r: -int(r.get("points", 0)))
    return out


def _reason(kind: str, faces: np.ndarray) -> str:
    if np.all(faces < 0):
        return f"material {kind} away from every face (a new feature)"
    return f"material {kind} that no single face offset explains (a new face or a free-form change)"


def _change_text(entry: dict[str, Any]) -> str:
    """What the offset did to the face, for a histogram's title."""
    before, after = entry.get("before", {}), entry.get("after")
    if after is None:
        return ""
    for key in ("radius_mm", "ref_radius_mm"):
        if key in after:
            return f", radius {before[key]:.3f} → {after[key]:.3f} mm"
    return f", moved {entry['offset_mm']:+.3f} mm along its normal"


def _angle_deg(transform: np.ndarray) -> float:
    cos = (float(np.trace(transform[:3, :3])) - 1.0) / 2.0
    return math.degrees(math.acos(max(-1.0, min(1.0, cos))))


def _is_valid(shape: Any) -> bool:
    from OCP.BRepCheck import BRepCheck_Analyzer

    return bool(BRepCheck_Analyzer(shape).IsValid())
