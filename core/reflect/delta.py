"""Delta solids: the material one changed region removed or added, and the booleans.

For a removed region the delta is the space that is *outside* the new
(scanned) surface within the region's footprint; for an added region it is
the space *inside* it. Subtracting (or adding) it with manifold3d changes
the model only where the delta reaches it, so every triangle away from the
change is kept exactly, sharp edges included, and the new surface meets the
old one along an exact intersection curve: no seam, no hole.

The delta is extracted as a level set (manifold3d's marching tetrahedra,
which always returns a manifold) of one field on a grid around the region,
the scanned surface inside the region's footprint blended into the old
model, dilated or eroded by ``lift``, outside it (:mod:`core.reflect.field`).
``lift`` is a couple of grid cells: the price is that the last ``lift`` of
depth at a region's rim, where the change fades out, is not carried over.
Here the field is cleaned of pinholes and threads, closed at the grid's box
and turned into a solid.
"""

from __future__ import annotations

import logging

import manifold3d
import numpy as np
from scipy import ndimage

from core.points.freespace import LinesOfSight
from core.reflect.field import DeltaSpec, ModelField, delta_field
from core.reflect.patch import SurfacePatch

logger = logging.getLogger(__name__)

#: Holes and threads up to about twice this many cells across are cleaned up.
SPECK_CELLS = 1
#: Field value (in cells) given to grid points the topology clean-up flips.
SPECK_VALUE_CELLS = 0.1
#: At most this many grid points per region (a few seconds of level set here).
MAX_GRID_POINTS = 400_000


def delta_solid(spec: DeltaSpec, patch: SurfacePatch, model: ModelField,
                region_patch: SurfacePatch | None = None,
                sight: LinesOfSight | None = None) -> manifold3d.Manifold:
    """The region's delta as a closed manifold solid (possibly empty).

    ``region_patch``, the region's own scan points without the unchanged
    rim, gives the new surface under unscanned gaps (see
    :func:`core.reflect.field.unseen_inside`): the carve's floor carries on under the gap
    up to the scanned surface, instead of the rim's plane reaching over it.

    ``sight``, the scan's lines of sight, overrules the points where they
    cannot speak: space the scanner looked through holds no material, so an
    added region's delta never reaches into it (the underside of a handle
    no view saw is not bulged out by the side walls' tangent planes) and a
    removed region's delta takes the old material in it, down to the
    region's reach.

    Returns
    -------
    manifold3d.Manifold
        Removed material to subtract, or added material to unite.
    """
    if spec.kind not in ("removed", "added"):
        raise ValueError(f"kind must be 'removed' or 'added', got {spec.kind!r}")
    axes = [np.arange(lo - spec.cell, hi + 2 * spec.cell, spec.cell)
            for lo, hi in zip(spec.lower, spec.upper, strict=True)]
    shape = tuple(len(a) for a in axes)
    if int(np.prod(shape)) > MAX_GRID_POINTS:
        raise ValueError(f"delta grid {shape} exceeds {MAX_GRID_POINTS} points; use a coarser cell")
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    empty = None
    if sight is not None and len(sight.points):
        crossed = sight.crossed(axes, margin=spec.sight_margin)
        if spec.kind == "removed":
            # Free space taken out of old material counts only where its
            # neighbours are free too: a line grazing a wall no point lies on
            # marks single grid points just inside it, pitting it with pinholes.
            crossed = ndimage.binary_erosion(crossed, structure=ndimage.generate_binary_structure(3, 1))
        empty = crossed.reshape(-1)
    model_sd = model.signed_distance(grid)
    values = delta_field(spec, patch, model, grid, region_patch, empty, model_sd).reshape(shape)
    if spec.kind == "removed":
        # The delta may take in the air, which its boolean leaves alone. (An
        # addition's delta is left as it is: there the clean-up would also
        # thin what the fitted spheres guess for a side no view saw.)
        values = _without_specks(values, spec.cell, (model_sd < 0.0).reshape(shape))
    # Outside the box the delta is empty, so the level set closes at the box.
    values[[0, -1], :, :] = values[:, [0, -1], :] = values[:, :, [0, -1]] = -spec.cell
    if not (values > 0).any():
        return manifold3d.Manifold()
    sampler = _TrilinearSampler(axes, values)
    bounds = [*(a[0] for a in axes), *(a[-1] for a in axes)]
    solid = manifold3d.Manifold.level_set(sampler, bounds, spec.cell)
    logger.debug("%s delta: grid %s, %d triangles, volume %.4g", spec.kind, shape,
                 solid.num_tri(), solid.volume())
    return solid


def _without_specks(values: np.ndarray, cell: float, free: np.ndarray) -> np.ndarray:
    """The field with holes and threads a cell or two wide closed and opened away.

    The delta is a thick solid (the footprint's old surface to the new one
    and beyond), so nothing of it is that thin; where its inside-outside
    pattern is (a noisy patch field, a gap fill's edge), the booleans would
    leave pinholes and threads: tunnels through the model, each a handle
    that no carve made. Slits between the delta and ``free`` (grid points
    the boolean ignores: the air, for a removal) are closed too: a sliver
    of material left over a carve. Changed grid points are put just past
    zero, so the surface elsewhere keeps its sub-cell position.
    """
    inside = values > 0
    ball = ndimage.generate_binary_structure(3, 1)
    closed = (ndimage.binary_closing(inside | free, structure=ball, iterations=SPECK_CELLS) & ~free) | inside
    cleaned = ndimage.binary_opening(closed, structure=ball, iterations=SPECK_CELLS)
    out = values.copy()
    out[cleaned & ~inside] = SPECK_VALUE_CELLS * cell
    out[inside & ~cleaned] = -SPECK_VALUE_CELLS * cell
    return out


class _TrilinearSampler:
    """A callable ``f(x, y, z)`` interpolating a regular grid (for ``level_set``)."""

    def __init__(self, axes: list[np.ndarray], values: np.ndarray) -> None:
        self.origin = [float(a[0]) for a in axes]
        self.step = float(axes[0][1] - axes[0][0])
        self.n = [len(a) for a in axes]
        # Plain Python floats: level_set calls back once per grid point, and
        # list indexing is several times faster than numpy scalar access.
        self.flat = values.ravel().tolist()
        self.stride = (self.n[1] * self.n[2], self.n[2])

    def __call__(self, x: float, y: float, z: float) -> float:
        fx = (x - self.origin[0]) / self.step
        fy = (y - self.origin[1]) / self.step
        fz = (z - self.origin[2]) / self.step
        i, j, k = int(fx), int(fy), int(fz)
        nx, ny, nz = self.n
        if i < 0 or j < 0 or k < 0 or i >= nx - 1 or j >= ny - 1 or k >= nz - 1:
            return -self.step
        tx, ty, tz = fx - i, fy - j, fz - k
        sx, sy = self.stride
        base = i * sx + j * sy + k
        v = self.flat
        c00 = v[base] * (1 - tz) + v[base + 1] * tz
        c01 = v[base + sy] * (1 - tz) + v[base + sy + 1] * tz
        c10 = v[base + sx] * (1 - tz) + v[base + sx + 1] * tz
        c11 = v[base + sx + sy] * (1 - tz) + v[base + sx + sy + 1] * tz
        c0 = c00 * (1 - ty) + c01 * ty
        c1 = c10 * (1 - ty) + c11 * ty
        return c0 * (1 - tx) + c1 * tx


def apply_delta(model: manifold3d.Manifold, delta: manifold3d.Manifold,
                kind: str) -> manifold3d.Manifold:
    """Subtract a removed region's delta from the model, or unite an added one."""
    if delta.is_empty():
        return model
    if kind == "removed":
        return model - delta
    if kind == "added":
        return model + delta
    raise ValueError(f"kind must be 'removed' or 'added', got {kind!r}")
