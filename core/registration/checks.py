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
from typing import Any

import numpy as np

from core.errors import RegistrationError
from core.points.sampling import random_subset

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
#: A point whose count says volume is still on a surface when its neighbours
#: within the radius lie in a plane: the smallest principal variance under
#: this share of the largest (a disc of radius r has r²/4; noise of sigma
#: adds sigma², so this holds to a noise of about r/6; scatter in a ball has
#: all three alike). Two faces of a wall between one and two radii thick
#: count like volume (the wider ball holds both, the narrower one face): a
#: 36 mm square tube with 2 mm walls measured 73 % "scatter" by count alone.
PLANAR_RATIO = 0.1


def check_not_scatter(src_points: np.ndarray, tgt_points: np.ndarray,
                      sources: tuple[Path | None, Path | None], *, seed: int = 0,
                      surfaces: tuple[bool, bool] = (False, False)) -> None:
    """Refuse a pair when either cloud is mostly scatter (see :func:`scatter_share`).

    Parameters
    ----------
    src_points, tgt_points : (n, 3) and (m, 3) float
        The raw clouds.
    sources : the files the clouds came from, named in the error.
    seed : for the random subsets measured.
    surfaces : (source, target)
        Which cloud was sampled from a mesh: a surface by construction, not
        checked. (A small block's boss and rib put two or three faces in
        most balls of the test's radius: a sparse sample of it measured a
        local dimension of 2.66 at 62 % of its points.)

    Raises
    ------
    RegistrationError
        More than :data:`MAX_SCATTER_SHARE` of a cloud's points lie in scatter.
    """
    rng = np.random.default_rng(seed)
    for role, path, points, surface in (("target", sources[1], tgt_points, surfaces[1]),
                                        ("source", sources[0], src_points, surfaces[0])):
        if surface:
            continue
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
        exceeds :data:`SCATTER_DIMENSION` and whose neighbours within the
        radius do not lie in a plane (:data:`PLANAR_RATIO`); 0 for a cloud
        too small to tell.
    """
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    points = points[np.isfinite(points).all(axis=1)]
    if len(points) < 50:
        return 0.0
    # In the order drawn: the query subset below indexes this one.
    sample = points[random_subset(len(points), DIMENSION_POINTS, rng, ordered=False)]
    radius = DIMENSION_RADIUS_REL * float(np.linalg.norm(sample.max(axis=0) - sample.min(axis=0)))
    if not radius > 0:
        return 0.0
    query = sample[random_subset(len(sample), QUERY_POINTS, rng, ordered=False)]
    search = _search(sample, 2.0 * radius)
    inner, outer = _neighbour_counts(search, len(sample), query, radius)
    counted = inner >= 4
    if not counted.any():
        return 0.0
    dimension = np.log2(outer[counted] / inner[counted])
    suspect = np.flatnonzero(counted)[dimension > SCATTER_DIMENSION]
    if suspect.size:
        suspect = suspect[~_planar(search, sample, query[suspect], radius)]
    return float(len(suspect) / counted.sum())


def _planar(search: Any, points: np.ndarray, query: np.ndarray, radius: float) -> np.ndarray:
    """``(q,) bool``: the query points whose neighbours within ``radius`` lie in a plane (:data:`PLANAR_RATIO`).

    ``search`` is :func:`_search` over ``points``.
    """
    k = min(len(points), int(np.floor(MAX_NEIGHBOURS / 2.0**SCATTER_DIMENSION)) + 1)
    index, _, counts = search.hybrid_search(_tensor(query), radius, k)
    index, counts = index.numpy().astype(np.int64), counts.numpy().astype(np.int64).reshape(-1)
    valid = np.arange(index.shape[1])[None, :] < counts[:, None]
    near = points[np.where(valid, index, 0)]
    weight = valid[:, :, None].astype(np.float64)
    centre = (near * weight).sum(axis=1) / np.maximum(counts, 1)[:, None]
    offset = (near - centre[:, None, :]) * weight
    covariance = np.einsum("qki,qkj->qij", offset, offset) / np.maximum(counts, 1)[:, None, None]
    variances = np.linalg.eigvalsh(covariance)  # ascending
    return (counts >= 4) & (variances[:, 0] < PLANAR_RATIO * np.maximum(variances[:, 2], 1e-300))


def _neighbour_counts(search: Any, count: int, query: np.ndarray,
                      radius: float) -> tuple[np.ndarray, np.ndarray]:
    """Points within ``radius`` and within ``2 * radius`` of each query point, at most MAX_NEIGHBOURS.

    Parameters
    ----------
    search : the :func:`_search` over the cloud's points, built for ``2 * radius``
    count : how many points it holds
    query : (q, 3) float

    Returns
    -------
    inner, outer : (q,) int64
        Both counted among the :data:`MAX_NEIGHBOURS` nearest points within
        ``2 * radius``, except that ``outer`` is left at that cap where the
        inner count alone already rules scatter out.

    Notes
    -----
    A point with ``inner >= MAX_NEIGHBOURS / 2**SCATTER_DIMENSION`` cannot
    measure a dimension over :data:`SCATTER_DIMENSION` (``outer`` is capped),
    so the inner count is searched only that far, and the outer one only for
    the few points (on a surface) short of it: the same verdicts as counting
    400 neighbours of every point, in a sixth of the time. Open3D's hybrid
    search (k nearest within a radius) bounds each search by its radius.
    """
    cap = min(count, MAX_NEIGHBOURS)
    enough = min(cap, int(np.floor(MAX_NEIGHBOURS / 2.0**SCATTER_DIMENSION)) + 1)
    _, _, counts = search.hybrid_search(_tensor(query), radius, enough)
    inner = counts.numpy().astype(np.int64).reshape(-1)
    outer = np.full(len(query), cap, dtype=np.int64)
    few = np.flatnonzero(inner < enough)
    if few.size:
        _, _, counts = search.hybrid_search(_tensor(query[few]), 2.0 * radius, cap)
        outer[few] = counts.numpy().astype(np.int64).reshape(-1)
    return inner, outer


def _tensor(a: np.ndarray) -> Any:
    """``a`` as a float64 Open3D tensor on the CPU."""
    import open3d as o3d

    return o3d.core.Tensor(np.ascontiguousarray(a, dtype=np.float64), o3d.core.float64, o3d.core.Device("CPU:0"))


def _search(points: np.ndarray, radius: float) -> Any:
    """An Open3D hybrid kd-tree search over ``(n, 3)`` points, for radii up to ``radius``.

    Built once per cloud: the neighbour counts at both radii and the
    planarity of the suspects all query it.
    """
    import open3d as o3d

    search = o3d.core.nns.NearestNeighborSearch(_tensor(points))
    if not search.hybrid_index(radius):
        raise RuntimeError(f"could not build a kd-tree over {len(points)} points")
    return search
