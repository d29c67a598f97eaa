"""The field a delta solid is the level set of, and the old model it is blended with.

One field on a grid round a changed region (:mod:`core.reflect.delta` takes
its positive part as the delta solid)::

    s(x) = w(x) * scan(x) + (1 - w(x)) * (model(x) -/+ lift)

where ``scan`` and ``model`` are signed distances (positive inside) to the
scanned patch (:class:`core.reflect.patch.SurfacePatch`) and to the old model
(:class:`ModelField`), and ``w`` is the footprint weight of
:func:`core.reflect.patch.footprint_weight`. Outside the footprint the field
is the model dilated (for removal) or eroded (for addition) by ``lift``, so
the delta cannot touch the model there even with the grid's interpolation
error; inside the footprint it is the scan. Unscanned gaps the region
encloses take the scan's shape too (:func:`unseen_inside`), and lines of
sight overrule both where the scanner looked through space.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from core.mesh.raycast import raycasting_scene, tensor
from core.reflect.patch import SurfacePatch, footprint_weight

if TYPE_CHECKING:
    import open3d as o3d  # imported where used: ~0.6 s in a fresh process

#: Grid cells by which the model is dilated/eroded outside a footprint.
LIFT_CELLS = 1.5
#: Directions (in the surface's tangent plane) looked along from an unscanned gap...
FILL_DIRECTIONS = 16
#: ...of which no more than this many in a row may meet neither the region
#: nor scanned surface: the gap must be enclosed (6 of 16 is a 135 degree
#: opening).
FILL_OPEN_RUN = 6
#: ...and at least this many must meet the region itself (4 of 16: a
#: quarter turn), so the gap borders the change and not only scanned surface.
FILL_REGION_DIRECTIONS = 4
#: Walk samples (feet x directions x steps) held at once: memory, not results.
WALK_SAMPLES = 1_000_000
#: Lines of sight are not used within this many cells of a scan point.
SIGHT_GUARD_CELLS = 1.0
#: Field value (in cells, on the empty side) given to a grid point a line
#: of sight passed: small, so the surface is put right at the point (the
#: line may have passed up to half a cell from it).
SIGHT_VALUE_CELLS = 0.1


class ModelField:
    """Signed distance (positive inside) and closest points of a watertight mesh."""

    def __init__(self, mesh: trimesh.Trimesh) -> None:
        self.mesh = mesh
        self._scene = raycasting_scene(np.asarray(mesh.vertices), np.asarray(mesh.faces))
        self._face_normals = np.asarray(mesh.face_normals, dtype=np.float64)

    def _tensor(self, points: np.ndarray) -> o3d.core.Tensor:
        return tensor(np.asarray(points, dtype=np.float32).reshape(-1, 3))

    def signed_distance(self, points: np.ndarray) -> np.ndarray:
        """``(n,)`` signed distance of ``(n, 3)`` points, positive inside."""
        sd = self._scene.compute_signed_distance(self._tensor(points)).numpy()
        return -sd.astype(np.float64)

    def closest(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Closest surface points ``(n, 3)`` and outward normals there ``(n, 3)``."""
        result = self._scene.compute_closest_points(self._tensor(points))
        feet = result["points"].numpy().astype(np.float64)
        face = result["primitive_ids"].numpy().astype(np.int64)
        return feet, self._face_normals[face]


@dataclass(frozen=True)
class DeltaSpec:
    """Where and how finely to build one region's delta solid.

    Attributes
    ----------
    kind : str
        ``"removed"`` or ``"added"``.
    region_feet : (r, 3) float64
        Closest model points of the region's scan points (the footprint).
    lower, upper : (3,) float64
        Corners of the grid box.
    cell : float
        Grid spacing (model units).
    full_radius, band : float
        Footprint weight: 1 within ``full_radius`` of a foot point, falling to
        0 over ``band`` further; for a removed region likewise round its own
        points themselves, so the scan decides next to them wherever the
        closest old surface is (deep in a slot).
    reach : float
        How far from the old surface the delta may extend (deeper than the
        region's largest depth), so a nearest-plane guess on the far side of
        a thin part can never cut through it.
    fill_radius, empty_radius : float
        Unscanned gaps at the footprint: a place on the old surface with no
        scan point within ``empty_radius``, a region foot point within
        ``fill_radius``, and enclosed by the region and scanned surface (see
        :func:`unseen_inside`) takes the scan's shape too. That is the
        bottom of a slot or a dimple that no view saw, or the strip a wall
        shadowed: what was seen around it says the material is gone. For
        an added region the same test finds the old surface the addition
        now covers (the root of a glued-on handle, where no scan point can
        lie), so the new material reaches down to it (0 turns this off).
    sight_margin : float
        Lines of sight (see :mod:`core.points.freespace`) are used from this far
        short of their points on.
    """

    kind: str
    region_feet: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    cell: float
    full_radius: float
    band: float
    reach: float
    fill_radius: float = 0.0
    empty_radius: float = 0.0
    sight_margin: float = 0.0


def delta_field(spec: DeltaSpec, patch: SurfacePatch, model: ModelField,
                 grid: np.ndarray, region_patch: SurfacePatch | None = None,
                 empty: np.ndarray | None = None, model_sd: np.ndarray | None = None) -> np.ndarray:
    """The delta's field at grid points: positive inside the delta solid.

    ``empty`` (q,) bool marks grid points lines of sight crossed;
    ``model_sd`` (q,) is the model's signed distance there, if known.
    """
    if model_sd is None:
        model_sd = model.signed_distance(grid)
    feet, foot_normals = model.closest(grid)
    weight = footprint_weight(feet, spec.region_feet, full_radius=spec.full_radius, band=spec.band)
    if region_patch is not None and spec.kind == "removed":
        # Near the region's own points the scan decides, whatever the foot:
        # deep in a slot the closest old surface may be another face,
        # outside the footprint. (Under an addition the gap fill below
        # covers its root; there the points' own neighbourhood would also
        # take in the unseen side's guesses.)
        weight = np.maximum(weight, footprint_weight(grid, region_patch.points, full_radius=spec.full_radius,
                                                     band=spec.band))
    gap = np.zeros(len(grid), dtype=bool)
    if spec.fill_radius > 0 and spec.empty_radius > 0:
        gap = unseen_inside(spec, patch, model, feet, foot_normals)
        weight[gap] = 1.0
    if empty is not None and empty.any():
        # Near scanned points the points themselves say where the surface is;
        # lines grazing past them into the voxels around would shave it.
        candidates = np.flatnonzero(empty)
        clear, _ = patch.tree.query(grid[candidates], k=1, distance_upper_bound=SIGHT_GUARD_CELLS * spec.cell,
                                   workers=-1)
        empty = np.zeros_like(empty)
        empty[candidates[~np.isfinite(clear)]] = True
    lift = LIFT_CELLS * spec.cell
    inside = weight > 0
    scan_sd = np.zeros(len(grid))
    scan_sd[inside] = patch.signed_distance(grid[inside])
    if region_patch is not None and gap.any():
        scan_sd[gap] = region_patch.signed_distance(grid[gap])
    if spec.kind == "removed":
        # New material = scan inside the footprint, the model dilated outside.
        new_sd = weight * scan_sd + (1.0 - weight) * (model_sd + lift)
        field = -new_sd
        if empty is not None:
            # Old material a line of sight went through is gone. Only well
            # inside the old surface: a grazing line is not evidence there.
            seen_through = empty & (model_sd > SIGHT_GUARD_CELLS * spec.cell)
            field[seen_through] = np.maximum(field[seen_through], SIGHT_VALUE_CELLS * spec.cell)
        # Never deeper than the region's reach below the old surface.
        return np.minimum(field, spec.reach - model_sd)
    new_sd = weight * scan_sd + (1.0 - weight) * (model_sd - lift)
    if empty is not None:
        seen_through = empty & (model_sd < 0.0)
        new_sd[seen_through] = np.minimum(new_sd[seen_through], -SIGHT_VALUE_CELLS * spec.cell)
    return np.minimum(new_sd, spec.reach + model_sd)


def unseen_inside(spec: DeltaSpec, patch: SurfacePatch, model: ModelField, feet: np.ndarray,
                   foot_normals: np.ndarray) -> np.ndarray:
    """Grid points whose foot is an unscanned gap enclosed by the region and by scanned surface.

    Two kinds of gap count. One has the region on every side (the floor of
    a slot between its two scanned walls, the bottom of a hole). The other
    lies between the region and surface the scan did see (the strip of a
    slot's floor in the shadow of a wall no view saw, and the wall itself):
    had the old surface still been there, the views that saw both sides
    would have seen it too. A gap that opens onto more unscanned surface
    (a side the scanner could not see, the face on the turntable) is left
    alone. Under an added region only the first kind counts: the old
    surface the addition covers (a handle's root) has the addition all
    round it. "Every side": walking over the old surface from the gap in each
    of :data:`FILL_DIRECTIONS` directions, a region foot point or a scanned
    point is met within ``fill_radius`` in all but a narrow opening, and
    the region itself in at least :data:`FILL_REGION_DIRECTIONS` of them.

    Parameters
    ----------
    feet, foot_normals : (q, 3) float
        Closest model points of the grid points and the outward normals there.

    Returns
    -------
    (q,) bool
    """
    unseen = np.zeros(len(feet), dtype=bool)
    tree = cKDTree(spec.region_feet)
    gap_region, _ = tree.query(feet, k=1, distance_upper_bound=spec.fill_radius, workers=-1)
    near = np.flatnonzero(np.isfinite(gap_region))
    if len(near) == 0:
        return unseen
    gap_scan, _ = patch.tree.query(feet[near], k=1, distance_upper_bound=spec.empty_radius, workers=-1)
    near = near[~np.isfinite(gap_scan)]
    if len(near) == 0:
        return unseen
    # Many grid points (a column above one place) share a foot: test each
    # distinct foot, to a fraction of a cell, once.
    keys = np.round(feet[near] / (0.5 * spec.cell)).astype(np.int64)
    _, first, inverse = np.unique(keys, axis=0, return_index=True, return_inverse=True)
    origin, normal = feet[near[first]], foot_normals[near[first]]
    hit = max(spec.full_radius, 0.5 * spec.cell)
    steps = np.arange(hit, spec.fill_radius + hit, hit)
    # Feet in chunks, so the walk's samples held at once stay bounded
    # (a dense scan has many feet and short steps): each foot is judged alone.
    per_chunk = max(1, WALK_SAMPLES // (FILL_DIRECTIONS * len(steps)))
    enclosed = np.concatenate([
        _enclosed(spec, patch, model, tree, origin[i:i + per_chunk], normal[i:i + per_chunk], steps, hit)
        for i in range(0, len(origin), per_chunk)])
    unseen[near] = enclosed[inverse.reshape(-1)]
    return unseen


def _enclosed(spec: DeltaSpec, patch: SurfacePatch, model: ModelField, tree: cKDTree, origin: np.ndarray,
              normal: np.ndarray, steps: np.ndarray, hit: float) -> np.ndarray:
    """``(f,)`` bool: the walks from these feet (``(f, 3)`` and their normals) find the gap enclosed.

    The walk goes out one step at a time, and a direction stops once it
    has met the region: what lies beyond cannot change its verdict. Most
    of the cost is projecting the walk onto the model (a glued handle's
    root: 20 steps of 16 directions from thousands of feet), and most
    directions round a gap meet the region within a few steps.
    """
    # A tangent basis per foot.
    helper = np.where(np.abs(normal[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    u = np.cross(normal, helper)
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    v = np.cross(normal, u)
    angles = 2.0 * np.pi * np.arange(FILL_DIRECTIONS) / FILL_DIRECTIONS
    direction = (np.cos(angles)[None, :, None] * u[:, None, :]
                 + np.sin(angles)[None, :, None] * v[:, None, :])  # (f, d, 3)
    shape = (len(origin), FILL_DIRECTIONS)
    region = np.zeros(shape, dtype=bool)
    scanned = np.zeros(shape, dtype=bool)
    walking = np.ones(len(origin), dtype=bool)
    for step in steps:
        foot, way = np.nonzero(~region & walking[:, None])
        if len(foot) == 0:
            break
        # Back onto the old surface, so the walk follows a curved part.
        on_surface, _ = model.closest(origin[foot] + step * direction[foot, way])
        met, _ = tree.query(on_surface, k=1, distance_upper_bound=hit, workers=-1)
        region[foot, way] = np.isfinite(met)
        if spec.kind != "added":
            # Scanned surface matters only where the region is not met.
            look = ~region[foot, way] & ~scanned[foot, way]
            seen, _ = patch.tree.query(on_surface[look], k=1, distance_upper_bound=spec.empty_radius,
                                       workers=-1)
            scanned[foot[look], way[look]] = np.isfinite(seen)
        # A further step only ever adds to what is met, so a foot already
        # enclosed stays so: it walks no more (most feet under a handle's
        # root are enclosed within a few steps of the 20).
        walking &= ~_is_enclosed(spec, region, scanned)
    return _is_enclosed(spec, region, scanned)


def _is_enclosed(spec: DeltaSpec, region: np.ndarray, scanned: np.ndarray) -> np.ndarray:
    """``(f,)`` bool: the directions met so far (``(f, d)`` each) enclose the foot."""
    # Under an addition only the addition itself may enclose a gap: an
    # unscanned strip beside it (its shadow) may be old surface still.
    bounded = region if spec.kind == "added" else region | scanned
    return (_longest_open_run(bounded) <= FILL_OPEN_RUN) & (region.sum(axis=1) >= FILL_REGION_DIRECTIONS)


def _longest_open_run(covered: np.ndarray) -> np.ndarray:
    """``(f,)`` longest run of False, cyclically, in each row of ``(f, d)`` bool."""
    count, d = covered.shape
    longest = np.zeros(count, dtype=np.int64)
    run = np.zeros(count, dtype=np.int64)
    # Twice round the circle, so a run through the start is counted whole.
    for j in range(2 * d):
        run = np.where(covered[:, j % d], 0, run + 1)
        longest = np.maximum(longest, np.minimum(run, d))
    return longest
