"""Mesh repair: synthetic breakages with known answers, the shipped knight, refusals."""

from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest
import trimesh

from core.errors import InputError
from core.mesh.checks import MeshChecks, mesh_checks
from core.mesh.repair import repair_mesh
from core.mesh.solid import from_manifold, to_manifold


def _sphere() -> trimesh.Trimesh:
    return trimesh.creation.icosphere(subdivisions=3, radius=10.0)


def _assert_solid(mesh: trimesh.Trimesh) -> MeshChecks:
    checks = mesh_checks(mesh)
    assert checks.closed_volume, checks
    return checks


def _unmerged(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """Triangle soup as an STL reader gives it: three vertices per face."""
    return trimesh.Trimesh(mesh.vertices[mesh.faces].reshape(-1, 3),
                           np.arange(3 * len(mesh.faces)).reshape(-1, 3), process=False)


def test_clean_mesh_is_left_alone() -> None:
    sphere = _sphere()
    result = repair_mesh(sphere)
    assert result.steps == ()
    np.testing.assert_allclose(result.mesh.vertices, sphere.vertices)
    np.testing.assert_array_equal(result.mesh.faces, sphere.faces)


def test_triangle_soup_is_merged() -> None:
    sphere = _sphere()
    result = repair_mesh(_unmerged(sphere))
    checks = _assert_solid(result.mesh)
    assert len(result.mesh.vertices) == len(sphere.vertices)
    assert checks.genus == 0 and checks.euler_number == 2
    assert checks.volume == pytest.approx(sphere.volume, rel=1e-9)
    assert result.steps == (f"merged {3 * len(sphere.faces) - len(sphere.vertices)} duplicate vertices",)


def test_duplicate_faces_are_removed() -> None:
    sphere = _sphere()
    apart = [100, 400, 700, 1000, 1270]  # far from each other and from 0..24
    faces = np.vstack([sphere.faces, sphere.faces[:25], sphere.faces[apart, ::-1]])
    result = repair_mesh(trimesh.Trimesh(sphere.vertices, faces, process=False))
    _assert_solid(result.mesh)
    # The 25 same-wound copies go; the 5 opposite-wound copies cancel their originals,
    # leaving 5 one-triangle holes that are closed again.
    assert "removed 35 duplicate faces" in result.steps
    assert "closed 5 holes (max 3 edges)" in result.steps
    assert mesh_checks(result.mesh).volume == pytest.approx(sphere.volume, rel=1e-9)


def test_flipped_faces_are_rewound_outward() -> None:
    sphere = _sphere()
    rng = np.random.default_rng(3)
    faces = sphere.faces.copy()
    flip = rng.random(len(faces)) < 0.3
    faces[flip] = faces[flip][:, ::-1]
    result = repair_mesh(trimesh.Trimesh(sphere.vertices, faces, process=False))
    _assert_solid(result.mesh)
    assert f"fixed winding of {int(flip.sum())} faces" in result.steps
    np.testing.assert_array_equal(result.mesh.faces, sphere.faces)


def test_inside_out_mesh_is_turned_outward() -> None:
    sphere = _sphere()
    result = repair_mesh(trimesh.Trimesh(sphere.vertices, sphere.faces[:, ::-1], process=False))
    assert mesh_checks(result.mesh).volume == pytest.approx(sphere.volume, rel=1e-9)


def test_small_hole_is_closed_close_to_the_surface() -> None:
    sphere = _sphere()
    hole = np.unique(sphere.vertex_faces[0])
    hole = hole[hole >= 0]
    faces = np.delete(sphere.faces, hole, axis=0)
    result = repair_mesh(trimesh.Trimesh(sphere.vertices, faces, process=False))
    _assert_solid(result.mesh)
    assert f"closed 1 holes (max {len(hole)} edges)" in result.steps
    # A five-triangle cap out of 1280: the volume barely moves.
    assert mesh_checks(result.mesh).volume == pytest.approx(sphere.volume, rel=5e-3)


def test_hole_larger_than_limit_is_refused() -> None:
    sphere = _sphere()
    cap = np.flatnonzero(sphere.triangles_center[:, 2] > 6.0)
    faces = np.delete(sphere.faces, cap, axis=0)
    mesh = trimesh.Trimesh(sphere.vertices, faces, process=False)
    with pytest.raises(InputError, match=r"knob\.stl: cannot be repaired: 1 holes larger than 8 edges"):
        repair_mesh(mesh, max_hole_edges=8, path="knob.stl")
    # With a generous limit the same cap is closed.
    _assert_solid(repair_mesh(mesh, max_hole_edges=500).mesh)


def test_flat_sheet_is_refused() -> None:
    sheet = trimesh.Trimesh([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], [[0, 1, 2], [0, 2, 3]],
                            process=False)
    with pytest.raises(InputError, match="cannot be repaired: encloses no volume"):
        repair_mesh(sheet)


def test_bow_tie_edge_is_split_into_two_manifold_solids() -> None:
    # Two unit cubes that share only the edge x = y = 1: four faces meet there.
    a = trimesh.creation.box(bounds=[[0, 0, 0], [1, 1, 1]])
    b = trimesh.creation.box(bounds=[[1, 1, 0], [2, 2, 1]])
    joined = trimesh.Trimesh(np.vstack([a.vertices, b.vertices]),
                             np.vstack([a.faces, b.faces + len(a.vertices)]), process=True)
    assert not mesh_checks(joined).watertight  # that edge has four faces
    result = repair_mesh(joined)
    assert "split 1 non-manifold edges" in result.steps
    checks = _assert_solid(result.mesh)
    assert checks.volume == pytest.approx(2.0)
    # Each cube keeps its own copy of the shared edge; manifold3d accepts the pair.
    assert to_manifold(result.mesh).volume() == pytest.approx(2.0)


def test_bow_tie_vertex_is_split() -> None:
    a = trimesh.creation.box(bounds=[[0, 0, 0], [1, 1, 1]])
    b = trimesh.creation.box(bounds=[[1, 1, 1], [2, 2, 2]])
    joined = trimesh.Trimesh(np.vstack([a.vertices, b.vertices]),
                             np.vstack([a.faces, b.faces + len(a.vertices)]), process=True)
    result = repair_mesh(joined)
    assert "split 1 non-manifold vertices" in result.steps
    assert _assert_solid(result.mesh).volume == pytest.approx(2.0)


def test_hollow_shell_keeps_its_cavity_inward() -> None:
    outer = trimesh.creation.icosphere(subdivisions=2, radius=10.0)
    inner = trimesh.creation.icosphere(subdivisions=2, radius=5.0)
    # Both shells wound outward, as a careless exporter might write them.
    mesh = trimesh.Trimesh(np.vstack([outer.vertices, inner.vertices]),
                           np.vstack([outer.faces, inner.faces + len(outer.vertices)]), process=False)
    result = repair_mesh(mesh)
    assert mesh_checks(result.mesh).volume == pytest.approx(outer.volume - inner.volume, rel=1e-9)
    assert to_manifold(result.mesh).status().name == "NoError"


def test_knight_repairs_and_keeps_its_geometry(data_dir) -> None:
    shipped = trimesh.load(data_dir / "knight.stl", process=False)
    result = repair_mesh(shipped)
    checks = _assert_solid(result.mesh)
    assert checks.genus == 0
    reference_volume = abs(trimesh.Trimesh(shipped.vertices, shipped.faces).volume)
    assert checks.volume == pytest.approx(reference_volume, rel=5e-3)
    # Every shipped vertex lies on the repaired surface (no remeshing, no drift).
    size = float(np.linalg.norm(shipped.extents))
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(result.mesh.vertices.astype(np.float32), result.mesh.faces.astype(np.uint32))
    distance = scene.compute_distance(shipped.vertices.astype(np.float32)).numpy()
    assert distance.max() < 1e-4 * size
    # And the result is a boolean operand.
    cut = to_manifold(result.mesh) - to_manifold(trimesh.creation.icosphere(radius=5.0).apply_translation(
        result.mesh.centroid))
    carved = from_manifold(cut)
    assert mesh_checks(carved).watertight
    assert carved.volume < checks.volume


def test_stanford_bunny_model_with_open_base_is_closed(data_dir) -> None:
    from core.io.files import read_mesh

    bunny = read_mesh(data_dir / "bun_zipper_res2.ply")  # metres, holes at the base
    assert not mesh_checks(bunny).watertight
    result = repair_mesh(bunny)
    _assert_solid(result.mesh)
    assert any(step.startswith("closed") for step in result.steps)
    # Nothing moves: the original vertices stay on the surface, except those of
    # the zero-thickness fins (oppositely wound duplicate pairs) that were removed.
    size = float(np.linalg.norm(bunny.extents))
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(result.mesh.vertices.astype(np.float32), result.mesh.faces.astype(np.uint32))
    used = np.unique(bunny.faces)
    distance = scene.compute_distance(bunny.vertices[used].astype(np.float32)).numpy()
    assert np.mean(distance < 1e-6 * size) > 0.99
    assert distance.max() < 0.01 * size
    # Its base holes are tens of edges: a small limit refuses instead.
    with pytest.raises(InputError, match=r"bun_zipper_res2.ply: cannot be repaired: \d+ holes larger than 10 edges"):
        repair_mesh(bunny, max_hole_edges=10, path=data_dir / "bun_zipper_res2.ply")


def test_touching_parts_of_a_boolean_survive_stl() -> None:
    import io

    from core.mesh.shells import separate_touching

    # Two cubes united along one shared edge: manifold3d keeps the contact as
    # two vertex copies per position, which an STL file welds into one edge.
    a = to_manifold(trimesh.creation.box((10, 10, 10)))
    b = to_manifold(trimesh.creation.box((10, 10, 10)).apply_translation((10, 10, 0)))
    united = from_manifold(a + b)
    welded = trimesh.load(io.BytesIO(united.export(file_type="stl")), file_type="stl")
    assert len(welded.vertices) == len(united.vertices) - 2 and not mesh_checks(welded).watertight
    moved = separate_touching(united.vertices, united.faces, 1e-3)
    assert np.abs(moved - united.vertices).max() <= 1e-3 + 1e-12
    fixed = trimesh.Trimesh(moved, united.faces, process=False)
    back = trimesh.load(io.BytesIO(fixed.export(file_type="stl")), file_type="stl")
    checks = mesh_checks(back)
    assert checks.closed_volume
    assert back.volume == pytest.approx(2000.0, rel=1e-4)


@pytest.mark.parametrize("broken", ["open", "three_faces_on_an_edge"])
def test_a_mesh_manifold3d_refuses_is_an_answer_not_an_exception(broken: str) -> None:
    """manifold3d 4.0 raises ManifoldError from its constructor where 3.x set status():
    either way the core answers (mesh_checks, manifold_refusal) or raises its own error."""
    from core.errors import NotManifoldError
    from core.mesh.solid import manifold_refusal

    box = trimesh.creation.box((10.0, 10.0, 10.0))
    if broken == "open":
        mesh = trimesh.Trimesh(box.vertices, box.faces[:-1], process=False)
    else:  # a face given twice: its edges have three faces each
        mesh = trimesh.Trimesh(box.vertices, np.vstack([box.faces, box.faces[:1]]), process=False)
    assert manifold_refusal(mesh) is not None
    assert mesh_checks(mesh).manifold is False
    with pytest.raises(NotManifoldError, match="not a manifold solid"):
        to_manifold(mesh)
    assert isinstance(NotManifoldError("x"), InputError)
    assert manifold_refusal(box) is None and mesh_checks(box).manifold is True


def test_closed_volume_is_one_rule_for_every_fact() -> None:
    box = trimesh.creation.box((10.0, 10.0, 10.0))
    checks = mesh_checks(box)
    assert checks.closed_volume and checks.problem is None
    assert list(checks.to_dict()) == ["watertight", "winding_consistent", "manifold", "volume", "genus",
                                      "euler_number", "faces"]
    # Faces turned inward: still watertight, consistently wound and manifold, but no volume.
    inward = mesh_checks(trimesh.Trimesh(box.vertices, box.faces[:, ::-1], process=False))
    assert inward.watertight and inward.winding_consistent
    assert inward.volume == pytest.approx(-1000.0) and not inward.closed_volume
    assert "encloses no volume" in str(inward.problem)
    # One face missing: open, so no closed volume whatever the volume says.
    open_box = mesh_checks(trimesh.Trimesh(box.vertices, box.faces[:-1], process=False))
    assert not open_box.watertight and not open_box.closed_volume and open_box.genus is None
    assert "watertight=False" in str(open_box.problem)
