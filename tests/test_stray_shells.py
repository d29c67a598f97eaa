"""core.mesh.repair.drop_stray_shells: an updated model has as many shells as the real object."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from core.mesh.checks import mesh_checks
from core.mesh.shells import drop_stray_shells, shell_counts


def _shell(mesh: trimesh.Trimesh, *, inward: bool = False) -> trimesh.Trimesh:
    faces = np.asarray(mesh.faces)[:, ::-1] if inward else np.asarray(mesh.faces)
    return trimesh.Trimesh(np.asarray(mesh.vertices), faces, process=False)


def _ball(centre: np.ndarray, radius: float, *, inward: bool = False) -> trimesh.Trimesh:
    ball = trimesh.creation.icosphere(subdivisions=1, radius=radius)  # 80 facets, like a boolean's bubble
    ball.apply_translation(centre)
    return _shell(ball, inward=inward)


def _joined(*meshes: trimesh.Trimesh) -> trimesh.Trimesh:
    return trimesh.util.concatenate(list(meshes))


@pytest.fixture
def rng() -> np.random.Generator:
    seed = int(np.random.SeedSequence().entropy % 2**32)
    print(f"seed {seed}")
    return np.random.default_rng(seed)


def _pose(rng: np.random.Generator) -> np.ndarray:
    pose = trimesh.transformations.random_rotation_matrix(rng.random(3))
    pose[:3, 3] = rng.uniform(-50, 50, 3)
    return pose


def test_bubbles_inside_and_specks_outside_are_dropped(rng: np.random.Generator) -> None:
    size = rng.uniform(20, 40)
    body = trimesh.creation.box(extents=[size, 0.8 * size, 0.6 * size])
    bubbles = [_ball(rng.uniform(-0.2, 0.2, 3) * size, rng.uniform(0.01, 0.05), inward=True) for _ in range(2)]
    speck = _ball(np.array([size, 0.0, 0.0]), 0.02)
    messy = _joined(body, *bubbles, speck).apply_transform(_pose(rng))
    assert shell_counts(messy) == (2, 2)
    clean, dropped = drop_stray_shells(messy, like=body)
    assert dropped == 3
    assert shell_counts(clean) == (1, 0)
    assert clean.volume == pytest.approx(body.volume, rel=1e-9)
    checks = mesh_checks(clean)
    assert checks.watertight and checks.winding_consistent


def test_a_hollow_part_keeps_its_cavity(rng: np.random.Generator) -> None:
    size = rng.uniform(20, 40)
    body = trimesh.creation.box(extents=[size] * 3)
    cavity = _shell(trimesh.creation.box(extents=[size / 3] * 3), inward=True)
    hollow = _joined(body, cavity)
    bubble = _ball(np.array([size * 0.4, 0.0, 0.0]), 0.03, inward=True)
    pose = _pose(rng)
    updated = _joined(hollow, bubble).apply_transform(pose)
    clean, dropped = drop_stray_shells(updated, like=hollow)
    assert dropped == 1 and shell_counts(clean) == (1, 1)
    assert clean.volume == pytest.approx(hollow.volume, rel=1e-9)


def test_two_real_parts_stay_two() -> None:
    left = trimesh.creation.box(extents=[10, 10, 10])
    right = trimesh.creation.box(extents=[10, 10, 10]).apply_translation([30, 0, 0])
    pair = _joined(left, right)
    same, dropped = drop_stray_shells(pair, like=pair)
    assert dropped == 0 and same is pair


def test_one_shell_is_returned_as_is() -> None:
    box = trimesh.creation.box(extents=[5, 6, 7])
    same, dropped = drop_stray_shells(box)
    assert same is box and dropped == 0
