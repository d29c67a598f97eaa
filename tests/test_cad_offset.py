"""Per-face offsets keep the solid valid and every other face in place."""

from __future__ import annotations

import math

import pytest

from core.cad import parts
from core.cad.faces import describe_faces
from core.cad.offset import offset_faces


def _face(shape, kind: str, normal_z: float | None = None) -> int:
    for info in describe_faces(shape):
        if info.kind != kind:
            continue
        if normal_z is None or abs(info.params["normal"][2] - normal_z) < 1e-9:
            return info.face_id
    raise AssertionError(f"no {kind} face")


@pytest.mark.parametrize(("kind", "normal_z", "distance_mm", "volume_change_mm3"), [
    # A hole filed wider by 2.3 mm (material removed: negative offset).
    ("cylinder", None, -2.3, -math.pi * (7.3**2 - 5.0**2) * 10.0),
    # A top face (the base's) sanded down by 1.0 mm.
    ("plane", 1.0, -1.0, None),
    # The bottom face built up by 0.8 mm.
    ("plane", -1.0, 0.8, None),
    # The hole narrowed by 0.5 mm (material added on the wall).
    ("cylinder", None, 0.5, math.pi * (5.0**2 - 4.5**2) * 10.0),
])
def test_one_face_moves_the_rest_stay(kind, normal_z, distance_mm, volume_change_mm3) -> None:
    shape = parts.holder(hole_radius_mm=5.0)  # the hole runs through a 10 mm upright
    face_id = _face(shape, kind, normal_z)
    before = describe_faces(shape)
    result = offset_faces(shape, {face_id: distance_mm})
    assert parts.is_valid(result.shape)
    after = describe_faces(result.shape)
    assert len(after) == len(before)
    moved = after[result.matches[face_id]]
    if kind == "cylinder":
        # A hole (concave): removing material grows the radius.
        assert moved.params["radius_mm"] == pytest.approx(5.0 - distance_mm, abs=1e-9)
    else:
        assert moved.params["offset_mm"] == pytest.approx(before[face_id].params["offset_mm"] + distance_mm, abs=1e-9)
    for fid, deviation in result.deviation_mm.items():
        assert deviation < 0.01, f"face {fid} moved {deviation} mm"
    if volume_change_mm3 is None:
        area = before[face_id].area_mm2
        volume_change_mm3 = area * distance_mm
    assert parts.volume_mm3(result.shape) - parts.volume_mm3(shape) == pytest.approx(volume_change_mm3, rel=1e-6)


def test_two_faces_at_once_and_bad_face_id() -> None:
    shape = parts.holder()
    hole, top = _face(shape, "cylinder"), _face(shape, "plane", 1.0)
    result = offset_faces(shape, {hole: -1.5, top: -0.5})
    assert parts.is_valid(result.shape)
    assert max(result.deviation_mm.values()) < 0.01
    with pytest.raises(ValueError):
        offset_faces(shape, {99: 1.0})
    unchanged = offset_faces(shape, {hole: 0.0})
    assert unchanged.shape is shape


def test_countersink_cone_and_dome_sphere() -> None:
    from OCP.BRepAlgoAPI import BRepAlgoAPI_Cut, BRepAlgoAPI_Fuse
    from OCP.BRepPrimAPI import BRepPrimAPI_MakeCone, BRepPrimAPI_MakeSphere
    from OCP.gp import gp_Ax2, gp_Dir, gp_Pnt

    plate = parts.box(30, 30, 10)
    # A countersink (cone opening upwards) reamed 0.5 mm deeper into the material.
    sink = BRepPrimAPI_MakeCone(gp_Ax2(gp_Pnt(15, 15, 4), gp_Dir(0, 0, 1)), 2.0, 6.0, 6.0).Shape()
    part = parts.only_solid(BRepAlgoAPI_Cut(plate, sink).Shape())
    cone = next(i for i in describe_faces(part) if i.kind == "cone")
    result = offset_faces(part, {cone.face_id: -0.5})
    assert parts.is_valid(result.shape) and max(result.deviation_mm.values()) < 0.01
    after = describe_faces(result.shape)[result.matches[cone.face_id]].params
    # Radius at the old reference plane grows by 0.5 / cos(half angle).
    half = math.radians(cone.params["half_angle_deg"])
    dz = cone.params["axis_point"][2] - after["axis_point"][2]
    assert after["ref_radius_mm"] + dz * math.tan(half) == pytest.approx(2.0 + 0.5 / math.cos(half), abs=1e-6)
    # A dome (convex sphere) built up 0.5 mm.
    dome = parts.only_solid(BRepAlgoAPI_Fuse(plate, BRepPrimAPI_MakeSphere(gp_Pnt(15, 15, 10), 5.0).Shape()).Shape())
    sphere = next(i for i in describe_faces(dome) if i.kind == "sphere")
    grown = offset_faces(dome, {sphere.face_id: 0.5})
    assert parts.is_valid(grown.shape) and max(grown.deviation_mm.values()) < 0.01
    assert describe_faces(grown.shape)[grown.matches[sphere.face_id]].params["radius_mm"] == pytest.approx(5.5)


def test_all_bspline_export_is_recognised_and_offset(tmp_path) -> None:
    # Some CAD tools write every face as a B-spline: recognise the canonical
    # surfaces, and rebuild them so the offset is a true bigger cylinder.
    from OCP.BRepBuilderAPI import BRepBuilderAPI_NurbsConvert

    from core.cad.step import read_step_geometry, write_step

    nurbs = BRepBuilderAPI_NurbsConvert(parts.holder(), True).Shape()
    model = read_step_geometry(write_step(tmp_path / "nurbs.step", nurbs))
    infos = describe_faces(model.brep)
    assert all(i.params.get("stored_as") == "bspline" for i in infos)
    assert sorted(i.kind for i in infos) == ["cylinder"] + ["plane"] * 8
    hole = next(i for i in infos if i.kind == "cylinder")
    assert hole.params["radius_mm"] == pytest.approx(5.0, abs=1e-6) and hole.sign == -1.0
    result = offset_faces(model.brep, {hole.face_id: -2.3})
    assert parts.is_valid(result.shape)
    assert max(result.deviation_mm.values()) < 0.01
    moved = describe_faces(result.shape)[result.matches[hole.face_id]]
    assert moved.kind == "cylinder" and "stored_as" not in moved.params
    assert moved.params["radius_mm"] == pytest.approx(7.3, abs=1e-6)
