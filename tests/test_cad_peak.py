"""Robust peak of a face's distances, and the consensus of pose and moved faces."""

from __future__ import annotations

import math

import numpy as np
import pytest

from core.cad import parts
from core.cad.consensus import _small_motion, find_consensus
from core.cad.faces import describe_faces
from core.cad.peak import robust_peak
from core.cad.sampling import sample_brep


def test_peak_recovers_offset_among_clutter() -> None:
    rng = np.random.default_rng(0)
    sigma = 0.1
    on_face = 2.3 + rng.normal(0.0, sigma, 2000)
    # A quarter as many strays spread over the neighbouring range (edges, other faces).
    clutter = rng.uniform(0.0, 3.0, 500)
    peak = robust_peak(np.concatenate([on_face, clutter, [np.nan]]), bandwidth=sigma)
    # The noise alone allows sigma / sqrt(n) = 0.0022 mm; the clutter's pull stays within 0.01.
    assert peak.value == pytest.approx(2.3, abs=0.01)
    assert peak.spread == pytest.approx(sigma, rel=0.15)
    assert 0.75 < peak.support < 0.85  # 2000 of 2500, plus the strays inside the window
    assert peak.std_error == pytest.approx(peak.spread / math.sqrt(peak.inliers))


def test_peak_beats_the_plain_histogram_bin() -> None:
    errors_robust, errors_hist = [], []
    for seed in range(10):
        rng = np.random.default_rng(seed)
        d = np.concatenate([-2.3 + rng.normal(0, 0.1, 800), rng.uniform(-2.3, 0.0, 150)])
        peak = robust_peak(d, bandwidth=0.1)
        errors_robust.append(abs(peak.value + 2.3))
        errors_hist.append(abs(peak.histogram_peak + 2.3))
    assert max(errors_robust) < 0.02
    assert np.mean(errors_robust) < np.mean(errors_hist)


def test_peak_rejects_bad_input() -> None:
    with pytest.raises(ValueError):
        robust_peak(np.array([np.nan]), bandwidth=0.1)
    with pytest.raises(ValueError):
        robust_peak(np.array([1.0, 2.0]), bandwidth=0.0)


def test_consensus_puts_the_change_on_the_face_that_moved() -> None:
    # Exact samples of the holder with the base's top 0.8 mm higher, then the
    # whole cloud shifted 0.8 mm down: it now fits the base top and "moves"
    # the upright's top and the hole instead, as a registration following
    # the majority of upward faces would leave it.
    shape = parts.holder()
    infos = describe_faces(shape)
    base_top = next(i.face_id for i in infos if i.kind == "plane" and i.params["offset_mm"] == 8.0
                    and i.params["normal"][2] > 0.9)
    bottom = next(i.face_id for i in infos if i.kind == "plane" and i.params["normal"][2] < -0.9)
    sample = sample_brep(shape, count=6000, seed=2)
    rng = np.random.default_rng(2)
    points = sample.points + rng.normal(0, 0.05, sample.points.shape)
    points[sample.face_index == base_top] += [0.0, 0.0, 0.8]
    keep = sample.face_index != bottom  # standing on it: the scanner never sees the bottom
    points, face_id = points[keep] - [0.0, 0.0, 0.8], sample.face_index[keep]
    result = find_consensus(points, face_id, infos, sigma=0.05, seed=0)
    assert set(result.moved) == {base_top}
    assert result.moved[base_top] == pytest.approx(0.8, abs=0.01)
    assert result.transform[2, 3] == pytest.approx(0.8, abs=0.01)
    assert np.allclose(result.transform[:3, :3], np.eye(3), atol=1e-3)


def test_small_motion_is_rigid() -> None:
    t = _small_motion(np.array([0.01, -0.02, 0.03]), np.array([1.0, 2.0, 3.0]), np.array([5.0, 5.0, 5.0]))
    assert np.allclose(t[:3, :3] @ t[:3, :3].T, np.eye(3))
    assert np.linalg.det(t[:3, :3]) == pytest.approx(1.0)
