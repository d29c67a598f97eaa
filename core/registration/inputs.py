"""Registration's inputs: usable points, the scales every distance derives from, models sampled.

Units and scale come from the data (the bunny is in metres, the knight in
millimetres): ``size`` is the larger bounding diagonal, ``spacing`` the
larger median nearest-neighbour gap, ``noise`` the larger plane-fit
residual, and the three voxel grids follow from them.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from core.errors import InputError
from core.points.kdtree import KDTree
from core.points.sampling import bounding_diagonal, sample_mesh, surface_stats
from core.types import Geometry, PointCloud

# -- tolerances, all relative to the data's scale, in one place ---------------
#: Fewest points either cloud may have.
MIN_POINTS = 30
#: Coarse voxel = object size / this (a few hundred to a few thousand points).
COARSE_DIVISIONS = 40
#: Middle voxel = object size / this.
MIDDLE_DIVISIONS = 100
#: Fine voxel = object size / this, but never below the point spacing or
#: ``NOISE_VOXELS`` times the range noise.
FINE_DIVISIONS = 200
#: The fine voxel is at least this many times the measured range noise.
NOISE_VOXELS = 2.5
#: Final inlier distance, in fine voxels (a voxel grid's nearest neighbour
#: on a surface is up to ~0.7 voxel away even when aligned perfectly).
INLIER_VOXELS = 2.0
#: A cloud whose spread across a principal direction is within this many
#: times its own plane-fit noise is flat in that direction: a plane (or a
#: line) leaves its pose within itself undetermined. A plane with noise
#: sigma spreads sigma across; a plate of thickness t scanned on both sides
#: spreads t / 2, so it counts as flat only when its sides are within a few
#: noise widths of each other, where no scan could tell them apart.
FLAT_NOISE_RATIO = 3.0
#: Relative floor for exactly flat data (a line or plane written out in
#: floating point spreads ~1e-16 of its size across).
FLAT_RELATIVE = 1e-9
#: Largest coordinate magnitude accepted (see :data:`core.io.files.MAX_COORDINATE`).
MAX_COORDINATE = 1e6
#: Points the principal spread is measured on (a random subset).
SPREAD_POINTS = 20000


@dataclass(frozen=True)
class Scales:
    """Lengths (data units) the registration's distances derive from.

    Attributes
    ----------
    size : float
        Larger bounding diagonal of the two clouds.
    spacing, noise : float
        Larger median neighbour gap and plane-fit residual of the two.
    coarse, middle, fine : float
        Voxel edges of the three grids.
    """

    size: float
    spacing: float
    noise: float
    coarse: float
    middle: float
    fine: float

    @property
    def inlier(self) -> float:
        """Distance within which a point counts as matched, before any widening for noise."""
        return INLIER_VOXELS * self.fine


def derive_scales(src: np.ndarray, tgt: np.ndarray, *, target_tree: KDTree | None = None,
                  sources: tuple[Path | None, Path | None] = (None, None)) -> Scales:
    """The :class:`Scales` of two ``(n, 3)`` and ``(m, 3)`` clouds.

    ``target_tree``, when given, is a kd-tree over ``tgt`` to measure it with;
    ``sources`` are the files the clouds came from, named in errors.

    Raises
    ------
    InputError
        Either cloud's points coincide, lie on a line or in a plane.
    """
    for role, points, path in (("source", src, sources[0]), ("target", tgt, sources[1])):
        if not bounding_diagonal(points) > 0:
            raise InputError(f"all {role} points coincide: nothing to align", path)
    size = max(bounding_diagonal(src), bounding_diagonal(tgt))
    (src_spacing, src_noise), (tgt_spacing, tgt_noise) = surface_stats(src), surface_stats(tgt, tree=target_tree)
    check_spread(src, src_noise, "source", sources[0])
    check_spread(tgt, tgt_noise, "target", sources[1])
    spacing, noise = max(src_spacing, tgt_spacing), max(src_noise, tgt_noise)
    # A grid finer than the noise would fit normals (and ICP) to the noise.
    fine = max(size / FINE_DIVISIONS, spacing, NOISE_VOXELS * noise)
    middle = max(size / MIDDLE_DIVISIONS, 1.5 * fine)
    coarse = max(size / COARSE_DIVISIONS, 1.5 * middle)
    return Scales(size=size, spacing=spacing, noise=noise, coarse=coarse, middle=middle, fine=fine)


def check_spread(points: np.ndarray, noise: float, role: str, path: Path | None) -> None:
    """Refuse ``(n, 3)`` points that coincide, lie on a line or in a plane (see :data:`FLAT_NOISE_RATIO`).

    ``noise`` is the cloud's plane-fit residual (:func:`core.points.sampling.surface_stats`).
    """
    if len(points) > SPREAD_POINTS:
        rng = np.random.default_rng(0)
        points = points[rng.choice(len(points), SPREAD_POINTS, replace=False)]
    centred = points - points.mean(axis=0)
    # Principal standard deviations, largest first.
    spread = np.linalg.svd(centred, compute_uv=False) / np.sqrt(len(points))
    floor = FLAT_NOISE_RATIO * noise + FLAT_RELATIVE * spread[0]
    if spread[0] <= floor:
        raise InputError(f"all {role} points coincide: nothing to align", path)
    if spread[1] <= floor:
        raise InputError(f"all {len(points)} {role} points lie on a line (spread across it "
                         f"{spread[1]:.3g}, noise {noise:.3g}): no pose can be found from a line", path)
    if spread[2] <= floor:
        raise InputError(f"all {role} points lie in a plane (thickness {spread[2]:.3g}, noise "
                         f"{noise:.3g}): a plane leaves the pose within it undetermined", path)


def usable_points(cloud: PointCloud, exclude: np.ndarray | None,
                  role: str) -> tuple[np.ndarray, np.ndarray | None]:
    """A cloud's ``(n, 3)`` points and normals (None when absent or unusable), masked points left out.

    Raises
    ------
    InputError
        Wrong shape, a bad mask, non-finite coordinates, fewer than ``MIN_POINTS`` points.
    """
    points = np.asarray(cloud.points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise InputError(f"{role} points must be (n, 3), got {points.shape}", cloud.source)
    normals = None if cloud.normals is None else np.asarray(cloud.normals, dtype=np.float64)
    if exclude is not None:
        exclude = np.asarray(exclude)
        if exclude.dtype != bool or exclude.shape != (len(points),):
            raise InputError(f"exclude_source must be a ({len(points)},) bool mask, got "
                             f"{exclude.dtype} {exclude.shape}", cloud.source)
        points = points[~exclude]
        normals = None if normals is None else normals[~exclude]
    if not np.isfinite(points).all():
        raise InputError(f"{role} has NaN or infinite coordinates", cloud.source)
    largest = float(np.abs(points).max(initial=0.0))
    if largest > MAX_COORDINATE:
        raise InputError(f"{role} coordinates up to {largest:.3g}, beyond any physical size", cloud.source)
    if len(points) < MIN_POINTS:
        raise InputError(f"only {len(points)} {role} points, registration needs at least {MIN_POINTS}",
                         cloud.source)
    if normals is not None and (normals.shape != points.shape or not np.isfinite(normals).all()):
        normals = None  # unusable normals are re-estimated rather than trusted
    return points, normals


def model_size(geometry: Geometry) -> float:
    """Bounding diagonal of a mesh model (0 when it holds no mesh)."""
    if geometry.mesh is not None:
        return float(np.linalg.norm(geometry.mesh.extents))
    return 0.0


def sample_model(geometry: Geometry, density: float, seed: int) -> PointCloud:
    """A mesh or B-rep model sampled at ``density`` points per unit area, with face normals."""
    if geometry.kind == "brep":
        # OCP is heavy and optional: imported only for a STEP model.
        from core.cad.sampling import sample_brep

        sample = sample_brep(geometry.brep, density=density, count=None, seed=seed)
    elif geometry.mesh is not None:
        sample = sample_mesh(geometry.mesh, density=density, seed=seed)
    else:
        raise InputError("holds neither a point cloud nor a model", geometry.path)
    return PointCloud(points=sample.points, normals=sample.normals,
                      fields={"face_id": sample.face_index}, source=geometry.path)


def reference_spacing(cloud: PointCloud, role: str) -> float:
    """The spacing a model is sampled to match, from a cloud checked first (it may be degenerate).

    Points saved twice give a nearest-neighbour gap of 0: the gap between
    distinct points is meant.
    """
    points, _ = usable_points(cloud, None, role)
    spacing, noise = surface_stats(points)
    if not spacing > 0:
        points = np.unique(points, axis=0)
        spacing, noise = surface_stats(points)
    check_spread(points, noise, role, cloud.source)
    return spacing
