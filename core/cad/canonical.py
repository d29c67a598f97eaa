"""B-spline faces that are really planes, cylinders, cones or spheres, rebuilt as such.

Some CAD tools (and STEP translators) write every face as a B-spline.
OpenCascade's offset algorithm refuses such faces when they are only C0,
and an offset of a B-spline is an offset surface, not a bigger cylinder.
So before moving faces, each recognised face (see
:func:`core.cad.faces.describe_face`) is rebuilt on its canonical surface
from its own wires, the pcurves recomputed (ShapeFix), and the faces put
back in place (BRepTools_ReShape), which keeps the face order and so the
face ids.
"""

from __future__ import annotations

import logging
from typing import Any

from core.cad.faces import describe_faces, face_list, recognise_surface, surface_deviation_mm
from core.errors import ReflectionError

logger = logging.getLogger(__name__)

#: Precision given to ShapeFix when it rebuilds pcurves on the new surfaces (mm).
FIX_PRECISION_MM = 1e-6


def canonical_shape(shape: Any, *, size_mm: float) -> tuple[Any, int]:
    """``shape`` with its recognisably canonical B-spline faces made canonical.

    Returns
    -------
    shape : OCP TopoDS_Shape
        The same shape when no face needed rebuilding.
    replaced : int
        How many faces were rebuilt.

    Raises
    ------
    ReflectionError
        The rebuilt shape is invalid or its faces moved.
    """
    from OCP.BRepBuilderAPI import BRepBuilderAPI_MakeFace
    from OCP.BRepCheck import BRepCheck_Analyzer
    from OCP.BRepTools import BRepTools, BRepTools_ReShape
    from OCP.Geom import (
        Geom_ConicalSurface,
        Geom_CylindricalSurface,
        Geom_Plane,
        Geom_SphericalSurface,
    )
    from OCP.ShapeFix import ShapeFix_Face, ShapeFix_Shape
    from OCP.TopAbs import TopAbs_WIRE
    from OCP.TopExp import TopExp_Explorer
    from OCP.TopoDS import TopoDS

    makers = {"plane": Geom_Plane, "cylinder": Geom_CylindricalSurface, "cone": Geom_ConicalSurface,
              "sphere": Geom_SphericalSurface}
    before = describe_faces(shape)
    reshape = BRepTools_ReShape()
    replaced = 0
    for info, face in zip(before, face_list(shape), strict=True):
        if "stored_as" not in info.params:
            continue
        kind, surface = recognise_surface(face)
        if surface is None:
            continue
        outer = BRepTools.OuterWire_s(face)
        maker = BRepBuilderAPI_MakeFace(makers[kind](surface), outer, True)
        exp = TopExp_Explorer(face, TopAbs_WIRE)
        while exp.More():
            wire = TopoDS.Wire(exp.Current())
            if not wire.IsSame(outer):
                maker.Add(wire)
            exp.Next()
        if not maker.IsDone():
            raise ReflectionError(f"could not rebuild face {info.face_id} as a {kind}")
        fix = ShapeFix_Face(maker.Face())
        fix.SetPrecision(FIX_PRECISION_MM)
        fix.Perform()
        new_face = fix.Face()
        if new_face.Orientation() != face.Orientation():
            new_face.Reverse()
        reshape.Replace(face, new_face)
        replaced += 1
    if replaced == 0:
        return shape, 0
    fixer = ShapeFix_Shape(reshape.Apply(shape))
    fixer.Perform()
    result = fixer.Shape()
    if not BRepCheck_Analyzer(result).IsValid():
        raise ReflectionError(f"rebuilding {replaced} B-spline faces as canonical surfaces gave an invalid solid")
    after = describe_faces(result)
    if len(after) != len(before) or any(
            surface_deviation_mm(a, b, size_mm) > FIX_PRECISION_MM * 100 for a, b in zip(before, after, strict=True)
            if a.kind in makers):
        raise ReflectionError("rebuilding B-spline faces as canonical surfaces changed the faces")
    logger.info("rebuilt %d B-spline faces as planes, cylinders, cones or spheres", replaced)
    return result, replaced
