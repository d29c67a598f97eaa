"""A watertight model from one turntable scan (version 1 without a computer model).

Screened Poisson reconstruction (Kazhdan & Hoppe 2013, via Open3D) turns
oriented scan points into an implicit function whose zero set is a closed
surface. A turntable scan never sees the face the object stands on;
Poisson closes that hole with a smooth bulge that pokes *through* the
turntable. So the open side is found from the normals (no normal points
that way) and the solid is cut flat at the last scanned point on that side,
where the turntable was. The result is checked by manifold3d: closed,
oriented outward, manifold, or :class:`core.errors.ReflectionError`.
"""

from __future__ import annotations

import logging

import manifold3d
import numpy as np
import trimesh
from scipy.spatial import Delaunay, QhullError

from core.errors import InputError, ReflectionError
from core.io.files import quiet_open3d, require_points
from core.mesh.checks import mesh_checks
from core.mesh.repair import repair_mesh
from core.mesh.solid import from_manifold, manifold_refusal, to_manifold
from core.mesh.stored import as_stored
from core.points.normals import estimate_normals
from core.points.sampling import bounding_diagonal, point_spacing
from core.types import PointCloud

logger = logging.getLogger(__name__)

#: Fewer points than this cannot make a plausible solid.
MIN_POINTS = 200
#: Octree depth range for Poisson; the depth follows the scan's spacing.
MIN_DEPTH, MAX_DEPTH = 6, 8
#: Poisson octree cells are about this many scan spacings wide.
POISSON_CELL_SPACINGS = 1.5
#: Normals ignored as strays when looking for the open side.
OPEN_SIDE_FRACTION = 0.002
#: A side is open when no normal lies within this angle of it.
FACING_COS = np.cos(np.radians(20.0))
#: Pieces of the Poisson surface with fewer triangles than this fraction
#: of the largest piece are spurious blobs far from the data.
MIN_PIECE_FRACTION = 0.01


def reconstruct_watertight(cloud: PointCloud, *, seed: int = 0) -> trimesh.Trimesh:
    """A closed, outward-oriented, manifold mesh of the scanned object.

    Parameters
    ----------
    cloud : PointCloud
        One (merged) turntable scan, ``(n, 3)`` points; normals are used when
        present (they must face outward) and estimated otherwise.
    seed : int
        For the normal orientation's subsampling.

    Returns
    -------
    trimesh.Trimesh
        In the scan's frame and units; flat where the object stood.

    Raises
    ------
    InputError
        Too few finite points.
    ReflectionError
        Poisson gave no closed manifold volume.
    """
    finite = np.isfinite(cloud.points).all(axis=1)
    cloud = cloud.subset(finite) if not finite.all() else cloud
    require_points(cloud, MIN_POINTS, "reconstruction")
    points = np.asarray(cloud.points, dtype=np.float64)
    normals = _outward_normals(cloud, seed)
    spacing = point_spacing(points, seed=seed)
    diagonal = bounding_diagonal(points)
    if not spacing > 0 or not diagonal > 0:
        raise ReflectionError("scan points coincide; nothing to reconstruct")
    depth = int(np.clip(np.ceil(np.log2(1.1 * diagonal / (POISSON_CELL_SPACINGS * spacing))), MIN_DEPTH, MAX_DEPTH))
    open_side = find_open_side(normals, seed=seed)
    support = None
    if open_side is not None:
        open_side = _fit_support_plane(points, open_side, spacing)
        # A high quantile, not the maximum: one noisy point must not set the table.
        support = float(np.quantile(points @ open_side, 0.999))
        cap = _cap_points(points, open_side, support, spacing)
        logger.info("closing the unseen side flat (direction %s, %d cap points)",
                    np.round(open_side, 3), len(cap))
        points = np.vstack([points, cap])
        normals = np.vstack([normals, np.tile(open_side, (len(cap), 1))])
    mesh = _poisson(points, normals, depth)
    solid = _largest_solid(mesh)
    if open_side is not None and support is not None:
        # Keep x . open_side <= support: exactly flat where the table was.
        solid = solid.trim_by_plane(list(-open_side), -support)
    # As its STL file will hold it: a Poisson fold's coinciding vertices,
    # joined on reading, would leave the model open (core.mesh.stored).
    result = as_stored(_to_trimesh(solid))
    _check(result)
    logger.info("reconstructed %d points into %d triangles (Poisson depth %d)",
                len(points), len(result.faces), depth)
    return result


def find_open_side(normals: np.ndarray, *, directions: int = 2000,
                   seed: int = 0) -> np.ndarray | None:
    """The direction no scanned surface faces (the turntable side), if there is one.

    Parameters
    ----------
    normals : (n, 3) float
        Outward unit normals.
    directions : int
        Candidate directions spread evenly over the sphere.

    Returns
    -------
    (3,) float64 unit vector, or None when every side was seen.
        The centre of the widest cone of directions that (almost) no normal
        falls into.
    """
    normals = np.asarray(normals, dtype=np.float64)
    rng = np.random.default_rng(seed)
    if len(normals) > 5000:
        normals = normals[rng.choice(len(normals), 5000, replace=False)]
    candidates = _fibonacci_sphere(directions)
    # A few stray normals (noise at the rim) must not close the cone.
    closest = np.quantile(normals @ candidates.T, 1.0 - OPEN_SIDE_FRACTION, axis=0)
    best = int(np.argmin(closest))
    if closest[best] >= FACING_COS:
        return None
    return candidates[best]


def _cap_points(points: np.ndarray, axis: np.ndarray, level: float,
                spacing: float) -> np.ndarray:
    """Points filling the unseen side: a flat disc inside the scan's last ring.

    The ring of points nearest the table is projected onto the table plane
    and the inside of its convex hull is filled at the scan's spacing, so
    Poisson has data to close against instead of bulging through the table.
    """
    u = np.cross(axis, [1.0, 0.0, 0.0] if abs(axis[0]) < 0.9 else [0.0, 1.0, 0.0])
    u /= np.linalg.norm(u)
    v = np.cross(axis, u)
    ring = points[points @ axis > level - 3.0 * spacing]
    flat = np.column_stack([ring @ u, ring @ v])
    try:
        hull = Delaunay(flat)
    except (QhullError, ValueError):
        return np.zeros((0, 3))
    step = 2.0 * spacing
    lo, hi = flat.min(axis=0), flat.max(axis=0)
    count = np.ceil((hi - lo) / step).astype(int) + 1
    if int(np.prod(count)) > 400_000:  # a huge base: thin the cap, it only guides Poisson
        step *= np.sqrt(np.prod(count) / 400_000)
    gu, gv = np.meshgrid(np.arange(lo[0], hi[0], step), np.arange(lo[1], hi[1], step), indexing="ij")
    grid = np.column_stack([gu.ravel(), gv.ravel()])
    grid = grid[hull.find_simplex(grid) >= 0]
    return grid[:, :1] * u + grid[:, 1:] * v + level * axis


def _fit_support_plane(points: np.ndarray, direction: np.ndarray, spacing: float) -> np.ndarray:
    """Refine an open side's direction to the plane of the scan's last points on it.

    On a turntable those points (where the object met the table) lie on one
    plane; its normal is the true axis, which a coarse direction misses by
    a few degrees. A ring too small or too curved to fit keeps ``direction``.
    """
    axis = direction
    for _ in range(3):  # each fit sees more of the ring, so it converges in a few steps
        height = points @ axis
        slab = points[height > np.quantile(height, 0.999) - 3.0 * spacing]
        if len(slab) < 20:
            return direction
        centred = slab - slab.mean(axis=0)
        _, singular, vt = np.linalg.svd(centred, full_matrices=False)
        normal = vt[2] if vt[2] @ direction > 0 else -vt[2]
        if singular[2] > 0.2 * singular[1] or normal @ direction < np.cos(np.radians(25.0)):
            return direction
        axis = normal / np.linalg.norm(normal)
    return axis


def _fibonacci_sphere(n: int) -> np.ndarray:
    i = np.arange(n) + 0.5
    z = 1.0 - 2.0 * i / n
    phi = np.pi * (1.0 + 5**0.5) * i
    r = np.sqrt(1.0 - z * z)
    return np.column_stack([r * np.cos(phi), r * np.sin(phi), z])


def _outward_normals(cloud: PointCloud, seed: int) -> np.ndarray:
    if cloud.normals is not None and np.isfinite(cloud.normals).all():
        normals = np.asarray(cloud.normals, dtype=np.float64)
        length = np.linalg.norm(normals, axis=1)
        if (length > 0.5).all():
            return normals / length[:, None]
    return estimate_normals(cloud.points)


def _poisson(points: np.ndarray, normals: np.ndarray, depth: int) -> trimesh.Trimesh:
    import open3d as o3d

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    pcd.normals = o3d.utility.Vector3dVector(normals)
    with quiet_open3d():
        mesh, _ = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(
            pcd, depth=depth, scale=1.1, linear_fit=False)
    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    faces = np.asarray(mesh.triangles, dtype=np.int64)
    if len(faces) == 0:
        raise ReflectionError("Poisson reconstruction produced no surface")
    return trimesh.Trimesh(vertices, faces, process=False)


def _largest_solid(mesh: trimesh.Trimesh) -> manifold3d.Manifold:
    """The mesh repaired into a manifold solid, spurious small pieces dropped."""
    mesh = _writable(mesh)
    if manifold_refusal(mesh) is not None:
        # Poisson output is usually a valid manifold as it is; repair only when not.
        try:
            mesh = repair_mesh(mesh).mesh
        except InputError as exc:
            raise ReflectionError(f"Poisson surface is not a closed volume ({exc.problem})") from exc
        refusal = manifold_refusal(_writable(mesh))
        if refusal is not None:
            raise ReflectionError(f"Poisson surface rejected by manifold3d ({refusal})")
    solid = to_manifold(_writable(mesh))
    pieces = solid.decompose()
    if len(pieces) > 1:
        sizes = [p.num_tri() for p in pieces]
        keep = [p for p, s in zip(pieces, sizes, strict=True) if s >= MIN_PIECE_FRACTION * max(sizes)]
        logger.debug("dropped %d spurious Poisson pieces", len(pieces) - len(keep))
        solid = manifold3d.Manifold.batch_boolean(keep, manifold3d.OpType.Add)
    return solid


def _writable(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    # manifold3d refuses read-only arrays, and it hands out read-only arrays.
    return trimesh.Trimesh(np.array(mesh.vertices), np.array(mesh.faces), process=False)


def _to_trimesh(solid: manifold3d.Manifold) -> trimesh.Trimesh:
    if solid.is_empty():
        raise ReflectionError("nothing left after closing the unseen side")
    return _writable(from_manifold(solid))


def _check(mesh: trimesh.Trimesh) -> None:
    checks = mesh_checks(mesh)
    if not checks.closed_volume:
        raise ReflectionError(f"reconstruction is not a closed volume ({checks.problem})")
