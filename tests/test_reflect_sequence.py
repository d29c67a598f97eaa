"""Issue 5's carving sequence: four changes to the repaired knight, each reflected into the last result.

Each step changes the true workpiece (three carves, then a glued-on
handle as in the paper), scans it on the simulated turntable in two new
random rest poses (placements) with 0.1 mm noise, registers both scans to
the previous *reflected* model (no ground truth pose) and reflects them.
One placement cannot see all of step 2's carve, which cuts into both sides
of a crevice (the benchmark's single-placement run shows what that costs). At every step the
result must be a closed volume within issue 5's tolerances of the truth,
with the volume change measured against the model the step started from.
The steps and tools are the benchmark's (``bench/reflect.py``), so the
figures in ``bench/RESULTS.md`` are this test's.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest
import trimesh

from bench.reflect import PLACEMENT_SEED_STEP, scan, sequence_steps, surface_distances
from core.errors import RegistrationError
from core.mesh.checks import MeshChecks, mesh_checks
from core.reflect.mesh import reflect_mesh
from simulators.workpiece import Workpiece

MEAN_DISTANCE_MM = 0.2
VOLUME_CHANGE_REL = 0.10


def upright_knight(data_dir) -> Workpiece:
    """The repaired knight with its height (the file's y axis) along z."""
    piece = Workpiece.from_file(data_dir / "knight.stl")
    upright = np.eye(4)
    upright[:3, :3] = [[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]]
    return Workpiece.from_mesh(piece.mesh.copy().apply_transform(upright))


@dataclass(frozen=True)
class Step:
    name: str
    checks: MeshChecks
    applied_kinds: frozenset
    true_change_mm3: float
    measured_change_mm3: float
    mean_mm: float
    changed_mean_mm: float


@pytest.fixture(scope="module")
def sequence(data_dir) -> list[Step]:
    """Run the four steps once; each reflects into the previous step's result."""
    piece = upright_knight(data_dir)
    model, model_volume = piece.mesh, piece.volume
    steps = []
    for seed, (name, tool) in enumerate(sequence_steps(), start=101):
        piece, normal = tool(piece)
        clouds = [scan(piece, normal, seed + PLACEMENT_SEED_STEP * k, quick=False)[0] for k in range(2)]
        result = reflect_mesh(model, clouds, seed=seed)
        checks = mesh_checks(result.mesh)
        distance, changed = surface_distances(result.mesh, piece.mesh, model)
        steps.append(Step(name, checks,
                          frozenset(r.kind for r in result.regions if r.action != "skipped"),
                          piece.volume - model_volume, float(checks.volume) - model_volume,
                          float(distance.mean()), float(distance[changed].mean())))
        model, model_volume = result.mesh, float(checks.volume)
    return steps


@pytest.mark.slow
def test_every_step_is_a_closed_volume(sequence: list[Step]) -> None:
    assert len(sequence) == 4
    for step in sequence:
        checks = step.checks
        assert checks.closed_volume, step


@pytest.mark.slow
def test_each_step_reflects_its_kind_of_change(sequence: list[Step]) -> None:
    for step in sequence:
        if "handle" in step.name:
            # The handle is united; a carve the previous steps left partly
            # unreflected may be seen (and removed) as well.
            assert "added" in step.applied_kinds, step
        else:
            assert step.applied_kinds == {"removed"}, step


@pytest.mark.slow
def test_every_step_is_within_the_mean_distance_of_the_truth(sequence: list[Step]) -> None:
    for step in sequence:
        assert step.mean_mm <= MEAN_DISTANCE_MM, step
        # Over the changed surface alone (the untouched triangles match the
        # truth exactly and keep the whole-surface mean low).
        assert step.changed_mean_mm <= 2.5 * MEAN_DISTANCE_MM, step


@pytest.mark.slow
def test_every_step_changes_the_volume_within_ten_percent(sequence: list[Step]) -> None:
    for step in sequence:
        error = abs(step.measured_change_mm3 - step.true_change_mm3)
        assert error <= VOLUME_CHANGE_REL * abs(step.true_change_mm3), step


def test_a_different_object_of_similar_size_is_refused(data_dir) -> None:
    """The knight's model and a scan of a block about its size: no reflection."""
    knight = upright_knight(data_dir)
    extents = np.sort(knight.mesh.extents)[::-1]
    block = Workpiece.from_mesh(trimesh.creation.box(extents=extents * [0.9, 0.8, 0.7]))
    cloud, _ = scan(block, np.array([0.0, 0.0, 1.0]), 7, quick=True)
    with pytest.raises(RegistrationError):
        reflect_mesh(knight.mesh, cloud, seed=7)
