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


def plane_fit_noise(points: np.ndarray, *, k: int = 16, sample: int = 2000, seed: int = 0) -> float:
    """Standard deviation of the noise normal to the surface.

    A first estimate fits a plane to each sampled point's ``k`` nearest
    neighbours. That is right only while the points are spaced wider than
    the noise: when the noise exceeds the spacing, the nearest neighbours in
    3D are the ones whose noise happens to match the centre's, and the
    residuals shrink (at 0.6 mm noise and 0.2 mm spacing the first estimate
    is a third of the truth). So the estimate is refined on balls of
    :data:`NOISE_BALL_SIGMAS` times the current sigma, which take in the
    whole noise band, with a quadric height field as the local model so
    that curvature over the larger ball is not counted as noise; a few
    rounds converge.

    Each fit's residual sum of squares has ``m - p`` degrees of freedom
    (``p`` model parameters); the median over fits (robust to edges and
    corners, where the model is wrong) of the residuals scaled by the
    median of their chi-square estimates sigma itself.

    Parameters
    ----------
    points : (n, 3) float
    k : int
        Neighbours of the first estimate: small enough that curvature does
        not count as noise, large enough for a stable fit.
    sample : int
        At most this many fits per round.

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
    tree = cKDTree(points)
    dist, idx = tree.query(query, k=k, workers=-1)
    nbr = points[idx]                                   # (m, k, 3)
    centred = nbr - nbr.mean(axis=1, keepdims=True)
    cov = np.einsum("mki,mkj->mij", centred, centred) / k
    smallest = np.linalg.eigvalsh(cov)[:, 0]            # mean squared residual per fit
    sigma = float(np.sqrt(float(np.median(np.maximum(smallest, 0.0))) * k / _median_chi2(k - 3)))
    knn_radius = float(np.median(dist[:, -1]))
    radius = knn_radius
    for _ in range(NOISE_ROUNDS):
        wanted = max(knn_radius, NOISE_BALL_SIGMAS * sigma)
        if wanted <= 1.05 * radius:
            break
        radius = wanted
        refined = _quadric_noise(points, query[:REFINE_FITS], tree, radius)
        if refined is None:
            break
        sigma = refined
    return sigma


#: The refining balls reach this many sigmas: the whole noise band is in them.
NOISE_BALL_SIGMAS = 5.0
#: At most this many refinement rounds (the estimate settles in two or three).
NOISE_ROUNDS = 4
#: Fits per refinement round: each has hundreds of degrees of freedom, so
#: fewer are needed than for the small first fits.
REFINE_FITS = 500
#: Parameters of the quadric height field ``h = a u^2 + b uv + c v^2 + d u + e v + f``.
QUADRIC_PARAMETERS = 6


def _median_chi2(dof: np.ndarray | float) -> np.ndarray | float:
    """Wilson-Hilferty: the median of chi2(dof) is about ``dof * (1 - 2 / (9 dof))^3``."""
    dof = np.maximum(dof, 1.0)
    return dof * (1.0 - 2.0 / (9.0 * dof)) ** 3


def _quadric_noise(points: np.ndarray, query: np.ndarray, tree: cKDTree, radius: float) -> float | None:
    """Median noise sigma of quadric fits on balls of ``radius`` around ``query`` (None if too sparse)."""
    ratios = []
    for members in tree.query_ball_point(query, r=radius, workers=-1):
        m = len(members)
        if m < 3 * QUADRIC_PARAMETERS:
            continue
        x = points[members]
        x = x - x.mean(axis=0)
        # Local frame from the ball's covariance: the smallest axis is the normal.
        _, vecs = np.linalg.eigh(x.T @ x)
        u, v, h = x @ vecs[:, 1], x @ vecs[:, 2], x @ vecs[:, 0]
        design = np.column_stack([u * u, u * v, v * v, u, v, np.ones(m)])
        coef, *_ = np.linalg.lstsq(design, h, rcond=None)
        rss = float(np.sum((h - design @ coef) ** 2))
        ratios.append(rss / float(_median_chi2(m - QUADRIC_PARAMETERS)))
    if len(ratios) < 10:
        return None
    return float(np.sqrt(np.median(ratios)))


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
    dist, _ = cKDTree(points).query(query, k=count + 1, workers=-1)
    return float(np.median(dist[:, -1]))


def registration_error(distance: np.ndarray, expected_spread: np.ndarray) -> float:
    """The part of the distances' scatter that noise does not explain.

    A residual misalignment shows as a spatially varying bias of the
    distances over the unchanged surface: their robust spread exceeds what
    the noise predicts, and their median moves off zero. Both are added to
    the level of detection as a bias shared by all points.

    Parameters
    ----------
    distance : (n,) float, NaN for no data
    expected_spread : (n,) float
        Standard deviation each distance would have from noise alone.
    """
    has = ~np.isnan(distance)
    if has.sum() < 10:
        return 0.0
    d = distance[has]
    expected = float(np.median(expected_spread[has]))
    # Robust statistics within a generous band: the change itself must not
    # count as misalignment.
    quiet = d[np.abs(d - np.median(d)) <= 6.0 * max(expected, 1e-300)]
    if len(quiet) < 10:
        return 0.0
    centre = float(np.median(quiet))
    observed = 1.4826 * float(np.median(np.abs(quiet - centre)))
    return float(np.sqrt(max(observed**2 - expected**2, 0.0))) + abs(centre)


def distance_spread(sigma_reference: np.ndarray | float, n_reference: np.ndarray | float,
                    sigma_scan: np.ndarray | float, n_scan: np.ndarray | float) -> np.ndarray:
    """Standard deviation of a median-of-neighbourhoods distance from noise alone.

    ``1.25 * sqrt(s1^2 / n1 + s2^2 / n2)``; an exact model has ``s1 = 0``.
    """
    n1 = np.maximum(np.asarray(n_reference, dtype=np.float64), 1.0)
    n2 = np.maximum(np.asarray(n_scan, dtype=np.float64), 1.0)
    s1 = np.asarray(sigma_reference, dtype=np.float64)
    s2 = np.asarray(sigma_scan, dtype=np.float64)
    return MEDIAN_EFFICIENCY * np.sqrt(s1**2 / n1 + s2**2 / n2)


def level_of_detection(spread: np.ndarray, registration: float) -> np.ndarray:
    """M3C2's 95 % level of detection: ``1.96 * spread + reg``.

    Parameters
    ----------
    spread : (n,) float
        From :func:`distance_spread`.
    registration : float
        From :func:`registration_error`; outside the root because it is a
        bias shared by all points, not noise that averages out.

    Returns
    -------
    lod : (n,) float64
    """
    return Z95 * np.asarray(spread, dtype=np.float64) + registration
