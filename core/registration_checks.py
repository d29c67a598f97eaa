"""Acceptance checks on a found pose beyond overlap and residual: do the two clouds lie on each other?

A target that is mostly noise (points scattered through the part's
bounding box) is "fitted" by any source with fitness 1: every source point
has a noise point nearby. What tells it from a surface is how the points
near the aligned source spread away from it.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from core.errors import RegistrationError
from core.kdtree import KDTree

logger = logging.getLogger(__name__)

#: The band around each aligned cloud, in inlier distances, whose points the
#: surface test counts (:func:`check_surfaces_meet`).
SURFACE_BAND = 2.0
#: Below this share of the band's points within the inlier distance, the
#: points near the other cloud are mostly scatter. Points spread through
#: space fill the band in proportion to its width: 1 / SURFACE_BAND of them
#: lie in the inner inlier distance; points on a matching surface, all of
#: them. With S surface and V scattered points in the band the share is
#: (S + V / 2) / (S + V), which is below 3/4 exactly when V > S: when most
#: of what lies there is noise.
MIN_SURFACE_SHARE = 0.5 * (1.0 + 1.0 / SURFACE_BAND)
#: Most points of each cloud the surface test queries (random subsets).
SURFACE_POINTS = 100000


def check_surfaces_meet(src_points: np.ndarray, tgt_points: np.ndarray, tgt_tree: KDTree,
                        transform: np.ndarray, inlier: float, sources: tuple[Path | None, Path | None],
                        *, seed: int = 0, limit: int = 400000) -> None:
    """Refuse the pose unless each cloud lies on the other where they meet (see :data:`MIN_SURFACE_SHARE`).

    Parameters
    ----------
    src_points, tgt_points : (n, 3) and (m, 3) float
        The raw clouds; ``tgt_tree`` a kd-tree over ``tgt_points``.
    transform : (4, 4) float
        The pose found (source -> target).
    inlier : float
        The final inlier distance (data units).
    sources : the files the clouds came from, named in the error.
    limit : most aligned source points the tree over them holds.

    Raises
    ------
    RegistrationError
        Of one cloud's points within ``SURFACE_BAND`` inlier distances of the
        other, too few are within one: scatter, or surfaces that cross.
    """
    rng = np.random.default_rng(seed)
    moved = src_points @ transform[:3, :3].T + transform[:3, 3]
    band = SURFACE_BAND * inlier
    checks = (("target", sources[1], KDTree(_subset(moved, limit, rng)), tgt_points),
              ("source", sources[0], tgt_tree, moved))
    for role, path, other_tree, points in checks:
        distance, _ = other_tree.query(_subset(points, SURFACE_POINTS, rng), k=1, distance_upper_bound=band)
        near = int(np.isfinite(distance).sum())
        on = int((distance <= inlier).sum())
        share = on / near if near else 0.0
        logger.debug("%s points near the other cloud: %d, %.1f%% of them within %.3g", role, near,
                     100 * share, inlier)
        if share < MIN_SURFACE_SHARE:
            named = f"{path}: " if path is not None else ""
            raise RegistrationError(
                f"{named}no trustworthy alignment: of the {role} points within {band:.3g} of the "
                f"aligned {'source' if role == 'target' else 'target'}, only {share:.0%} lie on it "
                f"(a surface gives nearly all, scatter {1 / SURFACE_BAND:.0%}); is the {role} "
                f"mostly noise, or a different object?")


def _subset(points: np.ndarray, limit: int, rng: np.random.Generator) -> np.ndarray:
    if len(points) <= limit:
        return points
    return points[rng.choice(len(points), limit, replace=False)]
