"""Workpiece tools: each carve or addition changes the volume by its known amount."""

from __future__ import annotations

import os
import time

import numpy as np
import pytest
import trimesh

from core.errors import InputError
from core.mesh.checks import mesh_checks
from simulators.workpiece import Workpiece, WorkpieceFile

# Polygonal tools match the true tool's volume; allow 0.5 % for where they overlap.
TOOL_REL = 0.005


@pytest.fixture()
def block() -> Workpiece:
    """A 40 x 30 x 20 mm block, its top face at z = 20."""
    return Workpiece.from_mesh(trimesh.creation.box(bounds=[[0, 0, 0], [40, 30, 20]]))


def _closed(w: Workpiece) -> None:
    checks = mesh_checks(w.mesh)
    assert checks.closed_volume, checks


def test_block_volume(block: Workpiece) -> None:
    assert block.volume == pytest.approx(24000.0)
    assert block.units == "mm"


def test_carve_sphere_removes_a_half_ball(block: Workpiece) -> None:
    carved = block.carve_sphere([20, 15, 20], 5.0)
    _closed(carved)
    half_ball = 2 / 3 * np.pi * 5.0**3
    assert block.volume - carved.volume == pytest.approx(half_ball, rel=TOOL_REL)
    assert block.volume == pytest.approx(24000.0)  # the original is untouched


def test_drill_removes_a_cylinder(block: Workpiece) -> None:
    drilled = block.drill([20, 15, 20], [0, 0, -1], 3.0, 8.0)
    _closed(drilled)
    assert block.volume - drilled.volume == pytest.approx(np.pi * 9.0 * 8.0, rel=TOOL_REL)
    # The hole's floor is 8 mm down.
    v = drilled.mesh.vertices
    wall = v[(np.linalg.norm(v[:, :2] - [20, 15], axis=1) < 3.1) & (v[:, 2] < 19.99)]
    assert wall[:, 2].min() == pytest.approx(12.0, abs=1e-6)


def test_drill_at_an_angle(block: Workpiece) -> None:
    direction = np.array([1.0, 0.0, -1.0])
    drilled = block.drill([10, 15, 20], direction, 2.0, 5.0)
    removed = block.volume - drilled.volume
    # A tilted entry removes a little more than the straight part (the wedge above start).
    assert np.pi * 4.0 * 5.0 * (1 - TOOL_REL) < removed < np.pi * 4.0 * 7.0


def test_saw_cut_removes_a_slot(block: Workpiece) -> None:
    cut = block.saw_cut([20, 15, 20], [0, 0, 1], width_mm=1.5, depth_mm=6.0, length_mm=10.0,
                        along=[1, 0, 0])
    _closed(cut)
    assert block.volume - cut.volume == pytest.approx(1.5 * 6.0 * 10.0, rel=1e-9)
    lo, hi = np.array([15, 14.25, 14]), np.array([25, 15.75, 20])
    slot = cut.mesh.vertices[(cut.mesh.vertices > lo - 1e-9).all(1) & (cut.mesh.vertices < hi + 1e-9).all(1)]
    np.testing.assert_allclose(slot.min(axis=0), lo, atol=1e-9)


def test_file_stroke_removes_a_capsule_chain(block: Workpiece) -> None:
    # A buried stroke (an internal void) has an exact expected volume. The
    # capsules' sides are hulls of polygonal balls: allow 1 %.
    r = 2.0
    straight = block.file_stroke(np.array([[10, 15, 10], [15, 15, 10], [25, 15, 10]]), r)
    _closed(straight)
    capsule = np.pi * r**2 * 15.0 + 4 / 3 * np.pi * r**3
    assert block.volume - straight.volume == pytest.approx(capsule, rel=0.01)
    # A bent stroke of the same length removes a little less (the legs overlap at the bend).
    bent = block.file_stroke(np.array([[10, 15, 10], [20, 15, 10], [20, 20, 10]]), r)
    removed = block.volume - bent.volume
    assert np.pi * r**2 * 15.0 < removed < capsule


def test_add_box_and_sphere_add_material(block: Workpiece) -> None:
    grown = block.add_box([20, 15, 20], [10, 4, 6])
    _closed(grown)
    assert grown.volume - block.volume == pytest.approx(10 * 4 * 3, rel=1e-9)
    blob = block.add_sphere([20, 15, 20], 4.0)
    assert blob.volume - block.volume == pytest.approx(2 / 3 * np.pi * 64, rel=TOOL_REL)


def test_glue_repairs_and_unites_the_part(block: Workpiece) -> None:
    handle = trimesh.creation.box(bounds=[[45, 0, 0], [50, 5, 5]])
    soup = trimesh.Trimesh(handle.vertices[handle.faces].reshape(-1, 3),
                           np.arange(36).reshape(-1, 3), process=False)
    glued = block.glue(soup)
    _closed(glued)
    assert glued.volume == pytest.approx(24000.0 + 125.0)


def test_bad_tools_are_refused(block: Workpiece) -> None:
    with pytest.raises(ValueError, match="radius_mm must be > 0"):
        block.carve_sphere([0, 0, 0], 0.0)
    with pytest.raises(ValueError, match="direction must be a non-zero vector"):
        block.drill([0, 0, 0], [0, 0, 0], 1.0, 1.0)
    with pytest.raises(ValueError, match="removed the whole workpiece"):
        block.carve_sphere([20, 15, 10], 100.0)


def test_open_mesh_is_refused_without_repair() -> None:
    box = trimesh.creation.box()
    open_box = trimesh.Trimesh(box.vertices, box.faces[2:], process=False)
    with pytest.raises(InputError, match="not a closed"):
        Workpiece.from_mesh(open_box, repair=False)


def test_save_and_reload(block: Workpiece, tmp_path) -> None:
    path = block.carve_sphere([0, 0, 20], 5.0).save(tmp_path / "w.stl")
    again = Workpiece.from_file(path)
    assert again.volume == pytest.approx(24000.0 - np.pi * 125 / 3, rel=TOOL_REL)
    assert not list(tmp_path.glob(".*tmp*"))  # nothing left of the atomic write


def test_workpiece_file_reloads_on_change(block: Workpiece, tmp_path) -> None:
    path = block.save(tmp_path / "w.stl")
    watched = WorkpieceFile(path)
    first = watched.current()
    assert watched.changed and watched.generation == 1
    assert watched.current() is first and not watched.changed
    # Touching without changing the content is not a change.
    later = time.time() + 5
    os.utime(path, (later, later))
    assert watched.current() is first and not watched.changed
    block.carve_sphere([20, 15, 20], 5.0).save(path)
    second = watched.current()
    assert watched.changed and watched.generation == 2
    assert second.volume < first.volume
    # A half-written file keeps the last good workpiece until it is whole again.
    path.write_bytes(b"solid broken\n facet normal")
    assert watched.current() is second and not watched.changed
    block.save(path)
    assert watched.current().volume == pytest.approx(24000.0) and watched.changed


def test_workpiece_file_missing(tmp_path) -> None:
    with pytest.raises(InputError, match="no such file"):
        WorkpieceFile(tmp_path / "nope.stl").current()


def test_knight_carves(data_dir) -> None:
    knight = Workpiece.from_file(data_dir / "knight.stl")
    assert knight.repair_steps
    top = knight.mesh.vertices[np.argmax(knight.mesh.vertices[:, 1])]
    carved = knight.carve_sphere(top, 3.0)
    _closed(carved)
    assert 0 < knight.volume - carved.volume < 4 / 3 * np.pi * 27
