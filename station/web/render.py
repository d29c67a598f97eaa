"""Pictures and compact point data for the bench display, derived from a version's files.

A version normally carries ``deviation.png`` and ``histogram.png`` drawn by
the core; when it does not (a build without the core's report, or version
1 which has no change), the page still needs something to look at, so
these are drawn here from ``scan_labels.ply`` (per-point ``scalar_distance``
and ``scalar_region``, or older files' ``distance``, ``region``,
``no_data``) or from the model mesh. Everything is a pure function of
immutable blobs, so the server caches results by hash.

Colours (one convention everywhere on the page): material **removed** is
blue, **added** red, a point the reference had **no data** for grey, and
unchanged points a light neutral.
"""

from __future__ import annotations

import io
import logging
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from PIL import Image, ImageFont

logger = logging.getLogger(__name__)

#: RGB of the deviation scale's ends and the special classes.
REMOVED_RGB = np.array([0x1f, 0x5f, 0xff], dtype=np.float64)
ADDED_RGB = np.array([0xff, 0x2d, 0x2d], dtype=np.float64)
UNCHANGED_RGB = np.array([0xe8, 0xe8, 0xe0], dtype=np.float64)
NO_DATA_RGB = np.array([0x70, 0x70, 0x70], dtype=np.float64)
BACKGROUND_RGB = (0x12, 0x14, 0x18)
#: Most points sent to the 3D view: enough to see a carve, small enough for a tablet.
VIEW_MAX_POINTS = 60_000
#: Binary point format of :func:`cloud_payload` (little endian).
CLOUD_MAGIC = b"SSC1"
_HEADER = struct.Struct("<4sIff")
#: :func:`shade` lights from the viewer's shoulder; with this "camera" that is above the table.
WORLD_LIGHT_ROTATION = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])


@dataclass(frozen=True)
class Labels:
    """A version's labelled scan.

    Attributes
    ----------
    points : (n, 3) float64
        Scan points aligned to the parent's model, in scan units.
    distance : (n,) float64
        Signed distance to the parent's surface, negative where material
        was removed; NaN where there was no data.
    region : (n,) int64
        Region id (index into the version's regions), -1 for unchanged.
    normals : (n, 3) float64 or None
        Used only to shade pictures.
    """

    points: np.ndarray
    distance: np.ndarray
    region: np.ndarray
    normals: np.ndarray | None = None

    @property
    def no_data(self) -> np.ndarray:
        """(n,) bool: the reference had nothing to compare these points with."""
        return np.isnan(self.distance)


def read_labels(path: str | Path) -> Labels:
    """Read ``scan_labels.ply``: distance and region, by today's names or older files' (:mod:`core.changes.labels`)."""
    from core.changes.labels import label_arrays
    from core.io.files import read_cloud

    cloud = read_cloud(path)
    distance, region = label_arrays(cloud.fields, len(cloud))
    return Labels(points=np.asarray(cloud.points, dtype=np.float64), distance=distance, region=region,
                  normals=cloud.normals)


def deviation_scale(labels: Labels) -> float:
    """Distance at which the colour saturates: the deepest changed point, else the spread.

    Derived from the data, never a fixed number of millimetres, so metre
    scans and millimetre scans look alike.
    """
    d = labels.distance
    changed = (labels.region >= 0) & ~np.isnan(d)
    if changed.any():
        return float(np.percentile(np.abs(d[changed]), 95)) or 1.0
    finite = np.abs(d[~np.isnan(d)])
    return float(np.percentile(finite, 99)) if finite.size and finite.max() > 0 else 1.0


def deviation_colours(labels: Labels, scale: float | None = None) -> np.ndarray:
    """Per-point colours, ``(n, 3) uint8``: changed points shade towards blue/red by depth."""
    scale = scale or deviation_scale(labels)
    d = np.nan_to_num(labels.distance, nan=0.0)
    # Unchanged points stay neutral even when noise gives them a distance,
    # so only what the detection called a change is coloured.
    t = np.clip(np.abs(d) / scale, 0.0, 1.0)[:, None] * (labels.region >= 0)[:, None]
    # At least 45 % of the way to full colour, so a shallow change is still visible from a distance.
    t = np.where(t > 0, 0.45 + 0.55 * t, 0.0)
    target = np.where((d < 0)[:, None], REMOVED_RGB, ADDED_RGB)
    rgb = UNCHANGED_RGB * (1 - t) + target * t
    rgb[labels.no_data] = NO_DATA_RGB
    return np.clip(np.rint(rgb), 0, 255).astype(np.uint8)


def view_rotation(points: np.ndarray, focus: np.ndarray | None = None) -> np.ndarray:
    """``(3, 3)`` rotation to a camera frame (rows: right, up, towards the viewer).

    Looks from the side of the centroid where ``focus`` (e.g. the largest
    region's centroid) lies, tilted down 30°, so the change faces the camera;
    without a focus, a three-quarter view from +x, -y, +z.
    """
    centre = points.mean(axis=0)
    towards = np.array([0.6, -0.8, 0.0]) if focus is None else np.asarray(focus, dtype=np.float64) - centre
    towards[2] = 0.0
    if np.linalg.norm(towards) < 1e-12:
        towards = np.array([0.6, -0.8, 0.0])
    towards /= np.linalg.norm(towards)
    tilt = np.deg2rad(30.0)
    back = np.cos(tilt) * towards + np.array([0.0, 0.0, np.sin(tilt)])
    right = np.cross(np.array([0.0, 0.0, 1.0]), back)
    right /= np.linalg.norm(right)
    up = np.cross(back, right)
    return np.vstack([right, up, back])


def splat(points: np.ndarray, colours: np.ndarray, rotation: np.ndarray, size_px: int,
          radius_px: int = 1) -> np.ndarray:
    """Orthographic point splatting with a depth buffer.

    Parameters
    ----------
    points : (n, 3) float64
    colours : (n, 3) uint8
    rotation : (3, 3) float64
        Rows are the image's right, up and towards-the-viewer axes.
    size_px : int
        The image is ``size_px`` square; the object fills 90 % of it.
    radius_px : int
        Each point covers a square of ``2 r + 1`` pixels (closes the gaps between samples).

    Returns
    -------
    (size_px, size_px, 3) uint8
    """
    image = np.empty((size_px, size_px, 3), dtype=np.uint8)
    image[:] = BACKGROUND_RGB
    if len(points) == 0:
        return image
    cam = (points - points.mean(axis=0)) @ rotation.T
    extent = float(np.abs(cam[:, :2]).max()) or 1.0
    pixel = 0.45 * size_px / extent
    u = np.rint(size_px / 2 + cam[:, 0] * pixel).astype(np.int64)
    v = np.rint(size_px / 2 - cam[:, 1] * pixel).astype(np.int64)
    depth = cam[:, 2]
    # Far to near: later writes win, so the nearest point of each pixel is what shows.
    order = np.argsort(depth)
    best = np.full((size_px, size_px), -np.inf)
    for du in range(-radius_px, radius_px + 1):
        for dv in range(-radius_px, radius_px + 1):
            uu, vv = u[order] + du, v[order] + dv
            ok = (uu >= 0) & (uu < size_px) & (vv >= 0) & (vv < size_px)
            # Points behind what is already drawn (with a little slack) do not overwrite it.
            idx = order[ok]
            front = depth[idx] >= best[vv[ok], uu[ok]] - 2.0 / pixel
            idx, ui, vi = idx[front], uu[ok][front], vv[ok][front]
            image[vi, ui] = colours[idx]
            best[vi, ui] = np.maximum(best[vi, ui], depth[idx])
    return image


def shade(colours: np.ndarray, normals: np.ndarray | None, rotation: np.ndarray,
          keep_bright: np.ndarray | None = None) -> np.ndarray:
    """Lambert-shade colours ``(n, 3) uint8`` by normals ``(n, 3)`` for a light over the viewer's shoulder.

    Points in ``keep_bright`` (``(n,)`` bool, the changed ones) are shaded only lightly, so their
    blue or red stays vivid wherever they face.
    """
    if normals is None:
        return colours
    light = np.array([0.35, 0.55, 0.76]) @ rotation  # in world coordinates
    light /= np.linalg.norm(light)
    lambert = np.abs(normals @ light)  # scan normals may face either way
    factor = 0.35 + 0.65 * lambert
    if keep_bright is not None:
        factor = np.where(keep_bright, 0.8 + 0.2 * lambert, factor)
    return np.clip(colours * factor[:, None], 0, 255).astype(np.uint8)


def deviation_png(labels: Labels, regions: list[dict], size_px: int = 640, units: str = "") -> bytes:
    """A deviation map with a colour key: removed blue, added red, no data grey."""
    from PIL import Image, ImageDraw

    scale = deviation_scale(labels)
    colours = deviation_colours(labels, scale)
    focus = _largest_region_centroid(regions)
    rotation = view_rotation(labels.points, focus)
    colours = shade(colours, labels.normals, rotation, keep_bright=labels.region >= 0)
    image = Image.fromarray(splat(labels.points, colours, rotation, size_px, splat_radius(len(labels.points), size_px)))
    if size_px >= 300:
        draw = ImageDraw.Draw(image)
        font = _font(max(14, size_px // 30))
        unit = f" {units}" if units else ""
        box = size_px // 30
        x, y = 12, size_px - size_px // 12
        for rgb, text in ((REMOVED_RGB, f"removed (to {scale:.3g}{unit} deep)"), (ADDED_RGB, "added"),
                          (NO_DATA_RGB, "no data")):
            draw.rectangle((x, y, x + box, y + box), fill=tuple(int(c) for c in rgb))
            draw.text((x + box + 6, y - 2), text, fill=(240, 240, 240), font=font)
            x += box + 6 + int(draw.textlength(text, font=font)) + box
    return _png(image)


def splat_radius(n_points: int, size_px: int) -> int:
    """Splat half-size that closes the gaps between ``n_points`` samples seen in a ``size_px`` image.

    About half the points face the camera, spread over the object's ~90 % of the image.
    """
    spacing_px = 0.9 * size_px / np.sqrt(max(n_points, 1) / 2)
    return int(np.clip(np.rint(0.5 * spacing_px), 1, 6))


def model_png(vertices: np.ndarray, faces: np.ndarray, size_px: int = 200) -> bytes:
    """A shaded picture of a model mesh (``vertices (v, 3)``, ``faces (f, 3)``), for thumbnails."""
    import trimesh
    from PIL import Image

    from core.points.sampling import sample_mesh

    mesh = trimesh.Trimesh(vertices, faces, process=False)
    sample = sample_mesh(mesh, count=min(40_000, max(4000, size_px * size_px)), seed=0)
    rotation = view_rotation(sample.points)
    colours = np.tile(np.array([[0xc8, 0xcc, 0xd4]], dtype=np.uint8), (len(sample.points), 1))
    colours = shade(colours, sample.normals, rotation)
    return _png(Image.fromarray(splat(sample.points, colours, rotation, size_px,
                                      splat_radius(len(sample.points), size_px))))


def histogram_png(labels: Labels, level_of_detection: float | None, units: str = "") -> bytes:
    """Histogram of the signed distances with the level of detection marked."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    d = labels.distance[~labels.no_data]
    fig = Figure(figsize=(6.4, 3.2), dpi=100, facecolor="#121418")
    ax = fig.add_subplot()
    ax.set_facecolor("#121418")
    if d.size:
        lo, hi = np.percentile(d, [0.5, 99.5])
        span = max(abs(lo), abs(hi)) or 1.0
        bins = np.linspace(-span, span, 61)
        counts, edges = np.histogram(np.clip(d, -span, span), bins=bins)
        centres = 0.5 * (edges[1:] + edges[:-1])
        colours = ["#1f5fff" if c < 0 else "#ff2d2d" for c in centres]
        ax.bar(centres, np.maximum(counts, 0.8), width=edges[1] - edges[0], color=colours)
        ax.set_yscale("log")
        if level_of_detection:
            for x in (-level_of_detection, level_of_detection):
                ax.axvline(x, color="#f0f0f0", linestyle="--", linewidth=1.2)
    ax.set_xlabel(f"signed distance{f' ({units})' if units else ''}", color="#f0f0f0", fontsize=12)
    ax.set_ylabel("points", color="#f0f0f0", fontsize=12)
    ax.tick_params(colors="#f0f0f0", labelsize=11)
    for spine in ax.spines.values():
        spine.set_color("#808080")
    fig.tight_layout()
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", facecolor=fig.get_facecolor())
    return buffer.getvalue()


def cloud_payload(labels: Labels, max_points: int = VIEW_MAX_POINTS) -> bytes:
    """The deviation-coloured scan as compact little-endian binary for the 3D view.

    Layout: header ``magic "SSC1", n uint32, scale float32, reserved float32``;
    then ``n × 3 float32`` positions, ``n × 3 uint8`` colours (padded to 4
    bytes) and ``n int32`` region ids (-1 unchanged). Larger scans are
    subsampled (seeded, so the same version always gives the same bytes).
    """
    n = len(labels.points)
    keep = np.arange(n)
    if n > max_points:
        keep = np.sort(np.random.default_rng(0).choice(n, size=max_points, replace=False))
    scale = deviation_scale(labels)
    colours = deviation_colours(labels, scale)
    if labels.normals is not None:
        # Points carry no lighting in the browser: shade them here under a light from above
        # (z is the turntable axis), so the surface reads as a shape from any side.
        colours = shade(colours, labels.normals, WORLD_LIGHT_ROTATION, keep_bright=labels.region >= 0)
    colours = colours[keep]
    points = labels.points[keep].astype("<f4")
    region = labels.region[keep].astype("<i4")
    colour_bytes = colours.tobytes()
    colour_bytes += b"\0" * (-len(colour_bytes) % 4)
    return _HEADER.pack(CLOUD_MAGIC, len(keep), scale, 0.0) + points.tobytes() + colour_bytes + region.tobytes()


def parse_cloud_payload(data: bytes) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """Inverse of :func:`cloud_payload`: ``points (n, 3)``, ``colours (n, 3)``, ``region (n,)``, scale."""
    magic, n, scale, _ = _HEADER.unpack_from(data)
    if magic != CLOUD_MAGIC:
        raise ValueError(f"not a cloud payload (magic {magic!r})")
    offset = _HEADER.size
    points = np.frombuffer(data, "<f4", n * 3, offset).reshape(n, 3)
    offset += n * 12
    colours = np.frombuffer(data, np.uint8, n * 3, offset).reshape(n, 3)
    offset += n * 3 + (-(n * 3) % 4)
    region = np.frombuffer(data, "<i4", n, offset)
    return points, colours, region, float(scale)


def _largest_region_centroid(regions: list[dict]) -> np.ndarray | None:
    sized = [r for r in regions if r.get("centroid") is not None]
    if not sized:
        return None
    best = max(sized, key=lambda r: abs(float(r.get("volume") or 0.0)) or float(r.get("points") or 0))
    return np.asarray(best["centroid"], dtype=np.float64)


def _font(size: int) -> ImageFont.FreeTypeFont | ImageFont.ImageFont:
    from PIL import ImageFont

    try:
        return ImageFont.load_default(size=size)
    except TypeError:  # Pillow < 10.1 has one bitmap size only
        return ImageFont.load_default()


def _png(image: Image.Image) -> bytes:
    buffer = io.BytesIO()
    image.save(buffer, format="PNG", optimize=False)
    return buffer.getvalue()
