"""The benchmark's part and change generator (bench/generate): valid solids, true volumes, replayable seeds."""

from __future__ import annotations

import functools

import numpy as np
import pytest

from bench.generate.changes import ADD_TOOLS, REMOVE_TOOLS, make_change
from bench.generate.parts import PART_KINDS, make_part
from bench.generate.scans import point_truth, rest_pose, stable_faces
from bench.generate.surface import Surface
from core.mesh.checks import mesh_checks

#: Seeds of this test (any would do: the generator must hold for all).
SEEDS = (3, 41, 977)


#: Parts shared by the tests that do not test replaying.
part_of = functools.lru_cache(maxsize=None)(make_part)


def _closed(mesh) -> bool:
    checks = mesh_checks(mesh)
    return checks.closed_volume


@pytest.mark.parametrize("kind", PART_KINDS)
def test_parts_are_closed_manifolds_of_positive_volume(kind: str) -> None:
    for seed in SEEDS[:2] if kind in ("prismatic", "turned") else SEEDS[:1]:
        part = part_of(seed, kind)
        assert part.kind == kind
        assert len(part.solid.decompose()) == 1
        assert part.volume > 0
        assert _closed(part.mesh), part.name
        assert mesh_checks(part.mesh).volume == pytest.approx(part.volume, rel=1e-6)
        assert 10.0 <= part.size_mm <= 120.0 + 1e-6, part.name


@pytest.mark.parametrize("tool", REMOVE_TOOLS + ADD_TOOLS)
def test_change_truth_volume_is_the_booleans_volume_difference(tool: str) -> None:
    kind = "removed" if tool in REMOVE_TOOLS else "added"
    part = part_of(SEEDS[0], "prismatic" if tool in ("drill", "pocket", "block") else "organic")
    change = make_change(part, 11, kind=kind, tool=tool)
    assert _closed(change.mesh), change.description
    # The boolean's own volume difference, computed the other way round.
    diff = (part.solid - change.solid) if kind == "removed" else (change.solid - part.solid)
    assert change.volume_mm3 == pytest.approx(diff.volume(), rel=1e-6, abs=1e-6)
    assert change.volume_mm3 > 0
    assert change.signed_volume_mm3 == pytest.approx(change.solid.volume() - part.volume, rel=1e-9)
    assert change.depth_mm > 0


def test_seeds_replay_exactly() -> None:
    for seed, kind in ((SEEDS[1], "prismatic"), (SEEDS[2], "organic")):
        a, b = make_part(seed, kind), make_part(seed, kind)
        assert a.name == b.name
        assert np.array_equal(a.mesh.vertices, b.mesh.vertices)
        assert np.array_equal(a.mesh.faces, b.mesh.faces)
        ca, cb = make_change(a, seed), make_change(b, seed)
        assert (ca.kind, ca.tool, ca.description) == (cb.kind, cb.tool, cb.description)
        assert np.array_equal(ca.mesh.vertices, cb.mesh.vertices)
        pa = rest_pose(a.mesh, np.random.default_rng(seed))
        pb = rest_pose(b.mesh, np.random.default_rng(seed))
        assert np.array_equal(pa, pb)
    assert make_part(SEEDS[0], "prismatic").name != make_part(SEEDS[1], "prismatic").name


def test_rest_pose_stands_on_a_stable_face() -> None:
    part = part_of(SEEDS[1], "prismatic")
    faces = stable_faces(part.mesh)
    assert sum(f.weight for f in faces) == pytest.approx(1.0)
    pose = rest_pose(part.mesh, np.random.default_rng(5))
    placed = part.mesh.copy().apply_transform(pose)
    assert placed.bounds[0][2] == pytest.approx(0.0, abs=1e-9)
    # A face lies flat on the table: some hull facet's normal points straight down.
    down = [(pose[:3, :3] @ f.normal)[2] for f in faces]
    assert max(-d for d in down) == pytest.approx(1.0, abs=1e-9)
    # ... and the centre of mass is over it (the part does not tip).
    com = placed.center_mass
    hull = placed.convex_hull
    bottom = hull.vertices[np.abs(hull.vertices[:, 2]) < 1e-6]
    assert bottom[:, 0].min() <= com[0] <= bottom[:, 0].max()
    assert bottom[:, 1].min() <= com[1] <= bottom[:, 1].max()


def test_point_truth_marks_only_the_changed_surface() -> None:
    part = part_of(SEEDS[0], "organic")
    change = make_change(part, 5, kind="removed", tool="ball", depth_mm=(2.0, 2.5))
    old, new = Surface(part.mesh), Surface(change.mesh)
    far = change.where - 0.6 * part.size_mm * change.normal  # a point on the far side, unchanged
    on_old, _ = old.closest(far[None])
    carve_floor = change.where - change.normal * 0.5 * change.depth_mm
    truth = point_truth(np.vstack([on_old, carve_floor[None]]), old, new, (0.1, 0.3))
    assert not truth.changed[0]
    assert truth.changed[1] and truth.sign[1] < 0
