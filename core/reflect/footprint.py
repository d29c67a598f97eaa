"""One region's footprint: where its delta is built, on what points, and how well the rim was seen.

Lengths derive from the scan's point spacing. The footprint is the
region's closest points on the old surface (its *feet*); the delta's grid
box holds the region, its feet and a margin for the footprint's fall-off
(:class:`core.reflect.field.DeltaSpec`). The patch is every scan point in
the box and a rim round it, its normals oriented by the model where the
rim lies on the old surface (:mod:`core.reflect.patch`). The rim check says
how much of the old surface in a ring round the footprint no scan point
covers: a change that goes on where the scanner did not look.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from core.reflect.delta import MAX_GRID_POINTS
from core.reflect.field import DeltaSpec, ModelField
from core.reflect.patch import MIN_PATCH_POINTS, SurfacePatch, orient_like_model, refit_normals

#: Footprint weight is 1 within this many scan spacings of a region's foot points...
FULL_RADIUS_SPACINGS = 2.5
#: ...and falls to 0 over this many more.
BAND_SPACINGS = 3.0
#: The delta may reach this many spacings deeper than the region's deepest point.
REACH_SPACINGS = 4.0
#: A place on the old surface with no scan point this many spacings away
#: is unseen; near a region (within its depth) it takes the scan's shape.
EMPTY_SPACINGS = 3.0
#: Grid cell of a delta solid, in scan spacings: overlapping views make
#: scans denser than their noise lets a surface be resolved.
CELL_SPACINGS = 2.0
#: Unchanged scan points within this many spacings of the box are patch rim.
RIM_SPACINGS = 4.0
#: The ring round a region's footprint, in footprint radii (full + band).
RIM_RING_RADII = 1.0
#: Lines of sight count as free space from this many spacings short of
#: their points (range noise, a surface's blur; see :mod:`core.points.freespace`).
SIGHT_MARGIN_SPACINGS = 3.0


def delta_inputs(kind: str, mask: np.ndarray, points: np.ndarray, normals: np.ndarray,
                 finite: np.ndarray, model: ModelField,
                 spacing: float) -> tuple[DeltaSpec, SurfacePatch, SurfacePatch | None]:
    """One region's delta inputs: the grid box and footprint, the oriented patch, its own points.

    Parameters
    ----------
    kind : str
        ``"removed"`` or ``"added"``.
    mask : (n,) bool
        The region's scan points.
    points, normals : (n, 3) float64
        The whole scan in the model's frame, and its unit normals.
    finite : (n,) bool
        Points with finite coordinates.
    model : ModelField
        The old model.
    spacing : float
        Scan point spacing.

    Returns
    -------
    spec : DeltaSpec
    patch : SurfacePatch
        Every scan point in the grid box and a rim round it, normals oriented like the model's.
    region_patch : SurfacePatch or None
        The region's own points of ``patch`` (None when too few).
    """
    region_points = points[mask]
    feet, _ = model.closest(region_points)
    depth = float(np.abs(model.signed_distance(region_points)).max())
    full_radius = FULL_RADIUS_SPACINGS * spacing
    band = BAND_SPACINGS * spacing
    both = np.vstack([region_points, feet])
    cell = CELL_SPACINGS * spacing
    margin = full_radius + band + 2.0 * cell
    lower, upper = both.min(axis=0) - margin, both.max(axis=0) + margin
    # Keep the grid bounded: big regions get a coarser cell. The grid has up to
    # (upper - lower) / cell + 4 points an axis (core.reflect.delta pads by a cell below
    # and two above), and a coarser cell widens the margin, so settle it in turns.
    for _ in range(8):
        cells = float(np.prod((upper - lower) / cell + 4.0))
        if cells <= MAX_GRID_POINTS:
            break
        cell *= (cells / (0.9 * MAX_GRID_POINTS)) ** (1.0 / 3.0)
        margin = full_radius + band + 2.0 * cell
        lower, upper = both.min(axis=0) - margin, both.max(axis=0) + margin
    rim = RIM_SPACINGS * spacing
    near = finite & np.all((points >= lower - rim) & (points <= upper + rim), axis=1)
    patch_points = points[near]
    patch_normals = refit_normals(patch_points, normals[near])
    # The rim's points lie on the old surface, so the model says which way is out.
    _, model_normals = model.closest(patch_points)
    unchanged = ~mask[near] & (np.abs(model.signed_distance(patch_points)) < 2.0 * spacing)
    patch_normals = orient_like_model(patch_points, patch_normals, model_normals, unchanged)
    patch = SurfacePatch(points=patch_points, normals=patch_normals, spacing=spacing)
    own = mask[near]
    region_patch = (SurfacePatch(points=patch_points[own], normals=patch_normals[own], spacing=spacing)
                    if own.sum() >= MIN_PATCH_POINTS else None)
    fill_radius = max(2.0 * depth, full_radius + band)
    if kind == "added":
        # The old surface an addition covers lies among its own feet: a
        # walk that has crossed the whole footprint has left it. (A handle's
        # height is its depth: 2 x 19 mm walks from every unseen place on a
        # 27 mm part, the underside on the table included, were 12 of 33 s.)
        across = 2.0 * float(np.linalg.norm(feet - feet.mean(axis=0), axis=1).max())
        fill_radius = min(fill_radius, max(across + full_radius, full_radius + band))
    spec = DeltaSpec(kind=kind, region_feet=feet, lower=lower, upper=upper, cell=cell,
                     full_radius=full_radius, band=band, reach=depth + REACH_SPACINGS * spacing,
                     fill_radius=fill_radius,
                     empty_radius=EMPTY_SPACINGS * spacing,
                     sight_margin=SIGHT_MARGIN_SPACINGS * spacing)
    return spec, patch, region_patch


def rim_unseen(spec: DeltaSpec, surface: np.ndarray, scanned: cKDTree) -> float:
    """Share of the old surface just outside a region's footprint with no scan point near.

    Parameters
    ----------
    surface : (s, 3) float
        Samples of the old model's surface.
    scanned : cKDTree
        All scan points.
    """
    reach = spec.full_radius + spec.band
    box = np.all((surface >= spec.lower - reach) & (surface <= spec.upper + reach), axis=1)
    candidates = surface[box]
    if len(candidates) == 0:
        return float("nan")
    gap, _ = cKDTree(spec.region_feet).query(candidates, k=1, workers=-1)
    ring = candidates[(gap > reach) & (gap <= (1.0 + RIM_RING_RADII) * reach)]
    if len(ring) == 0:
        return float("nan")
    near, _ = scanned.query(ring, k=1, distance_upper_bound=spec.empty_radius, workers=-1)
    return float(np.mean(~np.isfinite(near)))
