"""Pictures of a change a person can read at a glance, rendered headless.

* :func:`render_deviation` — the aligned scan from several sides, removed
  material blue, added red (deeper colour, larger change), unchanged an
  off-white, no data grey, refinements (the model was only a guess there:
  :mod:`core.mesh.provenance`) green, each region labelled, with a colour bar
  in the data's units.
* :func:`render_histogram` — the histogram of signed distances with the
  level of detection marked (the paper's Figure 6, with the band the
  threshold leaves out shaded).

Points are splatted into images with a depth buffer in numpy (orthographic
views, shaded by the normal), so 150k points render in well under a
second. Each picture is its own :class:`matplotlib.figure.Figure` on an Agg
canvas: no pyplot state, no backend switched for the process, no display or
GPU needed. matplotlib is imported on first use (it costs start-up time).
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from core.changes.regions import Region
from core.io.atomic import atomic_path
from core.points.sampling import point_spacing

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

logger = logging.getLogger(__name__)

UNCHANGED_RGB = np.array([0.96, 0.92, 0.80])
NO_DATA_RGB = np.array([0.50, 0.50, 0.50])
#: Refinements: the model refined where first seen (not a change).
REFINED_RGB = np.array([0.30, 0.69, 0.29])
BACKGROUND_RGB = np.array([1.0, 1.0, 1.0])
#: (name, azimuth_deg, elevation_deg) of the views, as a camera circling the object.
VIEWS: tuple[tuple[str, float, float], ...] = (
    ("front", -90.0, 30.0), ("right", 0.0, 30.0), ("back", 90.0, 30.0),
    ("left", 180.0, 30.0), ("top", -90.0, 89.0), ("front right, above", -45.0, 55.0))
PANEL_PX = 360


def view_rotation(azimuth_deg: float, elevation_deg: float) -> np.ndarray:
    """(3, 3) rotation taking world coordinates to camera (right, up, toward viewer)."""
    az, el = np.radians(azimuth_deg), np.radians(elevation_deg)
    toward = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    up_hint = np.array([0.0, 0.0, 1.0]) if abs(toward[2]) < 0.99 else np.array([0.0, 1.0, 0.0])
    right = np.cross(up_hint, toward)
    right /= np.linalg.norm(right)
    up = np.cross(toward, right)
    return np.vstack([right, up, toward])


def point_colours(distance: np.ndarray, region: np.ndarray, vmax: float) -> np.ndarray:
    """(n, 3) RGB: diverging blue-red for region points, neutral, grey for no data."""
    from matplotlib import colormaps

    rgb = np.tile(UNCHANGED_RGB, (len(distance), 1))
    rgb[np.isnan(distance)] = NO_DATA_RGB
    changed = region >= 0
    if changed.any():
        scaled = 0.5 + 0.5 * np.clip(distance[changed] / vmax, -1.0, 1.0)
        rgb[changed] = colormaps["RdBu_r"](scaled)[:, :3]
    return rgb


def splat(points: np.ndarray, normals: np.ndarray | None, rgb: np.ndarray, rotation: np.ndarray,
          centre: np.ndarray, half_extent: float, pixels: int, *, spacing: float = 0.0) -> np.ndarray:
    """Orthographic depth-buffered image of coloured points.

    Parameters
    ----------
    points : (n, 3) float
    normals : (n, 3) float or None
        Shade by how squarely each point faces the viewer.
    rgb : (n, 3) float in [0, 1]
    rotation : (3, 3)
        From :func:`view_rotation`.
    centre : (3,) float
    half_extent : float
        Half the width the panel shows, in data units.
    pixels : int
    spacing : float
        Point spacing (data units): each point covers a square this wide,
        so the sampling gaps do not show as holes.

    Returns
    -------
    image : (pixels, pixels, 3) float
    """
    cam = (points - centre) @ rotation.T
    scale = pixels / (2.0 * half_extent)
    col = np.floor((cam[:, 0] + half_extent) * scale).astype(np.int64)
    row = np.floor((half_extent - cam[:, 1]) * scale).astype(np.int64)
    shade = np.ones(len(points))
    if normals is not None:
        facing = normals @ rotation[2]
        # Gentle shading: enough to read the shape, not so much that a lit
        # neutral surface could be taken for the grey of "no data".
        shade = 0.78 + 0.22 * np.clip(np.abs(facing), 0.0, 1.0)
    colour = rgb * shade[:, None]
    # Nearest to the viewer wins: sorted by depth once (not once per square
    # offset), the last write to a pixel is the nearest point's.
    order = np.argsort(cam[:, 2], kind="stable")
    row, col, z, colour = row[order], col[order], cam[order, 2], colour[order]
    image = np.tile(BACKGROUND_RGB, (pixels, pixels, 1))
    depth = np.full((pixels, pixels), -np.inf)
    size = int(np.clip(np.ceil(1.5 * spacing * scale), 1, 6))
    for dr in range(size):
        for dc in range(size):
            r, c = row + dr, col + dc
            ok = (r >= 0) & (r < pixels) & (c >= 0) & (c < pixels)
            r, c, z_ok, rgb_ok = r[ok], c[ok], z[ok], colour[ok]
            closer = z_ok > depth[r, c]
            depth[r[closer], c[closer]] = z_ok[closer]
            image[r[closer], c[closer]] = rgb_ok[closer]
    return image


def render_deviation(path: str | Path, points: np.ndarray, normals: np.ndarray | None,
                     distance: np.ndarray, region: np.ndarray, *, level_of_detection: float,
                     regions: Sequence[Region] = (), units: str | None = None, title: str = "",
                     views: Sequence[tuple[str, float, float]] = VIEWS,
                     refinement: np.ndarray | None = None,
                     refinements: Sequence[Region] = ()) -> Path:
    """Write the deviation map PNG.

    Parameters
    ----------
    points, normals : (n, 3) float
    distance : (n,) float, NaN for no data
    region : (n,) int, -1 for none
    level_of_detection : float
    regions : sequence of Region
        Labelled on the panels where their centroid faces the viewer.
    refinement : (n,) int, optional
        Refinement id per point, -1 for none: drawn in :data:`REFINED_RGB`.
    refinements : sequence of Region
        Named in the title ("model refined where first seen").
    """
    from matplotlib import colormaps
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import Normalize
    from matplotlib.patches import Patch

    unit = units or "data units"
    changed = region >= 0
    # The 99th percentile, so a few far points at a region's rim do not
    # wash out the colours of the region itself.
    vmax = float(np.nanpercentile(np.abs(distance[changed]), 99)) if changed.any() \
        else 4.0 * level_of_detection
    vmax = max(vmax, 2.0 * level_of_detection, 1e-300)
    rgb = point_colours(distance, region, vmax)
    if refinement is not None:
        rgb[np.asarray(refinement) >= 0] = REFINED_RGB
    centre = 0.5 * (points.min(axis=0) + points.max(axis=0))
    half = 0.55 * float(np.linalg.norm(points.max(axis=0) - points.min(axis=0)))
    spacing = point_spacing(points)
    cols = 3
    rows = int(np.ceil(len(views) / cols))
    fig = _figure((4.0 * cols, 4.0 * rows + 0.9))
    axes = fig.subplots(rows, cols)
    for ax, (name, az, el) in zip(np.ravel(axes), views, strict=False):
        rot = view_rotation(az, el)
        ax.imshow(splat(points, normals, rgb, rot, centre, half, PANEL_PX, spacing=spacing),
                  interpolation="nearest")
        ax.set_title(name, fontsize=10)
        ax.set_axis_off()
        _label_regions(ax, regions, region, normals, rot, centre, half)
    for ax in np.ravel(axes)[len(views):]:
        ax.set_axis_off()
    summary = "; ".join(f"{r.id}: {r.kind} {r.volume:.3g} {unit}³, depth {r.max_depth:.3g}"
                        for r in list(regions)[:4])
    if refinements:
        summary += ("; " if summary else "") + (
            f"model refined where first seen: {len(refinements)} place(s), "
            f"{sum(r.volume for r in refinements):.3g} {unit}³ (not a change)")
    fig.suptitle(title + ("\n" + summary if summary else "\nno change above the level of detection"),
                 fontsize=10)
    legend = [Patch(color=_rgb(UNCHANGED_RGB), label=f"unchanged (|d| < LoD {level_of_detection:.3g} {unit})"),
              Patch(color=_rgb(NO_DATA_RGB), label="no data in reference"),
              Patch(color=colormaps["RdBu_r"](0.1), label="removed"),
              Patch(color=colormaps["RdBu_r"](0.9), label="added")]
    if refinement is not None and (np.asarray(refinement) >= 0).any():
        legend.append(Patch(color=_rgb(REFINED_RGB), label="model refined where first seen"))
    fig.legend(handles=legend, loc="lower left", ncol=2, fontsize=9, frameon=False)
    cax = fig.add_axes((0.55, 0.06, 0.4, 0.02))
    bar = fig.colorbar(ScalarMappable(Normalize(-vmax, vmax), "RdBu_r"), cax=cax, orientation="horizontal")
    bar.set_label(f"signed distance ({unit}): removed < 0 < added", fontsize=9)
    fig.subplots_adjust(left=0.01, right=0.99, top=0.88, bottom=0.12, wspace=0.02, hspace=0.08)
    return _save(fig, path)


def render_histogram(path: str | Path, distance: np.ndarray, *, level_of_detection: float,
                     units: str | None = None, title: str = "") -> Path:
    """Write the histogram of signed distances with ±LoD marked.

    Parameters
    ----------
    distance : (n,) float, NaN for no data (left out and counted in the legend)
    """
    unit = units or "data units"
    d = distance[np.isfinite(distance)]
    fig = _figure((8.0, 4.5))
    ax = fig.subplots()
    lod = level_of_detection
    if len(d):
        lo, hi = float(min(d.min(), -2 * lod)), float(max(d.max(), 2 * lod))
        bins = np.linspace(lo, hi, 121)
        counts, edges = np.histogram(d, bins=bins)
        centres = 0.5 * (edges[:-1] + edges[1:])
        colour = np.where(centres < -lod, "#2166ac", np.where(centres > lod, "#b2182b", "#bdb7a8"))
        full = counts > 0
        ax.bar(centres[full], counts[full], width=np.diff(edges)[full], color=colour[full], log=True,
               align="center")
    ax.axvspan(-lod, lod, color="#bdb7a8", alpha=0.25,
               label=f"within LoD ±{lod:.3g} {unit}: not a change")
    for x in (-lod, lod):
        ax.axvline(x, color="k", lw=1.0, ls="--")
    ax.set_xlabel(f"signed distance scan − reference ({unit}); negative: material removed")
    ax.set_ylabel("points (log scale)")
    no_data = int(np.count_nonzero(~np.isfinite(distance)))
    ax.set_title((title + "\n" if title else "")
                 + f"{len(d)} points compared, {no_data} without reference data", fontsize=10)
    ax.legend(loc="upper right", fontsize=9)
    fig.tight_layout()
    return _save(fig, path)


def _label_regions(ax: Axes, regions: Sequence[Region], region: np.ndarray, normals: np.ndarray | None,
                   rot: np.ndarray, centre: np.ndarray, half: float) -> None:
    """Each region's id at its centroid on a panel, where the region faces the viewer."""
    for reg in regions:
        c = (np.asarray(reg.centroid) - centre) @ rot.T
        mask = region == reg.id
        facing = normals is None or float(np.mean(normals[mask] @ rot[2])) > 0.2
        if facing:
            x = (c[0] + half) * PANEL_PX / (2 * half)
            y = (half - c[1]) * PANEL_PX / (2 * half)
            ax.annotate(f"{reg.id}", (x, y), xytext=(12, 12), textcoords="offset points",
                        fontsize=9, weight="bold", arrowprops={"arrowstyle": "-", "lw": 0.8},
                        bbox={"boxstyle": "round,pad=0.2", "fc": "white", "alpha": 0.85})


def _figure(size_in: tuple[float, float]) -> Figure:
    """A figure of its own on an Agg canvas (``size_in`` inches at 100 dpi), outside pyplot."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=size_in, dpi=100)
    FigureCanvasAgg(fig)
    return fig


def _rgb(colour: np.ndarray) -> tuple[float, float, float]:
    """An (3,) RGB array as the tuple matplotlib's artists take."""
    return (float(colour[0]), float(colour[1]), float(colour[2]))


def _save(fig: Figure, path: str | Path) -> Path:
    with atomic_path(path) as tmp:
        fig.savefig(str(tmp), format="png")
    return Path(path)
