"""A model is checked as its single-precision file holds it (core.mesh.stored).

A boolean's result, computed in double precision, can hold two vertices
closer than a float32 step: in an STL they are one vertex, and the sliver
between them collapses. Fresh spheres from the run's seed, one edge made
that short by moving one of its vertices within a float32 step of the other.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh
from conftest import run_seed
from scipy.spatial import cKDTree

from core.io.files import read_mesh, write_mesh
from core.mesh.checks import mesh_checks
from core.mesh.stored import as_stored


def _sphere_with_a_short_edge(rng: np.random.Generator) -> tuple[trimesh.Trimesh, np.ndarray]:
    radius = float(rng.uniform(10.0, 80.0))
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=radius)
    sphere.apply_translation(rng.uniform(-100.0, 100.0, 3))
    a, b = sphere.edges_unique[int(rng.integers(len(sphere.edges_unique)))]
    vertices = np.array(sphere.vertices)
    # a on a float32 value, b within a tenth of a float32 step of it: one
    # vertex in the file, two in double precision.
    vertices[a] = vertices[a].astype(np.float32)
    step = np.abs(np.spacing(vertices[a].astype(np.float32))).astype(np.float64)
    vertices[b] = vertices[a] + 0.1 * step * rng.uniform(0.1, 1.0, 3)
    return trimesh.Trimesh(vertices, sphere.faces, process=False), vertices[a]


def _read_back(mesh: trimesh.Trimesh, path: Path) -> trimesh.Trimesh:
    write_mesh(path, mesh)
    raw = read_mesh(path)
    # Joined by position, as a slicer reads an STL.
    return trimesh.Trimesh(raw.vertices, raw.faces, process=True)


def test_a_model_is_as_its_stl_holds_it(tmp_path: Path) -> None:
    rng = np.random.default_rng([run_seed(), 171])
    mesh, joined = _sphere_with_a_short_edge(rng)
    assert len(np.unique(mesh.vertices, axis=0)) == len(mesh.vertices)  # distinct in double precision
    stored = as_stored(mesh)
    # The short edge collapsed: one vertex and its two faces fewer, still a closed volume.
    assert len(stored.vertices) == len(mesh.vertices) - 1
    assert len(stored.faces) == len(mesh.faces) - 2
    assert (np.abs(stored.vertices - joined.astype(np.float32)).max(axis=1) == 0).sum() == 1
    assert mesh_checks(stored).closed_volume
    assert np.isclose(stored.volume, mesh.volume, rtol=1e-3)
    back = _read_back(stored, tmp_path / "stored.stl")
    assert mesh_checks(back).closed_volume
    assert len(back.faces) == len(stored.faces)


def test_a_mesh_with_nothing_to_join_is_returned_as_it_is() -> None:
    rng = np.random.default_rng([run_seed(), 172])
    sphere = trimesh.creation.icosphere(subdivisions=2, radius=float(rng.uniform(5.0, 50.0)))
    assert as_stored(sphere) is sphere


def _boxes_meeting_at_an_edge(rng: np.random.Generator) -> trimesh.Trimesh:
    """Two boxes whose only contact is one edge: a closed surface in double precision, pinched there."""
    a = rng.uniform(5.0, 40.0, 3)
    b = np.array([*rng.uniform(5.0, 40.0, 2), a[2]])  # the same height: the whole edge is shared
    first = trimesh.creation.box(extents=a)
    first.apply_translation(a / 2)  # [0, a]
    second = trimesh.creation.box(extents=b)
    # Diagonally across the edge x = a_x, y = a_y.
    second.apply_translation([a[0] + b[0] / 2, a[1] + b[1] / 2, b[2] / 2])
    both = trimesh.Trimesh(np.vstack([first.vertices, second.vertices]),
                           np.vstack([first.faces, second.faces + len(first.vertices)]), process=False)
    both.apply_translation(rng.uniform(-100.0, 100.0, 3))
    return both


def test_a_pinch_is_pulled_apart_not_joined(tmp_path: Path) -> None:
    rng = np.random.default_rng([run_seed(), 173])
    mesh = _boxes_meeting_at_an_edge(rng)
    assert mesh_checks(mesh).closed_volume
    # Joined by position, as every reader of an STL does, the edge has four faces.
    joined = trimesh.Trimesh(mesh.vertices, mesh.faces, process=True)
    assert len(joined.vertices) < len(mesh.vertices) and not mesh_checks(joined).closed_volume
    stored = as_stored(mesh)
    assert len(stored.vertices) == len(mesh.vertices) and len(stored.faces) == len(mesh.faces)
    # (Vertices come out in sorted order.)
    moved = cKDTree(mesh.vertices).query(stored.vertices)[0].max()
    assert 0.0 < moved < 1e-3  # a hairline (mm), far below a scanner's noise
    assert mesh_checks(stored).closed_volume
    assert np.isclose(stored.volume, mesh.volume, rtol=1e-4)
    back = _read_back(stored, tmp_path / "pinched.stl")
    assert mesh_checks(back).closed_volume
    assert len(back.faces) == len(mesh.faces)
