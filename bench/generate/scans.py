"""Rest poses, simulated scans, and which scan points truly lie on changed surface.

A part rests on the turntable on a stable face: a facet of its convex hull
that its centre of mass projects into, drawn with probability proportional
to the solid angle the facet subtends from the centre of mass (how a part
dropped at random lands), then turned about the table's axis at random.
Scans are the project's scanner physics (:func:`simulators.physics.simulate_scan`,
a sensor fitted to the placed part, ``width_px`` x ``height_px`` range images).

Truth for a scan point (mapped into the model frame with the true pose):
its clean position is the closest point of the *new* surface; its depth
the distance of that clean position from the *old* surface; its sign the
side of the old surface it lies on. Changed surface is depth >= ``hi``,
unchanged <= ``lo``; points in between are not scored either way (a rim
shallower than the noise cannot be called either way).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from bench.generate.surface import Surface
from core.types import PointCloud
from simulators.physics import SensorGeometry, resting_pose, simulate_scan

#: A change's spot counts as facing the table when its normal's z is below this in the pose.
FACING_TABLE_Z = -0.2
#: Range image of the probe views that size a scan's resolution (width, height).
PROBE_PX = (160, 120)
#: Neighbours whose distance sets the reference scan's coverage radius.
COVERAGE_NEIGHBOURS = 12


@dataclass(frozen=True)
class StableFace:
    normal: np.ndarray  # (3,) outward, model frame
    weight: float


def stable_faces(mesh: trimesh.Trimesh) -> tuple[StableFace, ...]:
    """The hull facets ``mesh`` can rest on, with their landing probabilities (sum 1)."""
    cached = mesh.__dict__.get("_bench_stable_faces")
    if cached is not None:
        return cached
    hull = mesh.convex_hull
    com = np.asarray(mesh.center_mass, dtype=np.float64)
    tri = np.asarray(hull.triangles) - com
    # Solid angle of each hull triangle from the centre of mass (Van Oosterom and Strackee).
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    la, lb, lc = (np.linalg.norm(v, axis=1) for v in (a, b, c))
    numer = np.einsum("ij,ij->i", a, np.cross(b, c))
    denom = la * lb * lc + np.einsum("ij,ij->i", a, b) * lc + np.einsum("ij,ij->i", a, c) * lb \
        + np.einsum("ij,ij->i", b, c) * la
    omega = np.abs(2.0 * np.arctan2(numer, denom))
    # Stable facets: the centre of mass projects inside, i.e. the ray from it
    # along the facet's normal hits one of the facet's triangles.
    hit = _ray_hits_own(com, np.asarray(hull.face_normals, dtype=np.float64), np.asarray(hull.triangles))
    groups = [list(f) for f in hull.facets]
    grouped = set(np.concatenate(groups)) if groups else set()
    groups += [[i] for i in range(len(hull.faces)) if i not in grouped]
    faces = [StableFace(normal=np.asarray(hull.face_normals[g[0]], dtype=np.float64),
                        weight=float(omega[g].sum())) for g in groups if hit[g].any()]
    total = sum(f.weight for f in faces)
    result = tuple(StableFace(f.normal, f.weight / total) for f in faces) if total > 0 else \
        (StableFace(np.array([0.0, 0.0, -1.0]), 1.0),)
    mesh.__dict__["_bench_stable_faces"] = result
    return result


def _ray_hits_own(origin: np.ndarray, directions: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """(k,) bool: does the ray from ``origin`` along ``directions[i]`` hit ``triangles[i]``?

    Möller-Trumbore, vectorised over the k triangles.
    """
    e1, e2 = triangles[:, 1] - triangles[:, 0], triangles[:, 2] - triangles[:, 0]
    p = np.cross(directions, e2)
    det = np.einsum("ij,ij->i", e1, p)
    ok = np.abs(det) > 1e-12
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    t = origin - triangles[:, 0]
    u = np.einsum("ij,ij->i", t, p) * inv
    q = np.cross(t, e1)
    v = np.einsum("ij,ij->i", directions, q) * inv
    w = np.einsum("ij,ij->i", e2, q) * inv
    eps = 1e-9
    return ok & (u >= -eps) & (v >= -eps) & (u + v <= 1 + eps) & (w > 0)


def rest_pose(mesh: trimesh.Trimesh, rng: np.random.Generator, *,
              show: np.ndarray | None = None) -> np.ndarray:
    """A stable rest pose (4, 4), model -> turntable, lowest point on z = 0, centred on the axis.

    ``show``: an outward normal (model frame) that must not face the table;
    stable faces that would hide it are skipped (unless every face would).
    """
    faces = stable_faces(mesh)
    weights = np.array([f.weight for f in faces])
    order = rng.choice(len(faces), size=len(faces), replace=False, p=weights)
    spin = float(rng.uniform(0.0, 2.0 * np.pi))
    chosen = None
    for i in order:
        rotation = _down(faces[i].normal, spin)
        if show is None or (rotation @ show)[2] > FACING_TABLE_Z:
            chosen = rotation
            break
    if chosen is None:
        chosen = _down(faces[int(order[0])].normal, spin)
    return resting_pose(mesh, chosen)


def _down(normal: np.ndarray, spin: float) -> np.ndarray:
    """The rotation that turns ``normal`` to -z, then ``spin`` about z."""
    n = normal / np.linalg.norm(normal)
    target = np.array([0.0, 0.0, -1.0])
    v = np.cross(n, target)
    c = float(np.dot(n, target))
    if np.linalg.norm(v) < 1e-12:
        base = np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    else:
        k = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
        base = np.eye(3) + k + k @ k / (1.0 + c)
    cs, sn = np.cos(spin), np.sin(spin)
    return np.array([[cs, -sn, 0.0], [sn, cs, 0.0], [0.0, 0.0, 1.0]]) @ base


def scan(mesh: trimesh.Trimesh, pose: np.ndarray, *, profile: str, seed: int,
         points: int = 80_000, views: int = 8) -> PointCloud:
    """``mesh`` scanned in ``pose`` on the simulated turntable (turntable frame, sensor fields).

    The sensor is fitted to the placed part and its range image sized so
    the scan holds about ``points`` points (a probe of two low-resolution
    views measures how much of the image the part fills), whatever the
    part's shape: the cost of a case does not depend on its silhouette.
    """
    placed = mesh.copy().apply_transform(pose)
    probe = SensorGeometry.fitting(placed, width_px=PROBE_PX[0], height_px=PROBE_PX[1])
    probe_cloud, _ = simulate_scan(placed, pose=np.eye(4), views=2, profile="ideal", seed=seed,
                                   sensor=probe)
    expected = max(len(probe_cloud), 1) * views / 2
    scale = float(np.clip(np.sqrt(points / expected), 0.5, 6.0))
    sensor = SensorGeometry.fitting(placed, width_px=round(PROBE_PX[0] * scale),
                                    height_px=round(PROBE_PX[1] * scale))
    cloud, _ = simulate_scan(placed, pose=np.eye(4), views=views, profile=profile, seed=seed,
                             sensor=sensor)
    return cloud


def to_model(points: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """Turntable-frame points ``(n, 3)`` back into the model frame of ``pose``."""
    inverse = np.linalg.inv(pose)
    return np.asarray(points) @ inverse[:3, :3].T + inverse[:3, 3]


@dataclass(frozen=True)
class PointTruth:
    """Per scan point, ``(n,)`` each: changed, not scored (depth between the bands), sign, depth."""

    changed: np.ndarray
    ambiguous: np.ndarray
    sign: np.ndarray
    depth: np.ndarray
    foot: np.ndarray  # (n, 3) closest old-surface point of each clean position


def point_truth(points_model: np.ndarray, old: Surface, new: Surface, band_mm: tuple[float, float]) -> PointTruth:
    """Which scan points (model frame) lie on changed surface (see the module docstring)."""
    clean, _ = new.closest(points_model)
    signed = old.signed(clean)
    depth = np.abs(signed)
    foot, _ = old.closest(clean)
    lo, hi = band_mm
    return PointTruth(changed=depth >= hi, ambiguous=(depth > lo) & (depth < hi),
                      sign=np.sign(signed), depth=depth, foot=foot)


def coverage_radius(points: np.ndarray, rng: np.random.Generator, k: int = COVERAGE_NEIGHBOURS) -> float:
    """Median distance to the ``k``-th neighbour over a sample of ``points``."""
    tree = cKDTree(points)
    pick = rng.choice(len(points), size=min(2000, len(points)), replace=False)
    d, _ = tree.query(points[pick], k=k + 1)
    return float(np.median(d[:, -1]))


def seen_by(reference_model: np.ndarray, radius_mm: float, where: np.ndarray) -> np.ndarray:
    """(n,) bool: a reference point (model frame) lies within ``radius_mm`` of each of ``where``."""
    gap, _ = cKDTree(reference_model).query(where, k=1, distance_upper_bound=radius_mm)
    return np.isfinite(gap)


def changed_surface_seen(change_mesh: trimesh.Trimesh, old: Surface, scans_model: list[np.ndarray],
                         band_hi_mm: float, seen_mm: float, rng: np.random.Generator,
                         samples: int = 40_000) -> float:
    """Share of the truly changed surface (new surface >= ``band_hi_mm`` off the old) with a scan point within ``seen_mm``."""
    from bench.generate.surface import sample_surface

    pts, _ = sample_surface(change_mesh, samples, rng)
    changed = pts[old.distance(pts) >= band_hi_mm]
    if len(changed) == 0:
        return float("nan")
    return float(seen_by(np.vstack(scans_model), seen_mm, changed).mean())
