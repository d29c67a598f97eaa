"""Turning a model into points (the paper's step 1) and measuring clouds."""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from core.errors import InputError
from core.points.kdtree import KDTree
from core.types import PointCloud

if TYPE_CHECKING:
    import trimesh  # imported where used: it costs 0.4 s to import

#: Peak bytes :func:`sample_mesh` holds per point drawn: the (n, 3, 3) corner
#: gather (72), points, normals and their temporaries (~120), face indices,
#: barycentric draws (~40), rounded up.
SAMPLE_BYTES_PER_POINT = 256


@dataclass(frozen=True)
class SurfaceSample:
    """Points drawn from a model's surface: a mesh's triangles or a B-rep's faces.

    Attributes
    ----------
    points : (n, 3) float64
        In the model's units (mm for a B-rep).
    normals : (n, 3) float64
        Unit normals pointing out of the material: the normal of the
        triangle, or of the B-rep face's surface at the point.
    face_index : (n,) int64
        The face each point lies on: a triangle index, or a B-rep face id
        (:func:`core.cad.faces.face_list`).
    """

    points: np.ndarray
    normals: np.ndarray
    face_index: np.ndarray

    def as_cloud(self) -> PointCloud:
        return PointCloud(points=self.points, normals=self.normals, fields={"face_id": self.face_index})


def sample_mesh(mesh: trimesh.Trimesh, *, density: float | None = None, count: int | None = None,
                seed: int = 0) -> SurfaceSample:
    """Area-weighted uniform random points on a mesh's surface.

    Parameters
    ----------
    mesh : trimesh.Trimesh
    density : float, optional
        Points per unit area (the mesh's own units squared).
    count : int, optional
        Exact number of points. Give exactly one of ``density`` and ``count``.
    seed : int
        Same seed, same mesh: same points.

    Returns
    -------
    SurfaceSample
    """
    if (density is None) == (count is None):
        raise ValueError("give exactly one of density and count")
    with np.errstate(all="ignore"):  # overflowing coordinates give inf areas: refused below
        areas = np.asarray(mesh.area_faces, dtype=np.float64)
        total = float(areas.sum())
    if not np.isfinite(total):
        raise InputError("mesh surface area is not finite (coordinates overflow)")
    if total <= 0:
        raise InputError("mesh has zero surface area (every triangle degenerate)")
    if density is not None:
        if not (density > 0 and np.isfinite(density)):
            raise ValueError(f"density must be positive, got {density}")
        wanted = density * total
        if wanted > np.iinfo(np.int64).max:
            raise InputError(f"density {density:.3g} on an area of {total:.3g} asks for {wanted:.3g} points")
        count = max(1, round(wanted))
    assert count is not None
    if count <= 0:
        raise ValueError(f"count must be positive, got {count}")
    check_sample_memory(count)
    try:
        return _draw(mesh, areas, total, count, seed)
    except MemoryError:
        raise InputError(f"{count} points do not fit in memory") from None


def check_sample_memory(count: int) -> None:
    """Raise :class:`InputError` when drawing ``count`` points would need more memory than is free.

    The bound is the memory the system reports available (``MemAvailable``),
    so a count that would push the machine into swap or the OOM killer is
    refused up front with one line instead of failing half-way.
    """
    needed = count * SAMPLE_BYTES_PER_POINT
    available = available_memory_bytes()
    if available is not None and needed > available:
        raise InputError(f"{count} points need about {needed / 2**30:.3g} GiB, "
                         f"{available / 2**30:.3g} GiB of memory is available")


def available_memory_bytes() -> int | None:
    """Memory the system can give this process without swapping, or None where unknown."""
    try:
        with open("/proc/meminfo", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return None


def _draw(mesh: trimesh.Trimesh, areas: np.ndarray, total: float, count: int, seed: int) -> SurfaceSample:
    rng = np.random.default_rng(seed)
    cumulative = np.cumsum(areas)
    face = np.searchsorted(cumulative, rng.random(count) * total, side="right")
    face = np.minimum(face, len(areas) - 1)
    tri = np.asarray(mesh.triangles, dtype=np.float64)[face]
    # Uniform barycentric coordinates: reflect samples that fall outside the triangle.
    u, v = rng.random(count), rng.random(count)
    outside = u + v > 1.0
    u[outside], v[outside] = 1.0 - u[outside], 1.0 - v[outside]
    points = tri[:, 0] + u[:, None] * (tri[:, 1] - tri[:, 0]) + v[:, None] * (tri[:, 2] - tri[:, 0])
    normals = np.asarray(mesh.face_normals, dtype=np.float64)[face]
    return SurfaceSample(points=points, normals=normals, face_index=face.astype(np.int64))


def point_spacing(points: np.ndarray, *, sample: int = 2000, seed: int = 0) -> float:
    """Median distance from a point to its nearest neighbour.

    Parameters
    ----------
    points : (n, 3) float
    sample : int
        At most this many query points are used, so it is cheap on big clouds.
    """
    return surface_stats(points, sample=sample, seed=seed)[0]


def surface_noise(points: np.ndarray, *, k: int = 16, sample: int = 1000, seed: int = 0) -> float:
    """Median RMS distance of a point's ``k`` neighbours to their best-fit plane.

    On a smooth surface sampled densely this is the scanner's range noise
    (curvature adds a little; the median ignores edges and corners).

    Parameters
    ----------
    points : (n, 3) float
    k : int
        Neighbourhood size.
    sample : int
        At most this many neighbourhoods are fitted.
    """
    return surface_stats(points, k=k, sample=sample, seed=seed)[1]


def surface_stats(points: np.ndarray, *, k: int = 16, sample: int = 1000,
                  seed: int = 0, tree: KDTree | None = None) -> tuple[float, float]:
    """Point spacing and surface noise (see those functions) from one kd-tree.

    ``tree``, when given, is a :class:`core.points.kdtree.KDTree` over ``points``
    (the caller keeps it for later queries).

    Returns
    -------
    spacing : float
        Median nearest-neighbour distance over ``sample`` query points.
    noise : float
        Median RMS plane-fit residual of their ``k`` nearest neighbours.
    """
    points = np.asarray(points, dtype=np.float64)
    if len(points) < 2:
        return 0.0, 0.0
    k = max(2, min(k, len(points)))
    tree = tree if tree is not None else KDTree(points)
    rng = np.random.default_rng(seed)
    query = points[random_subset(len(points), sample, rng, ordered=False)]
    dist, idx = tree.query(query, k=k)
    spacing = float(np.median(dist[:, 1]))
    if k < 4:
        return spacing, 0.0
    patches = points[idx]                                    # (s, k, 3)
    centred = patches - patches.mean(axis=1, keepdims=True)
    # Smallest eigenvalue of the patch covariance = mean squared distance to the plane.
    smallest = np.linalg.eigvalsh(np.einsum("ski,skj->sij", centred, centred) / k)[:, 0]
    return spacing, float(np.median(np.sqrt(np.maximum(smallest, 0.0))))


def random_subset(count: int, limit: int, rng: np.random.Generator, *,
                  ordered: bool = True) -> np.ndarray:
    """Indices of at most ``limit`` of ``count`` items, drawn at random without replacement.

    Parameters
    ----------
    count : int
        Items to choose from.
    limit : int
        Most indices returned.
    rng : numpy.random.Generator
        Drawn from only when ``count > limit`` (one ``rng.choice`` call), so
        a small cloud leaves the generator's state as it was.
    ordered : bool
        Return the indices sorted (the items keep their original order);
        False: in the order drawn.

    Returns
    -------
    (min(count, limit),) int64
        ``arange(count)`` when ``count <= limit``.
    """
    if count <= limit:
        return np.arange(count)
    pick = rng.choice(count, limit, replace=False)
    return np.sort(pick) if ordered else pick


def bounding_diagonal(points: np.ndarray) -> float:
    """Length of the axis-aligned bounding box's diagonal of ``(n, 3)`` points."""
    points = np.asarray(points)
    return float(np.linalg.norm(points.max(axis=0) - points.min(axis=0)))


def density_for_spacing(spacing: float) -> float:
    """Points per unit area that give a mean nearest-neighbour gap of ``spacing``."""
    # A Poisson disc on a surface: mean NN gap ~ 0.5 / sqrt(density).
    return 0.25 / max(spacing, 1e-12) ** 2
