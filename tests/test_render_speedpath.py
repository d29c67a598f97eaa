"""The change pictures drawn on one image array (core.changes.canvas) say what the matplotlib ones said.

The splat's vectorised depth buffer is checked pixel for pixel against the
per-offset loop it replaced, the colour map against matplotlib's RdBu_r,
and the written pictures for their colours, their size and that drawing
them imports no matplotlib (its import alone cost more than the drawing).
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
from PIL import Image

from core.changes.canvas import diverging, nice_ticks
from core.changes.regions import Region
from core.changes.render import (
    BACKGROUND_RGB,
    render_deviation,
    render_histogram,
    splat,
    view_rotation,
)

ROOT = Path(__file__).resolve().parents[1]


def _loop_splat(points: np.ndarray, normals: np.ndarray, rgb: np.ndarray, rotation: np.ndarray,
                centre: np.ndarray, half_extent: float, pixels: int, spacing: float) -> np.ndarray:
    """The splat as it was: one depth-compared write per square offset."""
    cam = (points - centre) @ rotation.T
    scale = pixels / (2.0 * half_extent)
    col = np.floor((cam[:, 0] + half_extent) * scale).astype(np.int64)
    row = np.floor((half_extent - cam[:, 1]) * scale).astype(np.int64)
    shade = 0.78 + 0.22 * np.clip(np.abs(normals @ rotation[2]), 0.0, 1.0)
    colour = rgb * shade[:, None]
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


def _sphere(count: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    normals = rng.normal(size=(count, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    return 20.0 * normals + rng.normal(0.0, 0.05, (count, 1)) * normals, normals


def test_splat_matches_the_per_offset_depth_buffer_pixel_for_pixel() -> None:
    points, normals = _sphere(20_000, seed=1)
    rgb = np.random.default_rng(2).uniform(0.0, 1.0, (len(points), 3))
    centre, half = np.zeros(3), 0.55 * float(np.linalg.norm(points.max(0) - points.min(0)))
    for spacing in (0.05, 0.4, 1.2):  # squares of 1, 2-3 and 6 pixels
        for az, el in ((-90.0, 30.0), (0.0, 89.0), (33.0, -10.0)):
            rot = view_rotation(az, el)
            new = splat(points, normals, rgb, rot, centre, half, 200, spacing=spacing)
            old = _loop_splat(points, normals, rgb, rot, centre, half, 200, spacing)
            np.testing.assert_array_equal(new, old)


def test_colour_map_is_matplotlibs_rdbu_r() -> None:
    from matplotlib import colormaps

    x = np.linspace(0.0, 1.0, 1001)
    np.testing.assert_allclose(diverging(x), colormaps["RdBu_r"](x)[:, :3], atol=0.015)  # its 256-entry table


def test_ticks_are_round_and_cover_the_range() -> None:
    ticks = nice_ticks(-2.3, 2.3, 7)
    np.testing.assert_allclose(ticks, [-2.0, -1.0, 0.0, 1.0, 2.0])
    assert len(nice_ticks(0.0, 0.37, 9)) >= 5


def test_pictures_show_the_change_and_import_no_matplotlib(tmp_path: Path) -> None:
    script = f"""
import sys
import numpy as np
sys.path.insert(0, {str(ROOT)!r})
from tests.test_render_speedpath import draw
draw({str(tmp_path)!r})
print("matplotlib" in sys.modules)
"""
    run = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, cwd=ROOT,
                         timeout=300)
    assert run.returncode == 0, run.stderr
    assert run.stdout.strip() == "False"
    deviation = np.asarray(Image.open(tmp_path / "deviation.png").convert("RGB")).astype(int)
    r, g, b = deviation[..., 0], deviation[..., 1], deviation[..., 2]
    blue = int(((b > r + 80) & (b > g + 40)).sum())
    red = int(((r > b + 80) & (r > g + 80)).sum())
    # The removed cap is blue on the panels that face it; red only in the key and the scale.
    assert blue > 2000 and red < 0.5 * blue
    green = int(((g > r + 60) & (g > b + 60)).sum())
    assert green > 200  # the refined bottom, seen from the side panels, and its swatch
    histogram = Image.open(tmp_path / "histogram.png")
    assert histogram.size == (800, 450)
    pixels = np.asarray(histogram.convert("RGB")).astype(int)
    assert ((pixels[..., 2] > pixels[..., 0] + 80).sum()) > 500  # the removed bars


def draw(folder: str) -> None:
    """A sphere with a removed cap (distances -1 there), drawn into ``folder``."""
    points, normals = _sphere(30_000, seed=3)
    cap = points[:, 2] > 17.0
    distance = np.where(cap, -1.0, np.random.default_rng(4).normal(0.0, 0.03, len(points)))
    distance[points[:, 0] < -19.0] = np.nan
    region = np.where(cap, 0, -1)
    centroid = points[cap].mean(axis=0)
    reg = Region(id=0, kind="removed", points=int(cap.sum()), area=100.0, volume=42.0, max_depth=1.0,
                 centroid=(float(centroid[0]), float(centroid[1]), float(centroid[2])),
                 bbox={"min": points[cap].min(0).tolist(), "max": points[cap].max(0).tolist()},
                 mean_distance=-1.0)
    refinement = np.where(points[:, 2] < -19.0, 0, -1)  # the bottom: a refinement, drawn green
    refined = Region(id=0, kind="removed", points=int((refinement >= 0).sum()), area=10.0, volume=1.0,
                     max_depth=0.1, centroid=(0.0, 0.0, -20.0), bbox={"min": [0, 0, 0], "max": [0, 0, 0]},
                     mean_distance=-0.1)
    render_deviation(Path(folder) / "deviation.png", points, normals, distance, region,
                     level_of_detection=0.1, regions=[reg], units="mm", title="sphere",
                     refinement=refinement, refinements=[refined])
    render_histogram(Path(folder) / "histogram.png", distance, level_of_detection=0.1, units="mm",
                     title="sphere")
