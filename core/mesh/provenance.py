"""Which surface of a model was measured, how well, and which was inferred.

A model reconstructed from one turntable scan is partly a guess: Poisson
closes the face the part stood on, a reflected carve's wall that no view
saw is carried on from its rim. When a later scan, in another rest pose,
sees such a face for the first time and finds it elsewhere, nobody changed
anything: the model was wrong where it had never been seen. Change
detection tells the two apart with a per-face value kept with every
version (:data:`PROVENANCE_FILE`, one ``float32`` per face of the model
file; the STL/3MF export stays plain): the *uncertainty* of the face's
position, how far the true surface could lie from it given the scans that
saw it (their level of detection there), and infinity for *inferred*
surface no scan point lies on.

- A face is measured when most of its area has its nearest scan point
  within :data:`MEASURED_SPACINGS` point spacings, lying on a face that
  faces the same way (:data:`SAME_FACE_COS`), and that point's distance to the surface, averaged over its neighbourhood as change
  detection averages it, is within the point's own level of detection
  (from its neighbourhood's roughness: a face seen at a grazing angle is
  known less well). A Poisson surface rounding an edge or bulging over a
  cap has points near it, but not on it.
- Faces of a new version lying on the old surface keep the old value
  (:func:`transfer`); new faces (a delta's surface) are measured only where
  the scan that made them has points; a face the new scan lies on takes
  the smaller value (:func:`updated`).
- A difference is a change only where it is larger than the old surface's
  uncertainty (:func:`uncertainty_at`); elsewhere it is a refinement.

A model without provenance (a CAD file given as ``[model] path``, an older
version) counts as exact everywhere: the design is the user's statement of
the part, not a guess.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from scipy.spatial import cKDTree

from core.mesh.raycast import raycasting_scene, tensor
from core.points.noise import distance_spread, level_of_detection, plane_fit_noise
from core.points.sampling import bounding_diagonal, point_spacing

if TYPE_CHECKING:
    import open3d as o3d
    import trimesh  # imported where used: a scan-to-scan diff never needs it (~0.9 s)

logger = logging.getLogger(__name__)

__all__ = ["PROVENANCE_FILE", "load", "measured_faces", "measured_surface", "save", "stale_reach", "transfer",
           "uncertainty_at", "uncertainty_seen", "updated"]

#: The version file that holds the values (one float32 per face of the model file, inf = inferred).
PROVENANCE_FILE = "provenance.npy"
#: A face sample is covered by its nearest scan point when that is this many point spacings away.
MEASURED_SPACINGS = 2.0
#: A point's distance to the surface is the median over this many nearest
#: scan points (change detection's neighbourhood, :mod:`core.changes.detect`).
NEIGHBOURHOOD_POINTS = 12
#: A point vouches for faces within this angle of its own closest face.
SAME_FACE_COS = float(np.cos(np.radians(30.0)))
#: A model is registered on its measured faces alone when they cover at
#: least this share of its area (less: too little to hold a pose by).
MIN_MEASURED_SHARE = 0.3
#: At most this many samples of a mesh's faces (memory, not results).
MAX_FACE_SAMPLES = 2_000_000
#: A new face lies on the old surface when its centre is this close to it,
#: as a fraction of the model's bounding diagonal (float32 STL rounding is
#: about 1e-7 of it; booleans keep old vertices exactly).
ON_SURFACE_FRACTION = 1e-5
#: ... and its normal within this angle of the old face's.
ON_SURFACE_COS = float(np.cos(np.radians(10.0)))


def measured_faces(mesh: trimesh.Trimesh, points: np.ndarray, *, spacing: float | None = None,
                   sigma: float | None = None, registration_error: float = 0.0,
                   normals: np.ndarray | None = None) -> np.ndarray:
    """How well a scan pins down each face of ``mesh``.

    Parameters
    ----------
    mesh : trimesh.Trimesh
    points : (n, 3) float
        The scan in the mesh's frame.
    spacing, sigma : float, optional
        The scan's point spacing and noise; measured when None.
    registration_error : float
        Added to every point's level of detection (a pose error moves the
        whole scan).
    normals : (n, 3) float, optional
        The scan's own unit normals (either sign), in the mesh's frame. A point then
        vouches only for faces facing as it does, not for a surface that
        passes through it at a slant: where Poisson closes a bore below the
        depth the scan saw into, the bowl meets the wall's last points at
        20-60 degrees to their normals, and was counted measured down to
        where the bore truly went on.

    Returns
    -------
    uncertainty : (f,) float64
        Per face, the upper median over its area (sampled about once per
        spacing squared, its centre when smaller) of the level of detection
        of the nearest scan point; infinity where that point is farther
        than the reach or not on the surface over half the face or more
        (so a large face, a flat cap a reconstruction closed, that scan
        points only touch at its rim is inferred).
    """
    points = np.asarray(points, dtype=np.float64)
    finite = np.isfinite(points).all(axis=1)
    if normals is not None:
        normals = np.asarray(normals, dtype=np.float64)
        if normals.shape != points.shape:
            raise ValueError(f"normals must be {points.shape}, got {normals.shape}")
        finite &= np.isfinite(normals).all(axis=1)
        normals = normals[finite]
    points = points[finite]
    faces = len(mesh.faces)
    if len(points) <= NEIGHBOURHOOD_POINTS or faces == 0:
        return np.full(faces, np.inf)
    spacing = float(spacing) if spacing else point_spacing(points)
    sigma = float(sigma) if sigma is not None else plane_fit_noise(points)
    tree = cKDTree(points)
    lod, point_face = _point_lod(mesh, points, tree, sigma, float(registration_error))
    face, samples = _face_samples(mesh, spacing)
    # The nearest scan point decides (not any point within reach): next to
    # a rounded-off edge the points on the flat beside it must not vouch
    # for the rounding.
    gap, nearest = tree.query(samples, k=1, distance_upper_bound=MEASURED_SPACINGS * spacing,
                              workers=-1)
    value = np.full(len(samples), np.inf)
    covered = np.isfinite(gap)
    near = nearest[covered]
    # ... and it must lie on this face or one facing the same way, not on a
    # neighbouring face across an edge (the wall's lowest points do not
    # vouch for the face on the table).
    face_normals = np.asarray(mesh.face_normals, dtype=np.float64)
    same_way = np.einsum("ij,ij->i", face_normals[point_face[near]], face_normals[face[covered]]) > SAME_FACE_COS
    if normals is not None:
        # (Either sign: a scan's normals need not be oriented; the closest
        # face's test above already keeps a wall's far side apart.)
        same_way &= np.abs(np.einsum("ij,ij->i", normals[near], face_normals[face[covered]])) > SAME_FACE_COS
    value[covered] = np.where(same_way, lod[near], np.inf)
    return _face_median(face, value, faces)


def transfer(old_mesh: trimesh.Trimesh, old_uncertainty: np.ndarray,
             new_mesh: trimesh.Trimesh) -> np.ndarray:
    """Values for ``new_mesh``: faces lying on ``old_mesh`` keep its value, others are inferred.

    Parameters
    ----------
    old_mesh : trimesh.Trimesh
    old_uncertainty : (f_old,) float
    new_mesh : trimesh.Trimesh
        The old mesh repaired, or changed by booleans (faces split, new
        faces where a delta was applied).

    Returns
    -------
    uncertainty : (f_new,) float64
    """
    old = np.asarray(old_uncertainty, dtype=np.float64)
    if old.shape != (len(old_mesh.faces),):
        raise ValueError(f"old_uncertainty must be ({len(old_mesh.faces)},), got {old.shape}")
    if len(new_mesh.faces) == 0:
        return np.zeros(0)
    centres = np.asarray(new_mesh.triangles_center, dtype=np.float64)
    distance, face, _ = _closest(old_mesh, centres)
    tolerance = ON_SURFACE_FRACTION * bounding_diagonal(np.asarray(old_mesh.vertices))
    same_way = np.einsum("ij,ij->i", np.asarray(new_mesh.face_normals),
                         np.asarray(old_mesh.face_normals)[face]) > ON_SURFACE_COS
    return np.where((distance <= tolerance) & same_way, old[face], np.inf)


def updated(old_mesh: trimesh.Trimesh, old_uncertainty: np.ndarray | None, new_mesh: trimesh.Trimesh,
            points: np.ndarray, *, spacing: float | None = None,
            registration_error: float = 0.0, normals: np.ndarray | None = None,
            changed: Sequence[np.ndarray] = ()) -> np.ndarray:
    """The new version's values: carried over from the old surface, bettered by the new scan.

    ``old_uncertainty`` None means the old model was exact everywhere.
    ``changed`` holds each change region's scan points ``(k, 3)``: the
    user worked there, and may have gone on where this scan did not look
    (a file stroke seen for 41 % of its length), so old surface within
    :func:`stale_reach` of a region that this scan has no point near is no
    longer known: inferred, so that the next scan seeing the rest of the
    stroke refines the model there instead of reporting a change to an
    untouched part.
    """
    if old_uncertainty is None:
        old_uncertainty = np.zeros(len(old_mesh.faces))
    if new_mesh is old_mesh:
        carried = np.asarray(old_uncertainty, dtype=np.float64).copy()
    else:
        carried = transfer(old_mesh, old_uncertainty, new_mesh)
    measured = measured_faces(new_mesh, points, spacing=spacing, registration_error=registration_error,
                              normals=normals)
    regions = [np.asarray(r, dtype=np.float64) for r in changed if len(r)]
    if regions:
        # Not looked at: no scan point near the face at all (a face the
        # scan lies on but does not pin down within its LoD was looked at).
        centres = np.asarray(new_mesh.triangles_center, dtype=np.float64)
        scanned = np.asarray(points, dtype=np.float64)
        scanned = scanned[np.isfinite(scanned).all(axis=1)]
        reach = MEASURED_SPACINGS * (float(spacing) if spacing else point_spacing(scanned))
        near, _ = cKDTree(scanned).query(centres, k=1, distance_upper_bound=reach, workers=-1)
        unseen = np.flatnonzero(~np.isfinite(near))
        for region in regions:
            gap, _ = cKDTree(region).query(centres[unseen], k=1, distance_upper_bound=stale_reach(region))
            carried[unseen[np.isfinite(gap)]] = np.inf
    return np.fmin(carried, measured)


def stale_reach(region: np.ndarray) -> float:
    """How far from a change region ``(k, 3)`` unseen old surface is no longer known: its own extent.

    A change may go on where the scanner did not look for about as far
    again as it was seen; its bounding diagonal, not a constant, so that a
    small mark stales little and a long stroke seen in part stales its
    likely remainder.
    """
    if len(region) < 2:
        return 0.0
    return float(np.linalg.norm(region.max(axis=0) - region.min(axis=0)))


def uncertainty_at(mesh: trimesh.Trimesh, uncertainty: np.ndarray, points: np.ndarray) -> np.ndarray:
    """``(n,)`` the uncertainty of the closest face of each point (inf: inferred)."""
    uncertainty = np.asarray(uncertainty, dtype=np.float64)
    if uncertainty.shape != (len(mesh.faces),):
        raise ValueError(f"uncertainty must be ({len(mesh.faces)},), got {uncertainty.shape}")
    if len(points) == 0:
        return np.zeros(0)
    _, face, _ = _closest(mesh, np.asarray(points, dtype=np.float64))
    return uncertainty[face]


def uncertainty_seen(mesh: trimesh.Trimesh, uncertainty: np.ndarray, points: np.ndarray,
                     distance: np.ndarray, sensors: np.ndarray | None, *,
                     scene: o3d.t.geometry.RaycastingScene | None = None) -> np.ndarray:
    """``(n,)`` the uncertainty of the old surface each point contradicts (inf: inferred).

    A point inside the old model (``distance < 0``) seen from a known
    sensor position contradicts the old surface its line of sight left the
    old material through: the model claimed material all along that line,
    and that face is where the sensor should have stopped. The closest face
    can be another: a bore a reconstruction filled half way down (its fill
    inferred) lies closest to the measured walls above it, so the true wall
    seen through the fill, 4 mm behind it, read as measured surface removed.
    Elsewhere (in front of the old surface, no sensor position, or a line
    that never leaves the old material) the closest face's value.

    Parameters
    ----------
    mesh : trimesh.Trimesh
    uncertainty : (f,) float
        Per face, inf where inferred.
    points : (n, 3) float
        In the mesh's frame.
    distance : (n,) float
        Signed distance to the old surface (negative inside), NaN without data.
    sensors : (n, 3) float or None
        Where the sensor saw each point from, in the mesh's frame (NaN rows: unknown).
    scene : RaycastingScene, optional
        Over ``mesh`` (:func:`core.mesh.raycast.raycasting_scene`), built when not given: a
        caller judging several poses against one model builds it once.
    """
    points = np.asarray(points, dtype=np.float64)
    values = uncertainty_at(mesh, uncertainty, points)
    if sensors is None or len(points) == 0:
        return values
    sensors = np.asarray(sensors, dtype=np.float64)
    sight = sensors - points
    reach = np.linalg.norm(sight, axis=1)
    inside = np.flatnonzero((np.nan_to_num(np.asarray(distance, dtype=np.float64)) < 0.0)
                            & np.isfinite(reach) & (reach > 0.0))
    if len(inside) == 0:
        return values
    direction = sight[inside] / reach[inside, None]
    if scene is None:
        scene = raycasting_scene(np.asarray(mesh.vertices), np.asarray(mesh.faces))
    hit = scene.cast_rays(tensor(np.hstack([points[inside], direction])))
    t = hit["t_hit"].numpy().astype(np.float64)
    face = hit["primitive_ids"].numpy().astype(np.int64)
    left = np.isfinite(t) & (t < reach[inside])
    values[inside[left]] = np.asarray(uncertainty, dtype=np.float64)[face[left]]
    return values


def measured_surface(mesh: trimesh.Trimesh, uncertainty: np.ndarray | None) -> trimesh.Trimesh | None:
    """The model's measured faces alone (finite uncertainty), or None when it is measured everywhere or too little.

    A new scan is registered on these: inferred surface (the underside
    Poisson closed, a guessed wall) is where the new scan will disagree
    with the model without anything having moved, and pairs there pull
    the pose towards the guess. A turned part's reconstruction is the
    plainest case: its guessed underside breaks the part's round, so a
    scan turned about the axis fits the guess better than the truth.

    Parameters
    ----------
    mesh : trimesh.Trimesh
    uncertainty : (f,) float or None
        Per face, inf where inferred (:func:`measured_faces`).
    """
    if uncertainty is None:
        return None
    uncertainty = np.asarray(uncertainty, dtype=np.float64)
    if uncertainty.shape != (len(mesh.faces),):
        return None
    measured = np.isfinite(uncertainty)
    if measured.all():
        return None
    area = mesh.area_faces
    if float(area[measured].sum()) < MIN_MEASURED_SHARE * float(area.sum()):
        return None
    import trimesh

    parts = mesh.submesh([np.flatnonzero(measured)], append=True)
    return parts if isinstance(parts, trimesh.Trimesh) else None


def save(path: str | Path, uncertainty: np.ndarray) -> Path:
    """Write the values as :data:`PROVENANCE_FILE` content (``(f,) float32``, inf = inferred)."""
    path = Path(path)
    with open(path, "wb") as handle:
        np.save(handle, np.asarray(uncertainty, dtype=np.float32), allow_pickle=False)
    return path


def load(path: str | Path, mesh: trimesh.Trimesh) -> np.ndarray | None:
    """The values stored for ``mesh``, or None when the file does not fit it.

    A file of another face count (written for another model) is not
    guessed at: the model then counts as exact everywhere.
    """
    try:
        values = np.load(Path(path), allow_pickle=False)
    except (OSError, ValueError) as exc:
        logger.warning("%s: unreadable provenance (%s); the model counts as measured", path, exc)
        return None
    if values.ndim != 1 or len(values) != len(mesh.faces) or not np.issubdtype(values.dtype, np.number):
        logger.warning("%s: %s values for %d faces; the model counts as measured", path,
                       values.shape, len(mesh.faces))
        return None
    return np.where(np.isnan(values), np.inf, values).astype(np.float64)


def _point_lod(mesh: trimesh.Trimesh, points: np.ndarray, tree: cKDTree, sigma: float,
               registration_error: float) -> tuple[np.ndarray, np.ndarray]:
    """``(n,)`` each point's level of detection where its neighbourhood lies on ``mesh`` (else inf), and its closest face.

    The neighbourhood's median signed distance must be within the level of
    detection of a median of that many points with the neighbourhood's own
    roughness (never less than the cloud's noise).
    """
    distance, face, closest = _closest(mesh, points)
    # Signed by the face normal: noise averages out, an offset does not.
    along = np.einsum("ij,ij->i", points - closest, np.asarray(mesh.face_normals)[face])
    signed = np.where(along < 0, -distance, distance)
    k = int(min(NEIGHBOURHOOD_POINTS, len(points)))
    _, neighbours = tree.query(points, k=k, workers=-1)
    values = signed[np.asarray(neighbours).reshape(len(points), k)]
    median = np.median(values, axis=1)
    rough = np.fmax(1.4826 * np.median(np.abs(values - median[:, None]), axis=1), sigma)
    lod = level_of_detection(distance_spread(0.0, np.inf, rough, k), registration_error)
    return np.where(np.abs(median) <= lod, lod, np.inf), face


def _face_median(face: np.ndarray, value: np.ndarray, faces: int) -> np.ndarray:
    """``(faces,)`` upper median of ``value`` over the samples of each face (every face sampled)."""
    order = np.lexsort((value, face))
    face, value = face[order], value[order]
    count = np.bincount(face, minlength=faces)
    first = np.cumsum(count) - count
    # Upper median of the sorted samples: a face only half covered stays inferred.
    return value[first + count // 2]


def _face_samples(mesh: trimesh.Trimesh, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """About one sample per ``spacing`` squared of each face, at least its centre.

    Returns
    -------
    face : (s,) int64
        The face of each sample, every face at least once.
    samples : (s, 3) float64
    """
    area = np.asarray(mesh.area_faces, dtype=np.float64)
    count = np.maximum(np.ceil(area / spacing**2), 1.0)
    if count.sum() > MAX_FACE_SAMPLES:
        count = np.maximum(np.ceil(count * MAX_FACE_SAMPLES / count.sum()), 1.0)
    count = count.astype(np.int64)
    face = np.repeat(np.arange(len(area)), count)
    # The first sample of each face is its centre; the rest are uniform on it.
    rng = np.random.default_rng(0)
    uv = rng.random((len(face), 2))
    fold = uv.sum(axis=1) > 1.0
    uv[fold] = 1.0 - uv[fold]
    first = np.cumsum(count) - count
    uv[first] = 1.0 / 3.0
    triangles = np.asarray(mesh.triangles, dtype=np.float64)[face]
    samples = (triangles[:, 0] + uv[:, :1] * (triangles[:, 1] - triangles[:, 0])
               + uv[:, 1:] * (triangles[:, 2] - triangles[:, 0]))
    return face, samples


def _closest(mesh: trimesh.Trimesh, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Distance ``(n,)``, index ``(n,)`` and closest point ``(n, 3)`` on the closest face of ``mesh``."""
    scene = raycasting_scene(np.asarray(mesh.vertices), np.asarray(mesh.faces))
    ans = scene.compute_closest_points(tensor(points))
    closest = ans["points"].numpy().astype(np.float64)
    face = ans["primitive_ids"].numpy().astype(np.int64)
    return np.linalg.norm(points - closest, axis=1), face, closest
