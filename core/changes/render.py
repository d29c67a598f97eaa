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
views, shaded by the normal), the panels, text, colour key and scale drawn
on one image (:mod:`core.changes.canvas`) and encoded once: 136k points
render in 1.4 s on the shared 2-core machine, where the matplotlib figures
this replaced took 5-6 s. No display, GPU or matplotlib needed.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from core.changes.canvas import Canvas, diverging, hex_rgb, nice_ticks, tick_text, to_rgb8
from core.changes.regions import Region
from core.points.sampling import point_spacing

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
    rgb = np.tile(UNCHANGED_RGB, (len(distance), 1))
    rgb[np.isnan(distance)] = NO_DATA_RGB
    changed = region >= 0
    if changed.any():
        scaled = 0.5 + 0.5 * np.clip(distance[changed] / vmax, -1.0, 1.0)
        rgb[changed] = diverging(scaled)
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
    size = int(np.clip(np.ceil(1.5 * spacing * scale), 1, 6))
    col = np.clip(np.floor((cam[:, 0] + half_extent) * scale), 0, pixels - 1).astype(np.int64)
    row = np.clip(np.floor((half_extent - cam[:, 1]) * scale), 0, pixels - 1).astype(np.int64)
    shade = np.ones(len(points))
    if normals is not None:
        facing = normals @ rotation[2]
        # Gentle shading: enough to read the shape, not so much that a lit
        # neutral surface could be taken for the grey of "no data".
        shade = 0.78 + 0.22 * np.clip(np.abs(facing), 0.0, 1.0)
    # Nearest to the viewer wins. Points sorted by depth, each with its
    # square of offsets, on an image padded by the square (no bounds
    # checks): each pixel keeps the entry latest in depth order.
    order = np.argsort(cam[:, 2])
    wide = pixels + size
    dr, dc = np.divmod(np.arange(size * size), size)
    pixel = ((row[order] * wide + col[order])[:, None] + (dr * wide + dc)[None, :]).reshape(-1)
    entry = np.repeat(np.arange(len(order)), size * size)
    winner = np.full(wide * wide, -1, dtype=np.int64)
    np.maximum.at(winner, pixel, entry)
    winner = winner.reshape(wide, wide)[:pixels, :pixels]
    drawn = winner >= 0
    image = np.tile(BACKGROUND_RGB, (pixels, pixels, 1))
    chosen = order[winner[drawn]]
    image[drawn] = rgb[chosen] * shade[chosen, None]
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
    unit = units or "data units"
    changed = region >= 0
    # The 99th percentile, so a few far points at a region's rim do not
    # wash out the colours of the region itself.
    vmax = float(np.nanpercentile(np.abs(distance[changed]), 99)) if changed.any() \
        else 4.0 * level_of_detection
    vmax = max(vmax, 2.0 * level_of_detection, 1e-300)
    rgb = point_colours(distance, region, vmax)
    refined = refinement is not None and bool((np.asarray(refinement) >= 0).any())
    if refinement is not None:
        rgb[np.asarray(refinement) >= 0] = REFINED_RGB
    centre = 0.5 * (points.min(axis=0) + points.max(axis=0))
    half = 0.55 * float(np.linalg.norm(points.max(axis=0) - points.min(axis=0)))
    spacing = point_spacing(points)
    rows = int(np.ceil(len(views) / COLUMNS))
    width = COLUMNS * PANEL_PX + (COLUMNS + 1) * GAP_PX
    top = TITLE_PX
    canvas = Canvas(width, top + rows * (PANEL_TITLE_PX + PANEL_PX + GAP_PX) + KEY_PX)
    for i, (name, az, el) in enumerate(views):
        left = GAP_PX + (i % COLUMNS) * (PANEL_PX + GAP_PX)
        y = top + (i // COLUMNS) * (PANEL_TITLE_PX + PANEL_PX + GAP_PX)
        canvas.text((left + PANEL_PX / 2, y + PANEL_TITLE_PX / 2), name, TEXT_PX, anchor="mm")
        rot = view_rotation(az, el)
        canvas.paste(splat(points, normals, rgb, rot, centre, half, PANEL_PX, spacing=spacing),
                     left, y + PANEL_TITLE_PX)
        _label_regions(canvas, (left, y + PANEL_TITLE_PX), regions, region, normals, rot, centre, half)
    summary = "; ".join(f"{r.id}: {r.kind} {r.volume:.3g} {unit}³, depth {r.max_depth:.3g}"
                        for r in list(regions)[:4])
    if refinements:
        summary += ("; " if summary else "") + (
            f"model refined where first seen: {len(refinements)} place(s), "
            f"{sum(r.volume for r in refinements):.3g} {unit}³ (not a change)")
    for j, line in enumerate([title, summary or "no change above the level of detection"]):
        canvas.text((width / 2, 14 + j * (TEXT_PX + 6)), line, TEXT_PX, anchor="mt")
    key_top = canvas.size[1] - KEY_PX + 8
    _legend(canvas, (GAP_PX, key_top), level_of_detection, unit, refined)
    _colour_bar(canvas, (int(0.55 * width), key_top + 10, int(0.95 * width)), vmax, unit)
    return canvas.save_png(path)


def render_histogram(path: str | Path, distance: np.ndarray, *, level_of_detection: float,
                     units: str | None = None, title: str = "") -> Path:
    """Write the histogram of signed distances with ±LoD marked (counts on a log scale).

    Parameters
    ----------
    distance : (n,) float, NaN for no data (left out and counted in the title)
    """
    unit = units or "data units"
    d = distance[np.isfinite(distance)]
    lod = level_of_detection
    canvas = Canvas(*HISTOGRAM_PX)
    no_data = int(np.count_nonzero(~np.isfinite(distance)))
    heading = [title] if title else []
    heading.append(f"{len(d)} points compared, {no_data} without reference data")
    for j, line in enumerate(heading):
        canvas.text((HISTOGRAM_PX[0] / 2, 10 + j * (TEXT_PX + 6)), line, TEXT_PX, anchor="mt")
    plot = _Axes(left=78, top=18 + len(heading) * (TEXT_PX + 6), right=HISTOGRAM_PX[0] - 16,
                 bottom=HISTOGRAM_PX[1] - 62)
    lo, hi = (float(min(d.min(), -2 * lod)), float(max(d.max(), 2 * lod))) if len(d) \
        else (-2.0 * lod, 2.0 * lod)
    counts, edges = np.histogram(d, bins=np.linspace(lo, hi, 121)) if len(d) \
        else (np.zeros(120, dtype=np.int64), np.linspace(lo, hi, 121))
    pad = 0.05 * (hi - lo)
    plot.x_range = (lo - pad, hi + pad)
    plot.y_log_range = (np.log10(0.7), np.log10(max(float(counts.max(initial=1)), 1.0) * 1.6))
    band_left, band_right = plot.x(-lod), plot.x(lod)
    canvas.rectangle((band_left, plot.top, band_right, plot.bottom), fill=BAND_RGB)
    centres = 0.5 * (edges[:-1] + edges[1:])
    for count, a, b, c in zip(counts, edges[:-1], edges[1:], centres, strict=True):
        if count > 0:
            colour = REMOVED_HEX if c < -lod else ADDED_HEX if c > lod else WITHIN_HEX
            canvas.rectangle((plot.x(a), plot.y(float(count)), max(plot.x(b) - 1, plot.x(a)), plot.bottom),
                             fill=hex_rgb(colour))
    for x in (-lod, lod):
        canvas.dashed_vertical(plot.x(x), plot.top, plot.bottom)
    plot.frame(canvas, x_label=f"signed distance scan − reference ({unit}); negative: material removed",
               y_label="points (log scale)")
    label = f"within LoD ±{lod:.3g} {unit}: not a change"
    w, h = canvas.text_size(label, SMALL_PX)
    x0, y0 = plot.right - w - 44, plot.top + 8
    canvas.rectangle((x0 - 6, y0 - 5, plot.right - 6, y0 + h + 9), fill=(255, 255, 255), outline=(204, 204, 204))
    canvas.rectangle((x0, y0, x0 + 24, y0 + h + 2), fill=BAND_RGB)
    canvas.text((x0 + 30, y0 + h / 2 + 1), label, SMALL_PX, anchor="lm")
    return canvas.save_png(path)


#: Layout of the pictures, pixels.
COLUMNS = 3
GAP_PX = 10
TITLE_PX = 56
PANEL_TITLE_PX = 22
KEY_PX = 78
TEXT_PX = 14
SMALL_PX = 12
HISTOGRAM_PX = (800, 450)
REMOVED_HEX, ADDED_HEX, WITHIN_HEX = "#2166ac", "#b2182b", "#bdb7a8"
#: The LoD band of the histogram: #bdb7a8 at a quarter over white.
BAND_RGB = (239, 237, 233)


def _label_regions(canvas: Canvas, corner: tuple[int, int], regions: Sequence[Region], region: np.ndarray,
                   normals: np.ndarray | None, rot: np.ndarray, centre: np.ndarray, half: float) -> None:
    """Each region's id at its centroid on a panel, where the region faces the viewer."""
    for reg in regions:
        c = (np.asarray(reg.centroid) - centre) @ rot.T
        mask = region == reg.id
        facing = normals is None or float(np.mean(normals[mask] @ rot[2])) > 0.2
        if facing:
            x = corner[0] + (c[0] + half) * PANEL_PX / (2 * half)
            y = corner[1] + (half - c[1]) * PANEL_PX / (2 * half)
            canvas.line([(x, y), (x + 16, y - 16)], width=1)
            canvas.label_box((x + 16, y - 14), f"{reg.id}", SMALL_PX)


def _legend(canvas: Canvas, corner: tuple[int, int], lod: float, unit: str, refined: bool) -> None:
    """The colour key: swatches and what they mean, two columns."""
    entries = [(to_rgb8(UNCHANGED_RGB), f"unchanged (|d| < LoD {lod:.3g} {unit})"),
               (to_rgb8(NO_DATA_RGB), "no data in reference"),
               (to_rgb8(diverging(np.array([0.1]))[0]), "removed"),
               (to_rgb8(diverging(np.array([0.9]))[0]), "added")]
    if refined:
        entries.append((to_rgb8(REFINED_RGB), "model refined where first seen"))
    column = max(canvas.text_size(text, SMALL_PX)[0] for _, text in entries[::2]) + 48
    for i, (rgb, text) in enumerate(entries):
        x = corner[0] + (i % 2) * column
        y = corner[1] + (i // 2) * (SMALL_PX + 10)
        canvas.rectangle((x, y, x + 24, y + SMALL_PX), fill=rgb)
        canvas.text((x + 30, y + SMALL_PX / 2), text, SMALL_PX, anchor="lm")


def _colour_bar(canvas: Canvas, where: tuple[int, int, int], vmax: float, unit: str) -> None:
    """The diverging scale from −vmax to +vmax with round ticks and its label."""
    left, top, right = where
    height = 16
    strip = diverging(np.linspace(0.0, 1.0, right - left))
    canvas.paste(np.broadcast_to(strip[None, :, :], (height, right - left, 3)), left, top)
    canvas.rectangle((left, top, right, top + height), outline=(0, 0, 0))
    for value in nice_ticks(-vmax, vmax, 7):
        x = left + (value + vmax) / (2 * vmax) * (right - left)
        canvas.line([(x, top + height), (x, top + height + 4)])
        canvas.text((x, top + height + 6), tick_text(float(value)), SMALL_PX, anchor="mt")
    canvas.text(((left + right) / 2, top + height + 26), f"signed distance ({unit}): removed < 0 < added",
                SMALL_PX, anchor="mt")


class _Axes:
    """A plot box (pixels) with a linear x and a log10 y."""

    def __init__(self, *, left: int, top: int, right: int, bottom: int) -> None:
        self.left, self.top, self.right, self.bottom = left, top, right, bottom
        self.x_range = (0.0, 1.0)
        self.y_log_range = (0.0, 1.0)

    def x(self, value: float) -> float:
        lo, hi = self.x_range
        return self.left + (value - lo) / (hi - lo) * (self.right - self.left)

    def y(self, count: float) -> float:
        lo, hi = self.y_log_range
        return self.bottom - (np.log10(count) - lo) / (hi - lo) * (self.bottom - self.top)

    def frame(self, canvas: Canvas, *, x_label: str, y_label: str) -> None:
        """Box, ticks at round x values and powers of ten, both axis labels."""
        canvas.rectangle((self.left, self.top, self.right, self.bottom), outline=(0, 0, 0))
        for value in nice_ticks(*self.x_range, 9):
            x = self.x(float(value))
            canvas.line([(x, self.bottom), (x, self.bottom + 4)])
            canvas.text((x, self.bottom + 6), tick_text(float(value)), SMALL_PX, anchor="mt")
        lo, hi = self.y_log_range
        for power in range(int(np.ceil(lo)), int(np.floor(hi)) + 1):
            y = self.y(10.0 ** power)
            canvas.line([(self.left - 4, y), (self.left, y)])
            canvas.text((self.left - 6, y), f"{10 ** power:,}" if power < 6 else f"1e{power}", SMALL_PX,
                        anchor="rm")
        canvas.text(((self.left + self.right) / 2, self.bottom + 28), x_label, TEXT_PX - 1, anchor="mt")
        canvas.vertical_text((16, (self.top + self.bottom) / 2), y_label, TEXT_PX - 1)
