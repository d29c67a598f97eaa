"""How far the lines of sight look for an addition (core.changes.evidence.added_reach).

A glued handle can stand taller than any removal goes deep: on a 35 mm
blob a handle's rod stood 12 mm over the old surface while the comparison's
``max_depth`` (a fifth of the part's diagonal) was 7 mm, and its top got no
evidence at all. The reach must cover the tallest new point that stands
off the reference, never fall below ``max_depth``, and not be set by a lone
stray point. Sizes are drawn fresh from the run's seed.
"""

from __future__ import annotations

import numpy as np
from conftest import run_seed

from core.changes.evidence import ADDED_REACH_RADII, added_reach

RADIUS_MM = 0.4


def _plate(rng: np.random.Generator, size_mm: float) -> np.ndarray:
    """Reference points 0.5 mm apart on z = 0, jittered."""
    u, v = np.meshgrid(np.arange(0.0, size_mm, 0.5), np.arange(0.0, size_mm, 0.5))
    points = np.column_stack([u.ravel(), v.ravel(), np.zeros(u.size)])
    return points + rng.normal(0.0, 0.05, size=points.shape)


def test_the_reach_covers_a_rod_taller_than_max_depth_and_ignores_a_stray() -> None:
    rng = np.random.default_rng([run_seed(), 883])
    size = float(rng.uniform(30.0, 50.0))
    reference = _plate(rng, size)
    max_depth = 0.2 * float(np.linalg.norm(np.ptp(reference, axis=0)))
    height = float(rng.uniform(1.2, 2.0) * max_depth)
    t = rng.uniform(0.0, 1.0, size=4000)
    # A rod standing on the middle of the plate, and one stray point far above.
    rod = np.column_stack([np.full(4000, size / 2), np.full(4000, size / 2), t * height])
    candidates = np.vstack([rod, [[size / 2, size / 2, 10.0 * size]]])
    reach = added_reach(candidates, reference, radius=RADIUS_MM, max_depth=max_depth)
    assert reach >= 0.99 * height, (reach, height)
    assert reach <= height + (ADDED_REACH_RADII + 1.0) * RADIUS_MM, (reach, height)


def test_a_scan_with_nothing_standing_off_keeps_max_depth() -> None:
    rng = np.random.default_rng([run_seed(), 884])
    reference = _plate(rng, float(rng.uniform(30.0, 50.0)))
    max_depth = 0.2 * float(np.linalg.norm(np.ptp(reference, axis=0)))
    near = reference[rng.choice(len(reference), 500, replace=False)] + [0.0, 0.0, 0.3]
    assert added_reach(near, reference, radius=RADIUS_MM, max_depth=max_depth) == max_depth
    assert added_reach(np.zeros((0, 3)), reference, radius=RADIUS_MM, max_depth=max_depth) == max_depth
