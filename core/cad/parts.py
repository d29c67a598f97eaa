"""Small solids built in OCP, for tests, benchmarks and the simulated bench.

The paper's part is a holder with a through-hole; here an L-shaped bracket
with a round hole through its upright, all dimensions in mm.
"""

from __future__ import annotations

from typing import Any


def box(length_mm: float, width_mm: float, height_mm: float) -> Any:
    """A box with one corner at the origin."""
    from OCP.BRepPrimAPI import BRepPrimAPI_MakeBox

    return BRepPrimAPI_MakeBox(length_mm, width_mm, height_mm).Shape()


def holder(*, hole_radius_mm: float = 5.0, base_mm: tuple[float, float, float] = (40.0, 30.0, 8.0),
           upright_mm: tuple[float, float] = (10.0, 28.0), hole_height_mm: float | None = None) -> Any:
    """An L-shaped holder: a base plate and an upright with a round through-hole.

    Like the paper's laser-pointer holder: the pointer goes through the hole
    in the upright. The base is ``length × width × thickness`` (x, y, z); the
    upright stands at the x = 0 end, ``upright_mm = (thickness along x,
    height above the base)``; the hole runs along x through the upright at
    ``hole_height_mm`` above the floor (default: the upright's middle). The
    part has no symmetry that could fool registration.
    """
    from OCP.BRepAlgoAPI import BRepAlgoAPI_Cut, BRepAlgoAPI_Fuse
    from OCP.BRepBuilderAPI import BRepBuilderAPI_Transform
    from OCP.BRepPrimAPI import BRepPrimAPI_MakeCylinder
    from OCP.gp import gp_Ax2, gp_Dir, gp_Pnt, gp_Trsf, gp_Vec
    from OCP.ShapeUpgrade import ShapeUpgrade_UnifySameDomain

    length, width, thickness = base_mm
    upright_x, upright_h = upright_mm
    plate = box(length, width, thickness)
    move = gp_Trsf()
    move.SetTranslation(gp_Vec(0.0, 0.0, thickness))
    upright = BRepBuilderAPI_Transform(box(upright_x, width, upright_h), move, True).Shape()
    body = BRepAlgoAPI_Fuse(plate, upright).Shape()
    if hole_height_mm is None:
        hole_height_mm = thickness + 0.5 * upright_h
    axis = gp_Ax2(gp_Pnt(0.0, 0.5 * width, hole_height_mm), gp_Dir(1.0, 0.0, 0.0))
    drill = BRepPrimAPI_MakeCylinder(axis, hole_radius_mm, upright_x).Shape()
    # Merge the coplanar faces the fuse split, as a CAD tool's export would have them.
    unify = ShapeUpgrade_UnifySameDomain(BRepAlgoAPI_Cut(body, drill).Shape(), True, True, True)
    unify.Build()
    return only_solid(unify.Shape())


def only_solid(shape: Any) -> Any:
    """The single solid inside ``shape`` (booleans return compounds)."""
    from OCP.TopAbs import TopAbs_SOLID
    from OCP.TopExp import TopExp_Explorer
    from OCP.TopoDS import TopoDS

    exp = TopExp_Explorer(shape, TopAbs_SOLID)
    solids = []
    while exp.More():
        solids.append(TopoDS.Solid(exp.Current()))
        exp.Next()
    if len(solids) != 1:
        raise ValueError(f"expected one solid, found {len(solids)}")
    return solids[0]


def is_valid(shape: Any) -> bool:
    """OCP's checker (BRepCheck_Analyzer) says the shape is valid."""
    from OCP.BRepCheck import BRepCheck_Analyzer

    return bool(BRepCheck_Analyzer(shape).IsValid())


def volume_mm3(shape: Any) -> float:
    from OCP.BRepGProp import BRepGProp
    from OCP.GProp import GProp_GProps

    props = GProp_GProps()
    BRepGProp.VolumeProperties_s(shape, props)
    return float(props.Mass())
