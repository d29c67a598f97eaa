"""The outline of a change decided at a finer scale (core.changes.rim): grown inside, trimmed outside.

A disc-shaped dent on a plane, its distances averaged over each point's
twelve nearest (as the comparison does): the average spills past the
dent's rim and flags a band of unchanged surface. :func:`sharpen_outline`
takes that band out by the points' own raw distances, keeps every point
truly changed, and never trims a deep point whose own raw distance
understates it (the floor of a narrow slot made deeper, nearest the old
flank). Noise and sizes are drawn from the run's seed.
"""

from __future__ import annotations

import numpy as np
from conftest import run_seed
from scipy.spatial import cKDTree

from core.changes.rim import sharpen_outline

AVERAGED_POINTS = 12


def _dent(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray, float, float]:
    """Grid points on z = 0 (jittered), true depth of a ball dent, raw distances, noise sigma, its radius.

    The dent is a ball's cap, as a ball carve leaves: it runs out to nothing
    at its rim. Truly changed: deeper than three sigma; unchanged: under one.
    """
    spacing = 0.4
    axis = np.arange(-8.0, 8.0, spacing)
    xs, ys = np.meshgrid(axis, axis)
    points = np.column_stack([xs.ravel(), ys.ravel(), np.zeros(xs.size)])
    points[:, :2] += rng.uniform(-0.1, 0.1, (len(points), 2))
    radius = float(rng.uniform(2.5, 4.0))
    depth = float(rng.uniform(0.5, 0.9)) * radius  # steep at its rim, like a deep ball carve
    ball = (radius**2 + depth**2) / (2.0 * depth)  # the ball whose cap is radius wide, depth deep
    r = np.linalg.norm(points[:, :2], axis=1)
    true_depth = np.clip(np.sqrt(np.clip(ball**2 - r**2, 0.0, None)) - (ball - depth), 0.0, None)
    sigma = 0.03
    raw = -true_depth + rng.normal(0.0, sigma, len(points))
    return points, true_depth, raw, sigma, radius


def _averaged(tree: cKDTree, raw: np.ndarray) -> np.ndarray:
    _, near = tree.query(tree.data, k=AVERAGED_POINTS)
    return raw[near].mean(axis=1)


def _compared(rng: np.random.Generator):
    """A dent's points, normals, truth, raw and averaged distances, level of detection and what passes it."""
    points, true_depth, raw, sigma, _ = _dent(rng)
    tree = cKDTree(points)
    normals = np.tile([0.0, 0.0, 1.0], (len(points), 1))
    averaged = _averaged(tree, raw)
    lod = np.full(len(points), 2.0 * sigma)
    return tree, normals, true_depth, raw, averaged, lod, np.abs(averaged) > lod, sigma


def test_the_spill_past_a_rim_is_trimmed_and_the_change_kept() -> None:
    rng = np.random.default_rng([run_seed(), 181])
    tree, normals, true_depth, raw, averaged, lod, changed, sigma = _compared(rng)
    # Scored as the benchmark does: changed past three sigma, unchanged within one.
    truly_changed, truly_unchanged = true_depth > 3 * sigma, true_depth < sigma
    spill = changed & truly_unchanged
    assert spill.sum() > 10  # the average did spill over the rim
    out = sharpen_outline(tree, normals, lambda i: raw[i], averaged, changed, lod, 1.2, AVERAGED_POINTS)
    lost = changed & truly_changed & ~out
    assert lost.sum() <= 0.02 * (changed & truly_changed).sum(), lost.sum()  # next to nothing lost
    # At least a third of the spill goes (the rest stands too far out to call shallow).
    assert (out & truly_unchanged).sum() <= 0.67 * spill.sum(), ((out & truly_unchanged).sum(), spill.sum())


def test_a_deep_point_whose_own_distance_understates_it_is_not_trimmed() -> None:
    rng = np.random.default_rng([run_seed(), 182])
    tree, normals, true_depth, raw, averaged, lod, changed, sigma = _compared(rng)
    inside = true_depth > 3 * sigma
    # Deep in a narrow slot made deeper: the averaged comparison found 1.5 mm,
    # the point's own nearest old surface (a flank) says next to nothing.
    deep = inside & changed
    averaged = np.where(deep, -1.5, averaged)
    flank = np.where(deep, rng.normal(0.0, sigma, len(raw)), raw)
    out = sharpen_outline(tree, normals, lambda i: flank[i], averaged, changed, lod, 1.2, AVERAGED_POINTS)
    assert out[deep].all()
