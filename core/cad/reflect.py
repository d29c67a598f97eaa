"""The measured change carried into a B-rep as face offsets (the paper's step 5, CAD).

1. Detect changes against the model's triangulation (:mod:`core.changes`:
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

from core.cad.assign import assign_to_faces
from core.cad.faces import FaceInfo, describe_faces
from core.cad.offset import offset_faces
from core.cad.peak import WINDOW_SIGMAS, Peak, robust_peak
from core.cad.step import bounding_diagonal_mm
from core.errors import InputError, ReflectionError
from core.types import Geometry, PointCloud

logger = logging.getLogger(__name__)

#: Share of a face's points that must agree on one offset for the face to move.
MIN_SUPPORT = 0.6
#: Fewest points a face needs before its histogram means anything.
MIN_FACE_POINTS = 30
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

    def write(self, output_step_path: str | Path) -> Path:
        """Write the STEP and, beside it, one histogram PNG per affected face."""
        from core.cad.figures import write_face_histogram
        from core.cad.step import write_step

        out = write_step(output_step_path, self.shape)
        paths: list[Path] = []
        faces = {f["face_id"]: f for f in self.report["faces"]}
        for face_id, distance in sorted(self.face_distances.items()):
            entry = faces[face_id]
            png = out.with_name(f"{out.stem}.face{face_id}-{entry['type']}.png")
            offset = entry.get("offset_mm") if entry["status"] == "offset" else None
            title = (f"face {face_id} ({entry['type']}): {entry['status']}, "
                     f"{entry.get('points_on_face', 0)} points")
            paths.append(write_face_histogram(png, distance, title=title, offset_mm=offset,
                                              spread_mm=entry.get("spread_mm") or 0.1))
        self.histograms = paths
        self.report["histograms"] = [str(p) for p in paths]
        self.report["output"] = str(out)
        return out


def reflect_step(model: Geometry, scan: PointCloud, *, seed: int = 0, tolerance: float | None = None,
                 transform: np.ndarray | None = None, changes: Any = None) -> CadReflection:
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
        from core.changes import detect_changes

        changes = detect_changes(model, scan, tolerance=tolerance, seed=seed, transform=transform)
    shape = model.brep
    infos = describe_faces(shape)
    size_mm = bounding_diagonal_mm(shape)
    points = np.asarray(changes.aligned_points, dtype=np.float64)
    assignment = assign_to_faces(model, infos, points, np.asarray(changes.aligned_normals),
                                 max_distance=MAX_DISTANCE_FRACTION * size_mm)
    changed = np.asarray(changes.region) >= 0
    noise = changes.noise or {}
    sigma = math.hypot(float(noise.get("sigma_scan") or 0.0), float(noise.get("registration_error") or 0.0))
    lod = float(tolerance) if tolerance is not None else float(changes.level_of_detection)
    bandwidth = max(sigma, 0.25 * lod, 1e-6 * size_mm)

    entries: list[dict[str, Any]] = []
    distances: dict[int, np.ndarray] = {}
    peaks: dict[int, Peak] = {}
    offsets: dict[int, float] = {}
    for info in infos:
        sel = (assignment.face_id == info.face_id) & assignment.on_face
        entry, peak = _judge_face(info, assignment.distance[sel], int((sel & changed).sum()), lod, bandwidth)
        entries.append(entry)
        if peak is not None:
            peaks[info.face_id] = peak
        if entry["status"] in ("offset", "partly changed", "not offsettable"):
            distances[info.face_id] = assignment.distance[sel]
        if entry["status"] == "offset":
            offsets[info.face_id] = peak.value  # type: ignore[union-attr]

    new_shape, failures = _apply(shape, offsets, entries)
    _unexplained = unexplained_regions(changes, assignment, {f: peaks[f] for f in offsets if f not in failures})
    report = {
        "units": "mm",
        "faces": entries,
        "offsets": {str(f): v for f, v in offsets.items() if f not in failures},
        "unexplained": _unexplained,
        "valid": _is_valid(new_shape),
        "level_of_detection_mm": lod,
        "noise_sigma_mm": sigma,
        "changes": {"transform": np.asarray(changes.transform).tolist(), "rmse": float(changes.rmse),
                    "fitness": float(changes.fitness), "regions": len(changes.regions)},
    }
    logger.info("CAD reflection: %d faces offset %s, %d unexplained regions",
                len(report["offsets"]), report["offsets"], len(_unexplained))
    return CadReflection(shape=new_shape, report=report, face_distances=distances)


def _judge_face(info: FaceInfo, distance: np.ndarray, n_changed: int, lod: float,
                bandwidth: float) -> tuple[dict[str, Any], Peak | None]:
    """One face's report entry and its peak; the status says what it is."""
    entry: dict[str, Any] = {"face_id": info.face_id, "type": info.kind, "area_mm2": info.area_mm2,
                             "points_on_face": len(distance), "changed_points": n_changed,
                             "before": info.params}
    if len(distance) < MIN_FACE_POINTS:
        entry["status"] = "unseen"
        return entry, None
    peak = robust_peak(distance, bandwidth)
    entry.update(peak.as_dict())
    moved = abs(peak.value) > lod
    if moved and peak.support >= MIN_SUPPORT and peak.inliers >= MIN_FACE_POINTS:
        entry["status"] = "offset" if info.kind in OFFSETTABLE else "not offsettable"
    elif n_changed >= MIN_FACE_POINTS:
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
    from core.cad.faces import describe_faces as describe

    after = describe(result.shape)
    for face_id, entry in by_id.items():
        match = result.matches.get(face_id)
        entry["deviation_mm"] = result.deviation_mm.get(face_id)
        if face_id in offsets and face_id not in failures and match is not None:
            entry["after"] = after[match].params
            entry["after_face_id"] = match
    return result.shape, failures


def unexplained_regions(changes: Any, assignment: Any, accepted: dict[int, Peak]) -> list[dict[str, Any]]:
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
        item = region.to_dict() if hasattr(region, "to_dict") else {"id": region.id, "kind": region.kind}
        item.update({"explained_fraction": share, "reason": _reason(region.kind, faces),
                     "faces": {str(int(f)): int(c) for f, c in zip(faces, counts, strict=True) if f >= 0}})
        out.append(item)
    out.sort(key=lambda r: -int(r.get("points", 0)))
    return out


def _reason(kind: str, faces: np.ndarray) -> str:
    if np.all(faces < 0):
        return f"material {kind} away from every face (a new feature)"
    return f"material {kind} that no single face offset explains (a new face or a free-form change)"


def _is_valid(shape: Any) -> bool:
    from OCP.BRepCheck import BRepCheck_Analyzer

    return bool(BRepCheck_Analyzer(shape).IsValid())
