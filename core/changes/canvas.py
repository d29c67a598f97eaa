"""Drawing on an RGB image array: text, boxes, lines, a colour map, one PNG encode.

The change pictures (:mod:`core.changes.render`) are a few panels of splatted
points and a little text. Drawn here with Pillow's ImageDraw on one image
and encoded once, they cost tens of milliseconds; a matplotlib figure of
the same cost seconds (its import, text layout and a second rasterisation
of the panels).

Text is DejaVu Sans (the font matplotlib ships, so the glyphs ``³ ± −`` are
there), else Pillow's own scalable default font.
"""

from __future__ import annotations

import importlib.util
from functools import lru_cache
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw, ImageFont

from core.io.atomic import atomic_path

Font = ImageFont.FreeTypeFont | ImageFont.ImageFont
RGB = tuple[int, int, int]

#: ColorBrewer's RdBu, 11 classes, blue (low) to red (high): matplotlib's
#: ``RdBu_r`` is the linear interpolation of these.
RDBU_R = np.array([
    (0.0196078431372549, 0.18823529411764706, 0.38039215686274508),
    (0.12941176470588237, 0.4, 0.67450980392156867),
    (0.2627450980392157, 0.57647058823529407, 0.76470588235294112),
    (0.5725490196078431, 0.77254901960784317, 0.87058823529411766),
    (0.81960784313725488, 0.89803921568627454, 0.94117647058823528),
    (0.96862745098039216, 0.96862745098039216, 0.96862745098039216),
    (0.99215686274509807, 0.85882352941176465, 0.7803921568627451),
    (0.95686274509803926, 0.6470588235294118, 0.50980392156862742),
    (0.83921568627450982, 0.37647058823529411, 0.30196078431372547),
    (0.69803921568627447, 0.09411764705882353, 0.16862745098039217),
    (0.40392156862745099, 0.0, 0.12156862745098039)])


def diverging(value: np.ndarray) -> np.ndarray:
    """``(n, 3)`` RGB in [0, 1] of values in [0, 1] on the RdBu_r colour map (0 blue, 1 red)."""
    x = np.clip(np.asarray(value, dtype=np.float64), 0.0, 1.0) * (len(RDBU_R) - 1)
    return np.stack([np.interp(x, np.arange(len(RDBU_R)), RDBU_R[:, c]) for c in range(3)], axis=-1)


def to_rgb8(colour: np.ndarray | tuple[float, float, float]) -> RGB:
    """An RGB colour in [0, 1] as 8-bit integers."""
    c = np.clip(np.round(np.asarray(colour, dtype=np.float64)[:3] * 255.0), 0, 255).astype(int)
    return int(c[0]), int(c[1]), int(c[2])


def hex_rgb(text: str) -> RGB:
    """``"#rrggbb"`` as 8-bit integers."""
    return int(text[1:3], 16), int(text[3:5], 16), int(text[5:7], 16)


@lru_cache(maxsize=8)
def font(size_px: int, bold: bool = False) -> Font:
    """DejaVu Sans at ``size_px`` pixels (bold if asked), else Pillow's default font."""
    spec = importlib.util.find_spec("matplotlib")
    name = "DejaVuSans-Bold.ttf" if bold else "DejaVuSans.ttf"
    for folder in (spec.submodule_search_locations or []) if spec is not None else []:
        path = Path(folder) / "mpl-data" / "fonts" / "ttf" / name
        if path.exists():
            return ImageFont.truetype(str(path), size_px)
    return ImageFont.load_default(size=size_px)


class Canvas:
    """A white RGB image and the drawing calls the change pictures make (pixels, y down)."""

    def __init__(self, width_px: int, height_px: int) -> None:
        self.image = Image.new("RGB", (width_px, height_px), (255, 255, 255))
        self.draw = ImageDraw.Draw(self.image)

    @property
    def size(self) -> tuple[int, int]:
        return self.image.size

    def paste(self, pixels: np.ndarray, left: int, top: int) -> None:
        """Put an ``(h, w, 3)`` float image in [0, 1] with its top-left corner at (left, top)."""
        rgb8 = np.clip(np.round(pixels * 255.0), 0, 255).astype(np.uint8)
        self.image.paste(Image.fromarray(rgb8, "RGB"), (left, top))

    def text_size(self, text: str, size_px: int, bold: bool = False) -> tuple[int, int]:
        """Width and height in pixels of one line of text."""
        box = self.draw.textbbox((0, 0), text, font=font(size_px, bold))
        return int(box[2] - box[0]), int(box[3] - box[1])

    def text(self, xy: tuple[float, float], text: str, size_px: int, *, anchor: str = "la",
             fill: RGB = (0, 0, 0), bold: bool = False) -> None:
        """One line of text; ``anchor`` as Pillow's (``"mm"`` centred, ``"la"`` left-top...)."""
        self.draw.text(xy, text, font=font(size_px, bold), fill=fill, anchor=anchor)

    def vertical_text(self, centre: tuple[float, float], text: str, size_px: int) -> None:
        """One line of text turned a quarter left (reading upward), centred at ``centre``."""
        w, h = self.text_size(text, size_px)
        strip = Image.new("RGB", (w + 4, h + 8), (255, 255, 255))
        ImageDraw.Draw(strip).text((2, 2), text, font=font(size_px), fill=(0, 0, 0))
        turned = strip.rotate(90, expand=True)
        self.image.paste(turned, (int(centre[0] - turned.width / 2), int(centre[1] - turned.height / 2)))

    def rectangle(self, box: tuple[float, float, float, float], *, fill: RGB | None = None,
                  outline: RGB | None = None, width: int = 1) -> None:
        self.draw.rectangle(box, fill=fill, outline=outline, width=width)

    def line(self, points: list[tuple[float, float]], fill: RGB = (0, 0, 0), width: int = 1) -> None:
        self.draw.line(points, fill=fill, width=width)

    def dashed_vertical(self, x: float, top: float, bottom: float, *, dash_px: int = 6,
                        fill: RGB = (0, 0, 0)) -> None:
        """A dashed vertical line (matplotlib's ``--``)."""
        y = top
        while y < bottom:
            self.draw.line([(x, y), (x, min(y + dash_px, bottom))], fill=fill, width=1)
            y += 1.6 * dash_px

    def label_box(self, xy: tuple[float, float], text: str, size_px: int) -> None:
        """Bold text in a white rounded box, its lower-left corner at ``xy``."""
        w, h = self.text_size(text, size_px, bold=True)
        x, y = xy
        self.draw.rounded_rectangle((x, y - h - 8, x + w + 8, y), radius=4, fill=(255, 255, 255),
                                    outline=(0, 0, 0))
        self.text((x + 4 + w / 2, y - 4 - h / 2), text, size_px, anchor="mm", bold=True)

    def save_png(self, path: str | Path) -> Path:
        """Encode once, written under a temporary name and renamed into place."""
        with atomic_path(path) as tmp:
            self.image.save(str(tmp), format="PNG", compress_level=3)
        return Path(path)


def nice_ticks(lo: float, hi: float, count: int = 7) -> np.ndarray:
    """About ``count`` round tick values (1, 2, 2.5 or 5 times a power of ten) within [lo, hi]."""
    span = hi - lo
    if not np.isfinite(span) or span <= 0:
        return np.array([lo])
    raw = span / max(count - 1, 1)
    power = 10.0 ** np.floor(np.log10(raw))
    step = next(m * power for m in (1.0, 2.0, 2.5, 5.0, 10.0) if m * power >= raw)
    first = np.ceil(lo / step) * step
    ticks = np.arange(first, hi + 0.5 * step, step)
    ticks = ticks[(ticks >= lo - 1e-9 * span) & (ticks <= hi + 1e-9 * span)]
    return np.where(np.abs(ticks) < 1e-9 * span, 0.0, ticks)


def tick_text(value: float) -> str:
    """A tick value as matplotlib would print it (−, no trailing zeros)."""
    text = f"{value:.6g}"
    return text.replace("-", "\u2212")
