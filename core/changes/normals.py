"""The scan's and the reference's normals as the comparison needs them: outward, at the noise's scale.

A cylinder tilted by a noisy normal cuts through the surface and its medians
measure the tilt, not the change; so normals fitted over a few neighbours
are re-fitted over balls of several noise sigmas before the comparison.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from core.points.noise import neighbourhood_radius
from core.points.normals import estimate_normals
from core.types import PointCloud

#: Normals are fitted over balls of this many noise sigmas (angle error
#: about 2 sigma / (R sqrt(m)): a degree or two).
NORMAL_BALL_SIGMAS = 5.0
#: ... unless the given normals' likely scale, this many neighbours (a
#: scanner's few-pixel window, our own 16-neighbour fits), reaches as far.
NORMAL_POINTS = 32
#: Points per normal fit at most (bounds the cost at high noise).
NORMAL_MAX_POINTS = 300


def outward_normals(cloud: PointCloud) -> np.ndarray:
    """The cloud's unit normals, estimated and oriented outward when it has none.

    Returns
    -------
    normals : (n, 3) float64
    """
    if cloud.normals is not None and len(cloud.normals) == len(cloud):
        normals = np.asarray(cloud.normals, dtype=np.float64)
        norm = np.linalg.norm(normals, axis=1, keepdims=True)
        if np.all(np.isfinite(normals)) and np.all(norm > 0):
            return normals / norm
    return estimate_normals(np.asarray(cloud.points, dtype=np.float64), k=16)


def noise_scale_normals(points: np.ndarray, normals: np.ndarray, sigma: float, *,
                        seed: int = 0) -> np.ndarray:
    """Normals re-fitted over balls of :data:`NORMAL_BALL_SIGMAS` noise sigmas when the given ones are finer.

    A plane through the few neighbours within the point spacing tilts with
    every noisy point once the noise is comparable to the spacing (M3C2's
    normal scale is set from the roughness for the same reason). Where the
    given normals' likely scale (the ``NORMAL_POINTS``-th neighbour) already
    reaches that ball, they are kept. The ball is several spacings wide, so
    the plane is fitted at seeds a third of a ball apart and each point
    takes its nearest seed's normal.

    Parameters
    ----------
    points, normals : (n, 3) float
        ``normals`` unit and oriented outward; only their side is kept.
    sigma : float
        The cloud's noise normal to the surface.

    Returns
    -------
    normals : (n, 3) float64
    """
    ball = NORMAL_BALL_SIGMAS * float(sigma)
    n = len(points)
    if n <= NORMAL_POINTS:
        return normals
    fine = neighbourhood_radius(points, NORMAL_POINTS, seed=seed)
    if ball <= fine:
        return normals
    # A disc of `fine` holds NORMAL_POINTS points; seeds a third of a ball apart.
    seeds_wanted = int(np.clip(n * np.pi * (3.0 * fine / ball) ** 2 / NORMAL_POINTS, 1000, n))
    rng = np.random.default_rng(seed)
    seeds = np.sort(rng.choice(n, seeds_wanted, replace=False)) if seeds_wanted < n else np.arange(n)
    tree = cKDTree(points)
    fitted = np.empty((len(seeds), 3))
    for start in range(0, len(seeds), 4000):
        part = seeds[start:start + 4000]
        dist, nbr = tree.query(points[part], k=min(NORMAL_MAX_POINTS, n), distance_upper_bound=ball,
                               workers=-1)
        fitted[start:start + len(part)] = _plane_normals(points, dist, nbr)
    _, nearest = cKDTree(points[seeds]).query(points, workers=-1)
    out = fitted[nearest]
    out[np.einsum("ij,ij->i", out, normals) < 0] *= -1
    return out



def _plane_normals(points: np.ndarray, dist: np.ndarray, nbr: np.ndarray) -> np.ndarray:
    """Least-squares plane normal through each row's found neighbours.

    Parameters
    ----------
    points : (n, 3) float
    dist, nbr : (m, k)
        A kd-tree's answer, nearest first, ``inf`` where missing.

    Returns
    -------
    normals : (m, 3) float64
        Unit, either side.
    """
    valid = np.isfinite(dist)
    # Missing neighbours sort last; at the noise's scale most of the k
    # columns are missing, and products over them would only add zeros.
    width = max(int(valid.sum(axis=1).max(initial=0)), 1)
    valid, nbr = valid[:, :width], nbr[:, :width]
    weight = valid.astype(np.float64)
    x = np.take(points, np.where(valid, nbr, 0), axis=0)  # points[...], gathered faster
    mean = np.einsum("mk,mkj->mj", weight, x) / weight.sum(axis=1, keepdims=True)
    centred = (x - mean[:, None, :]) * weight[..., None]
    cov = np.einsum("mki,mkj->mij", centred, centred)
    return np.linalg.eigh(cov)[1][:, :, 0]
