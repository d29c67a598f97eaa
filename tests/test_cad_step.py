"""STEP in and out: round trip, units, assemblies, bad files."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from core.cad import parts
from core.cad.faces import describe_faces
from core.cad.step import quiet_occt, read_step_geometry, triangulate, write_step
from core.errors import InputError
from core.io.files import read_geometry


def _write_raw(path: Path, shape, unit: str = "MM") -> None:
    """Write a STEP with a chosen length unit, as another CAD tool would."""
    from OCP.Interface import Interface_Static
    from OCP.STEPControl import STEPControl_AsIs, STEPControl_Writer

    writer = STEPControl_Writer()
    with quiet_occt():
        Interface_Static.SetCVal_s("write.step.unit", unit)
        writer.Transfer(shape, STEPControl_AsIs)
        writer.Write(str(path))
        Interface_Static.SetCVal_s("write.step.unit", "MM")


def test_round_trip_keeps_faces_and_volume(tmp_path: Path) -> None:
    shape = parts.holder(hole_radius_mm=4.0)
    out = write_step(tmp_path / "holder.step", shape)
    geometry = read_geometry(out)  # through core.io.files's suffix registry
    assert geometry.kind == "brep"
    assert geometry.meta["units"] == "mm" and geometry.meta["solids"] == 1
    assert parts.volume_mm3(geometry.brep) == pytest.approx(parts.volume_mm3(shape), rel=1e-9)
    kinds = sorted(f.kind for f in describe_faces(geometry.brep))
    assert kinds == ["cylinder"] + ["plane"] * 8  # L-shaped holder: 8 planes and the hole
    # The triangulation is closed, wound outwards and close to the exact volume.
    assert geometry.mesh.is_watertight
    assert geometry.mesh.volume == pytest.approx(parts.volume_mm3(shape), rel=1e-3)
    assert len(geometry.meta["triangle_face"]) == len(geometry.mesh.faces)
    assert not list(tmp_path.glob(".*tmp*")), "temporary file left behind"


def test_file_in_inches_is_read_in_mm(tmp_path: Path) -> None:
    shape = parts.box(25.4, 50.8, 12.7)
    path = tmp_path / "inch.stp"
    _write_raw(path, shape, unit="INCH")
    text = path.read_text().upper()
    assert "INCH" in text and "50.8" not in text  # coordinates really are in inches
    geometry = read_step_geometry(path)
    assert geometry.meta["file_units"] == "inch"
    extent = geometry.mesh.bounds[1] - geometry.mesh.bounds[0]
    np.testing.assert_allclose(extent, [25.4, 50.8, 12.7], atol=1e-6)


def test_assembly_of_two_solids_is_fused(tmp_path: Path) -> None:
    from OCP.BRep import BRep_Builder
    from OCP.BRepBuilderAPI import BRepBuilderAPI_Transform
    from OCP.gp import gp_Trsf, gp_Vec
    from OCP.TopoDS import TopoDS_Compound

    a = parts.box(10, 10, 10)
    move = gp_Trsf()
    move.SetTranslation(gp_Vec(5, 0, 0))
    b = BRepBuilderAPI_Transform(parts.box(10, 10, 10), move, True).Shape()
    compound = TopoDS_Compound()
    builder = BRep_Builder()
    builder.MakeCompound(compound)
    builder.Add(compound, a)
    builder.Add(compound, b)
    path = write_step(tmp_path / "assembly.step", compound)
    geometry = read_step_geometry(path)
    assert geometry.meta["solids"] == 2
    # Overlapping 10 mm cubes offset by 5 mm: union is 15 x 10 x 10.
    assert parts.volume_mm3(geometry.brep) == pytest.approx(1500.0, rel=1e-9)


def test_truncated_step_is_one_clear_line(tmp_path: Path) -> None:
    good = write_step(tmp_path / "good.step", parts.holder())
    bad = tmp_path / "truncated.step"
    text = good.read_text()
    bad.write_text(text[: len(text) // 3])
    with pytest.raises(InputError) as info:
        read_geometry(bad)
    message = str(info.value)
    assert "truncated.step" in message and "\n" not in message


@pytest.mark.parametrize("content", ["", "not a step file at all\n", "ISO-10303-21;\nEND-ISO-10303-21;\n"])
def test_empty_or_garbage_step(tmp_path: Path, content: str) -> None:
    path = tmp_path / "bad.step"
    path.write_text(content)
    with pytest.raises(InputError, match=r"bad\.step"):
        read_geometry(path)


def test_step_without_a_solid(tmp_path: Path) -> None:
    from OCP.BRepBuilderAPI import BRepBuilderAPI_MakeFace
    from OCP.gp import gp_Pln

    face = BRepBuilderAPI_MakeFace(gp_Pln(), 0.0, 10.0, 0.0, 10.0).Face()
    path = write_step(tmp_path / "sheet.step", face)
    with pytest.raises(InputError, match=r"sheet\.step.*no solid"):
        read_geometry(path)


def test_triangulation_follows_part_size() -> None:
    # A part 10x larger gets chords 10x longer, so the triangle count stays put.
    small, _ = triangulate(parts.holder())
    big, owners = triangulate(parts.holder(base_mm=(400.0, 300.0, 80.0), upright_mm=(100.0, 280.0),
                                           hole_radius_mm=50.0))
    assert 0.5 < len(big.faces) / len(small.faces) < 2.0
    assert set(owners.tolist()) == set(range(9))


def test_closed_shell_without_a_solid_becomes_one(tmp_path: Path) -> None:
    # Surface-model exports (a closed shell, no solid entity) are read as solids.
    from OCP.TopAbs import TopAbs_SHELL
    from OCP.TopExp import TopExp_Explorer

    shell = TopExp_Explorer(parts.box(10, 20, 30), TopAbs_SHELL).Current()
    path = write_step(tmp_path / "shell.step", shell)
    geometry = read_step_geometry(path)
    assert parts.volume_mm3(geometry.brep) == pytest.approx(6000.0, rel=1e-9)
    assert parts.is_valid(geometry.brep)
