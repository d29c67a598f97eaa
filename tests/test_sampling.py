"""Area-weighted mesh sampling (the paper's step 1) and cloud measures."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from core.points.sampling import (
    bounding_diagonal,
    density_for_spacing,
    point_spacing,
    sample_mesh,
    surface_noise,
)


@pytest.fixture(scope="module")
def box() -> trimesh.Trimesh:
    return trimesh.creation.box([40.0, 10.0, 2.0])  # faces of very different areas


def test_count_and_density(box: trimesh.Trimesh) -> None:
    assert len(sample_mesh(box, count=1234).points) == 1234
    density = 3.0
    assert len(sample_mesh(box, density=density).points) == round(density * box.area)


def test_points_lie_on_the_surface_with_face_normals(box: trimesh.Trimesh) -> None:
    sample = sample_mesh(box, count=2000, seed=1)
    _, distance, _ = trimesh.proximity.closest_point(box, sample.points)
    assert distance.max() < 1e-9
    assert np.allclose(sample.normals, box.face_normals[sample.face_index])
    # Each point lies inside the triangle it names.
    tri = box.triangles[sample.face_index]
    bary = trimesh.triangles.points_to_barycentric(tri, sample.points)
    assert (bary > -1e-9).all()


def test_area_weighted(box: trimesh.Trimesh) -> None:
    # The share of points on each face matches its share of the area (binomial 4 sigma).
    n = 20000
    sample = sample_mesh(box, count=n, seed=2)
    share = np.bincount(sample.face_index, minlength=len(box.faces)) / n
    expected = box.area_faces / box.area
    sigma = np.sqrt(expected * (1 - expected) / n)
    assert (np.abs(share - expected) < 4 * sigma + 1e-12).all()


def test_reproducible_with_a_seed(box: trimesh.Trimesh) -> None:
    a, b = sample_mesh(box, count=500, seed=7), sample_mesh(box, count=500, seed=7)
    c = sample_mesh(box, count=500, seed=8)
    assert np.array_equal(a.points, b.points) and np.array_equal(a.face_index, b.face_index)
    assert not np.array_equal(a.points, c.points)


def test_bad_arguments(box: trimesh.Trimesh) -> None:
    with pytest.raises(ValueError, match="exactly one"):
        sample_mesh(box)
    with pytest.raises(ValueError, match="exactly one"):
        sample_mesh(box, density=1.0, count=10)
    with pytest.raises(ValueError, match="positive"):
        sample_mesh(box, density=-1.0)
    with pytest.raises(ValueError, match="positive"):
        sample_mesh(box, count=0)


def test_density_for_spacing_gives_that_spacing() -> None:
    # Sampling at density_for_spacing(s) gives a median nearest-neighbour gap near s.
    sphere = trimesh.creation.icosphere(4, radius=20.0)
    for spacing in (0.5, 1.0):
        sample = sample_mesh(sphere, density=density_for_spacing(spacing), seed=3)
        assert point_spacing(sample.points) == pytest.approx(spacing, rel=0.25)


def test_point_spacing_and_diagonal_on_a_grid() -> None:
    g = np.arange(20) * 0.5
    grid = np.stack(np.meshgrid(g, g, [0.0]), axis=-1).reshape(-1, 3)
    assert point_spacing(grid) == pytest.approx(0.5)
    assert bounding_diagonal(grid) == pytest.approx(9.5 * np.sqrt(2))
    assert point_spacing(grid[:1]) == 0.0


def test_surface_noise_measures_range_noise() -> None:
    rng = np.random.default_rng(4)
    flat = np.c_[rng.random((20000, 2)) * 100.0, np.zeros(20000)]
    assert surface_noise(flat) < 1e-9
    noisy = flat + np.c_[np.zeros((20000, 2)), rng.normal(0.0, 0.2, 20000)]
    # A plane fitted to 16 noisy neighbours absorbs a little of the noise.
    assert surface_noise(noisy, k=16) == pytest.approx(0.2, rel=0.2)
