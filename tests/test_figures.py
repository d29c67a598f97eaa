"""The demo's generated knight: a closed solid, the same every time, one right pose."""

from __future__ import annotations

import numpy as np

from core.mesh.checks import mesh_checks
from simulators.figures import KNIGHT_HEIGHT_MM, chess_knight


def test_the_knight_is_a_closed_volume_standing_on_the_table() -> None:
    knight = chess_knight()
    checks = mesh_checks(knight)
    assert checks.closed_volume, checks.problem
    assert knight.bounds[0][2] == 0.0
    assert abs(float(knight.bounds[1][2]) - KNIGHT_HEIGHT_MM) < 1e-9
    assert len(knight.split(only_watertight=False)) == 1  # one body: the head is joined to the foot


def test_the_knight_is_the_same_every_call() -> None:
    a, b = chess_knight(), chess_knight()
    assert np.array_equal(a.vertices, b.vertices) and np.array_equal(a.faces, b.faces)


def test_the_knight_has_no_rotational_symmetry() -> None:
    # Registration needs one right answer: a half turn about the vertical axis
    # (the only symmetry a turned foot suggests) must not map the knight onto itself.
    knight = chess_knight()
    turned = knight.vertices * np.array([-1.0, -1.0, 1.0])
    distance = np.abs(knight.nearest.signed_distance(turned[::50]))
    assert float(distance.max()) > 5.0
