"""Acceptance checks on the clouds of a registration: are both surfaces, not scatter?

A cloud that is mostly noise (points scattered through the part's bounding
box) is "fitted" by any source with fitness 1: every source point has a
noise point nearby. What tells scatter from a surface is the cloud's own
local dimension: around a point of a surface sampled at any density, twice
the radius holds about 2**2 times the points; in scatter, 2**3 times; along
one laser line of a sparse scan, 2**1. The test looks at the cloud alone, so
it does not mistake a sparse scan (lines far apart) for scatter, as a test
of distances between the two clouds does.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from core.errors import RegistrationError
from core.points.kdtree import KDTree

logger = logging.getLogger(__name__)

#: The radius (a fraction of the cloud's bounding diagonal) at which the local
#: dimension is measured: wide against scanner noise (a noisy surface still
#: counts as two-dimensional) and narrow against the part.
DIMENSION_RADIUS_REL = 1.0 / 30.0
#: Local dimension above this is volume (scatter): halfway from a surface (2)
#: to space (3).
SCATTER_DIMENSION = 2.5
#: More than this share of a cloud's points in scatter: the cloud is mostly noise.
MAX_SCATTER_SHARE = 0.5
#: Points the dimension is measured on (a random subset), neighbours counted
#: among at most DIMENSION_POINTS of the cloud (the count is a ratio, so a
#: subset measures the same dimension).
QUERY_POINTS = 2000
DIMENSION_POINTS = 20000
#: Most neighbours counted at twice the radius (a surface saturates below this
#: only where it is dense, which lowers its measured dimension, never raises it).
MAX_NEIGHBOURS = 400


def check_not_scatter(src_points: np.ndarray, tgt_points: np.ndarray,
                      sources: tuple[Path | None, Path | None], *, seed: int = 0) -> None:
    """Refuse a pair when either cloud is mostly scatter (see :func:`scatter_share`).

    Parameters
    ----------
    src_points, tgt_points : (n, 3) and (m, 3) float
        The raw clouds.
    sources : the files the clouds came from, named in the error.
    seed : for the random subsets measured.

    Raises
    ------
    RegistrationError
        More than :data:`MAX_SCATTER_SHARE` of a cloud's points lie in scatter.
    """
    rng = np.random.default_rng(seed)
    for role, path, points in (("target", sources[1], tgt_points), ("source", sources[0], src_points)):
        share = scatter_share(points, rng)
        logger.debug("%s: %.1f%% of the points in scatter", role, 100 * share)
        if share > MAX_SCATTER_SHARE:
            named = f"{path}: " if path is not None else ""
            raise RegistrationError(
                f"{named}no trustworthy alignment: {share:.0%} of the {role} points lie in scatter "
                f"(local dimension over {SCATTER_DIMENSION:g}, a surface is 2); is the {role} "
                f"mostly noise?")


def scatter_share(points: np.ndarray, rng: np.random.Generator) -> float:
    """Share of a cloud's points whose neighbourhood fills space rather than a surface.

    Parameters
    ----------
    points : (n, 3) float
    rng : random generator for the subsets measured.

    Returns
    -------
    float
        Of up to :data:`QUERY_POINTS` points with at least 4 neighbours within
        the radius, the share whose local dimension ``log2(N(2r) / N(r))``
        exceeds :data:`SCATTER_DIMENSION`; 0 for a cloud too small to tell.
    """
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    points = points[np.isfinite(points).all(axis=1)]
    if len(points) < 50:
        return 0.0
    sample = _subset(points, DIMENSION_POINTS, rng)
    radius = DIMENSION_RADIUS_REL * float(np.linalg.norm(sample.max(axis=0) - sample.min(axis=0)))
    if not radius > 0:
        return 0.0
    k = min(len(sample), MAX_NEIGHBOURS)
    distance, _ = KDTree(sample).query(_subset(sample, QUERY_POINTS, rng), k=k,
                                       distance_upper_bound=2.0 * radius)
    inner = (distance <= radius).sum(axis=1)
    outer = np.isfinite(distance).sum(axis=1)
    counted = inner >= 4
    if not counted.any():
        return 0.0
    dimension = np.log2(outer[counted] / inner[counted])
    return float((dimension > SCATTER_DIMENSION).mean())


def _subset(points: np.ndarray, limit: int, rng: np.random.Generator) -> np.ndarray:
    if len(points) <= limit:
        return points
    return points[rng.choice(len(points), limit, replace=False)]
