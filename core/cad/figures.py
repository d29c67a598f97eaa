"""Per-face histograms of signed distances, like the paper's Figure 6."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from core.io.atomic import atomic_path


def write_face_histogram(path: str | Path, distance: np.ndarray, *, title: str,
                         offset_mm: float | None, spread_mm: float, unit: str = "mm") -> Path:
    """Write a PNG histogram of ``distance`` ((m,) float, signed) with the found offset marked.

    Written atomically; no global pyplot state is touched (Agg canvas).
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    d = np.asarray(distance, dtype=np.float64)
    d = d[np.isfinite(d)]
    fig = Figure(figsize=(6.0, 3.6), dpi=110)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    width = max(spread_mm / 2.0, 1e-6)
    span = (float(d.min()), float(d.max())) if len(d) else (-1.0, 1.0)
    bins = int(np.clip(np.ceil((span[1] - span[0]) / width), 10, 400))
    ax.hist(d, bins=bins, color="#4c72b0", edgecolor="none")
    ax.axvline(0.0, color="#888888", linewidth=1.0, linestyle=":", label="model surface")
    if offset_mm is not None:
        ax.axvline(offset_mm, color="#c44e52", linewidth=1.5, label=f"offset {offset_mm:+.3f} {unit}")
    ax.set_xlabel(f"signed distance to the face ({unit}); negative = material removed")
    ax.set_ylabel("points")
    ax.set_title(title, fontsize=10)
    ax.legend(fontsize=8, loc="upper right")
    fig.tight_layout()
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(str(tmp), format="png")
    return path
