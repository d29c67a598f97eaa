"""The offset a face moved by: a robust mode of its signed distances.

A plain histogram's tallest bin is quantised to the bin width and pulled
by whatever else lands in the neighbouring bins (FINDINGS: 2.275 mm for a
2.3 mm change). Here the mode of a Gaussian kernel density is found on a
fine grid and refined by mean shift, then re-estimated as the mean of the
points within three standard deviations of it (the spread itself measured
from those points), which is unbiased for symmetric scanner noise.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

#: Inlier window in standard deviations, and the standard deviation of a
#: unit normal truncated to that window (to undo the truncation).
WINDOW_SIGMAS = 3.0
TRUNCATED_STD = 0.98659
ITERATIONS = 8


@dataclass(frozen=True)
class Peak:
    """A robust mode of a set of distances.

    Attributes
    ----------
    value : float
        The offset (mm, signed).
    spread : float
        Standard deviation of the inliers around it (mm).
    inliers : int
        Points within ``WINDOW_SIGMAS * spread`` of ``value``.
    support : float
        ``inliers`` as a share of all points: how much of the evidence
        agrees on this one value (the peak confidence, 0..1).
    std_error : float
        Standard error of ``value`` from the noise alone (mm).
    histogram_peak : float
        Centre of the tallest plain histogram bin (bin width ``spread``),
        kept for comparison with the paper's method.
    """

    value: float
    spread: float
    inliers: int
    support: float
    std_error: float
    histogram_peak: float

    def as_dict(self) -> dict[str, float | int]:
        return {"offset_mm": self.value, "spread_mm": self.spread, "points_used": self.inliers,
                "peak_confidence": self.support, "std_error_mm": self.std_error,
                "histogram_peak_mm": self.histogram_peak}


def robust_peak(distance: np.ndarray, bandwidth: float) -> Peak:
    """The dominant value of ``distance`` and how much of it agrees.

    Parameters
    ----------
    distance : (m,) float64
        Signed distances (NaNs are ignored).
    bandwidth : float
        Kernel width, about the noise standard deviation (mm).

    Raises
    ------
    ValueError
        No finite distances, or a bandwidth that is not positive.
    """
    d = np.asarray(distance, dtype=np.float64)
    d = d[np.isfinite(d)]
    if len(d) == 0:
        raise ValueError("no distances to find a peak in")
    if not bandwidth > 0:
        raise ValueError(f"bandwidth must be positive, got {bandwidth}")
    h = float(bandwidth)
    # Kernel density on a grid a quarter bandwidth fine: a histogram
    # convolved with the Gaussian kernel.
    step = h / 4.0
    lo, hi = float(d.min()) - 3 * h, float(d.max()) + 3 * h
    bins = max(1, min(math.ceil((hi - lo) / step), 200_000))
    counts, edges = np.histogram(d, bins=bins, range=(lo, hi))
    offsets = np.arange(-12, 13) * step
    kernel = np.exp(-0.5 * (offsets / h) ** 2)
    density = np.convolve(counts, kernel, mode="same")
    mode = float(0.5 * (edges[:-1] + edges[1:])[int(np.argmax(density))])
    # Mean shift with the same kernel: converges to the density's maximum.
    for _ in range(50):
        w = np.exp(-0.5 * ((d - mode) / h) ** 2)
        new = float((w * d).sum() / w.sum())
        if abs(new - mode) < 1e-7 * max(h, 1.0):
            mode = new
            break
        mode = new
    # Trimmed mean and spread around it, window from the measured spread.
    spread = h
    value = mode
    inside = np.abs(d - value) <= WINDOW_SIGMAS * spread
    for _ in range(ITERATIONS):
        inside = np.abs(d - value) <= WINDOW_SIGMAS * spread
        if inside.sum() < 3:
            break
        value = float(d[inside].mean())
        spread = max(float(d[inside].std()) / TRUNCATED_STD, 1e-3 * h)
    inside = np.abs(d - value) <= WINDOW_SIGMAS * spread
    n_in = int(inside.sum())
    hist_counts, hist_edges = np.histogram(d, bins=max(1, math.ceil((d.max() - d.min()) / spread)))
    top = int(np.argmax(hist_counts))
    return Peak(value=value, spread=spread, inliers=n_in, support=n_in / len(d),
                std_error=spread / math.sqrt(max(n_in, 1)),
                histogram_peak=float(0.5 * (hist_edges[top] + hist_edges[top + 1])))
