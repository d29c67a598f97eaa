"""Noise estimation and the level of detection: known noise recovered, at any scale."""

from __future__ import annotations

import numpy as np
import pytest

from core.changes.m3c2 import masked_median
from core.points.noise import (
    distance_spread,
    level_of_detection,
    neighbourhood_radius,
    plane_fit_noise,
    registration_error,
)


def noisy_sphere(sigma: float, radius: float, n: int = 20_000, seed: int = 0) -> np.ndarray:
    """Points on a sphere with Gaussian noise along the normal."""
    rng = np.random.default_rng(seed)
    direction = rng.normal(size=(n, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    return direction * (radius + rng.normal(0.0, sigma, n))[:, None]


@pytest.mark.parametrize(("sigma", "radius"), [(0.1, 20.0), (0.5, 40.0), (1e-4, 0.05)])
def test_plane_fit_noise_recovers_sigma(sigma, radius):
    # 20k points on these spheres are spaced several sigma apart, as on a scan.
    estimate = plane_fit_noise(noisy_sphere(sigma, radius))
    assert estimate == pytest.approx(sigma, rel=0.15)


def test_plane_fit_noise_when_the_noise_exceeds_the_spacing():
    # 60k points on a 20 mm sphere are 0.3 mm apart, half the noise: the
    # nearest neighbours alone would see a third of it.
    points = noisy_sphere(0.6, 20.0, n=60_000, seed=3)
    assert plane_fit_noise(points) == pytest.approx(0.6, rel=0.15)


def test_neighbourhood_radius_holds_the_count():
    points = noisy_sphere(0.0, 10.0, n=30_000)
    r = neighbourhood_radius(points, 12)
    # Area per point on the sphere, times the count, is the disc's area.
    area_per_point = 4 * np.pi * 10.0**2 / len(points)
    assert np.pi * r**2 == pytest.approx(12 * area_per_point, rel=0.25)


def test_level_of_detection_follows_m3c2():
    spread = distance_spread(0.1, 12, 0.1, 12)
    assert float(spread) == pytest.approx(1.2533 * 0.1 * np.sqrt(2 / 12), rel=1e-3)
    lod = level_of_detection(np.array([spread]), 0.01)
    assert lod[0] == pytest.approx(1.96 * float(spread) + 0.01, rel=1e-3)


def test_registration_error_sees_a_bias_not_the_noise():
    rng = np.random.default_rng(0)
    expected = np.full(10_000, 0.05)
    noise_only = rng.normal(0.0, 0.05, 10_000)
    assert registration_error(noise_only, expected) < 0.02
    biased = noise_only + 0.1
    assert registration_error(biased, expected) == pytest.approx(0.1, abs=0.02)


def test_masked_median_matches_numpy():
    rng = np.random.default_rng(1)
    values = rng.normal(size=(500, 17))
    mask = rng.random((500, 17)) < 0.4
    mask[0] = False
    got = masked_median(values, mask)
    want = np.array([np.median(v[m]) if m.any() else np.nan for v, m in zip(values, mask, strict=True)])
    assert np.isnan(got[0])
    assert np.allclose(got[1:], want[1:])
