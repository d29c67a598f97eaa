"""Scanner noise from the data itself, and the level of detection it implies.

Every threshold of change detection comes from here, so nothing is tied to
a unit: the same code reads a bunny in metres and a knight in millimetres.

* :func:`plane_fit_noise` estimates the per-point noise of a cloud from the
  residuals of local plane fits at the scale of the point spacing.
* :func:`neighbourhood_radius` picks the radius that holds a given number of
  points, the averaging scale of the comparison.
* :func:`level_of_detection` is M3C2's LoD95 (Lague et al. 2013) with the
  registration term outside the square root.
"""

from __future__ import annotations

import logging

import numpy as np
from scipy.spatial import cKDTree

logger = logging.getLogger(__name__)

#: Two-sided 95 % quantile of the normal distribution.
Z95 = 1.959964
#: The median of n normal samples has a standard error this many times
#: larger than their mean (sqrt(pi / 2)); the comparison uses medians.
MEDIAN_EFFICIENCY = 1.2533


def plane_fit_noise(points: np.ndarray, *, k: int = 16, sample: int = 4000, seed: int = 0) -> float:
    """Standard deviation of the noise normal to the surface.

    Fits a plane to each sampled point's ``k`` nearest neighbours; the
    smallest eigenvalue of the neighbourhood covariance is the mean squared
    residual. A fit through ``k`` points absorbs three degrees of freedom,
    and the median (robust to edges and corners, where the plane model is
    wrong) of a chi-square with ``k - 3`` degrees of freedom sits below its
    mean; both are corrected so that the value estimates sigma itself.

    Parameters
    ----------
    points : (n, 3) float
    k : int
        Neighbours per fit: small enough that curvature does not count as
        noise, large enough for a stable fit.
    sample : int
        At most this many fits.

    Returns
    -------
    sigma : float
        In the points' units; 0.0 for fewer than ``k`` points.
    """
    points = np.asarray(points, dtype=np.float64)
    n = len(points)
    if n <= k:
        return 0.0
    rng = np.random.default_rng(seed)
    query = points if n <= sample else points[rng.choice(n, sample, replace=False)]
    _, idx = cKDTree(points).query(query, k=k)
    nbr = points[idx]                                   # (m, k, 3)
    centred = nbr - nbr.mean(axis=1, keepdims=True)
    cov = np.einsum("mki,mkj->mij", centred, centred) / k
    smallest = np.linalg.eigvalsh(cov)[:, 0]            # mean squared residual per fit
    dof = k - 3
    # Wilson-Hilferty: median of chi2(dof) ~ dof * (1 - 2 / (9 dof))^3.
    median_chi2 = dof * (1.0 - 2.0 / (9.0 * dof)) ** 3
    sigma2 = float(np.median(np.maximum(smallest, 0.0))) * k / median_chi2
    return float(np.sqrt(sigma2))


def neighbourhood_radius(points: np.ndarray, count: int, *, sample: int = 2000, seed: int = 0) -> float:
    """Median distance to the ``count``-th nearest neighbour.

    A disc of this radius holds about ``count`` points whatever the
    scanner's sampling pattern (grid or random), so averages over it have
    a known number of samples.

    Parameters
    ----------
    points : (n, 3) float
    count : int
    """
    points = np.asarray(points, dtype=np.float64)
    n = len(points)
    if n < 2:
        return 0.0
    count = min(count, n - 1)
    rng = np.random.default_rng(seed)
    query = points if n <= sample else points[rng.choice(n, sample, replace=False)]
    dist, _ = cKDTree(points).query(query, k=count + 1)
    return float(np.median(dist[:, -1]))


def registration_error(residual_rms: float, sigma_reference: float, sigma_scan: float) -> float:
    """The part of the alignment residual that noise does not explain.

    Point-to-surface residuals of a perfect alignment spread by the two
    clouds' noise combined; whatever is left is misalignment, which biases
    every distance and so is added to the level of detection as it is.
    """
    excess = residual_rms**2 - sigma_reference**2 - sigma_scan**2
    return float(np.sqrt(excess)) if excess > 0 else 0.0


def level_of_detection(sigma_reference: float, n_reference: np.ndarray | float,
                       sigma_scan: float, n_scan: np.ndarray | float,
                       registration: float) -> np.ndarray:
    """M3C2's 95 % level of detection for median-of-neighbourhood distances.

    ``LoD95 = 1.96 * 1.25 * sqrt(s1^2 / n1 + s2^2 / n2) + reg``.

    Parameters
    ----------
    sigma_reference, sigma_scan : float
        Per-point noise of each input (0 for an exact model).
    n_reference, n_scan : (n,) int or float
        How many points each distance averaged on either side.
    registration : float
        Registration error, added outside the root because it is a bias
        shared by all points, not noise that averages out.

    Returns
    -------
    lod : (n,) float64
    """
    n1 = np.maximum(np.asarray(n_reference, dtype=np.float64), 1.0)
    n2 = np.maximum(np.asarray(n_scan, dtype=np.float64), 1.0)
    spread = np.sqrt(sigma_reference**2 / n1 + sigma_scan**2 / n2)
    return Z95 * MEDIAN_EFFICIENCY * spread + registration
