"""Small solids built in OCP, for tests, benchmarks and the simulated bench.

The paper's part is a holder with a through-hole; here a plate with a round
hole through it, all dimensions in mm.
"""

from __future__ import annotations

from typing import Any


def box(length_mm: float, width_mm: float, height_mm: float) -> Any:
    """A box with one corner at the origin."""
    from OCP.BRepPrimAPI import BRepPrimAPI_MakeBox

    return BRepPrimAPI_MakeBox(length_mm, width_mm, height_mm).Shape()


def holder(*, length_mm: float = 40.0, width_mm: float = 30.0, thickness_mm: float = 10.0,
           hole_radius_mm: float = 5.0, hole_xy_mm: tuple[float, float] | None = None) -> Any:
    """A plate ``length × width × thickness`` with a vertical through-hole.

    The hole's centre defaults to a point off the plate's centre, so the part
    has no rotational symmetry that could fool registration.
    """
    from OCP.BRepAlgoAPI import BRepAlgoAPI_Cut
    from OCP.BRepPrimAPI import BRepPrimAPI_MakeCylinder
    from OCP.gp import gp_Ax2, gp_Dir, gp_Pnt

    if hole_xy_mm is None:
        hole_xy_mm = (0.4 * length_mm, 0.55 * width_mm)
    plate = box(length_mm, width_mm, thickness_mm)
    axis = gp_Ax2(gp_Pnt(hole_xy_mm[0], hole_xy_mm[1], 0.0), gp_Dir(0.0, 0.0, 1.0))
    drill = BRepPrimAPI_MakeCylinder(axis, hole_radius_mm, thickness_mm).Shape()
    return BRepAlgoAPI_Cut(plate, drill).Shape()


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
