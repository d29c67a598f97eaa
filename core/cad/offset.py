"""Moving faces of a solid: planes along their normal, cylinders, cones and
spheres by changing their radius, the rest of the part left where it was.

An offset is signed along the face's outward normal: positive adds material
(a face built up), negative removes it (a face sanded down, a hole filed
wider). OpenCascade's offset algorithm takes one value per face
(``BRepOffset_MakeOffset`` with ``SetOffsetOnFace``, every other face at
zero), rebuilds the neighbouring faces' trims by intersection, and we close
the resulting shell into a solid and check it.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from core.cad.canonical import canonical_shape
from core.cad.faces import FaceInfo, describe_faces, face_list, surface_deviation_mm
from core.cad.step import bounding_diagonal_mm
from core.errors import ReflectionError

logger = logging.getLogger(__name__)

#: Tolerance handed to OpenCascade's offset algorithm (mm).
OFFSET_TOLERANCE_MM = 1e-6


@dataclass(frozen=True)
class OffsetResult:
    """A solid after per-face offsets.

    Attributes
    ----------
    shape : OCP TopoDS_Solid
    matches : dict of int to int
        Old face id → face id in ``shape`` carrying the same (moved or
        unmoved) surface; faces with no counterpart are absent.
    deviation_mm : dict of int to float
        Old face id → how far its counterpart lies from where it should be
        (moved faces: from the requested offset; others: from where it was).
    """

    shape: Any
    matches: dict[int, int]
    deviation_mm: dict[int, float]


def offset_faces(shape: Any, offsets_mm: Mapping[int, float]) -> OffsetResult:
    """Move the faces ``offsets_mm`` names (face id → signed offset, mm).

    Raises
    ------
    ReflectionError
        OpenCascade could not offset, or the result is not a valid solid.
    """
    from OCP.BRepCheck import BRepCheck_Analyzer
    from OCP.BRepOffset import BRepOffset_MakeOffset, BRepOffset_Skin
    from OCP.GeomAbs import GeomAbs_Intersection

    faces = face_list(shape)
    for face_id in offsets_mm:
        if not 0 <= face_id < len(faces):
            raise ValueError(f"no face {face_id} (the shape has {len(faces)})")
    moves = {fid: float(d) for fid, d in offsets_mm.items() if d != 0.0}
    before = describe_faces(shape)
    if not moves:
        return OffsetResult(shape=shape, matches={i: i for i in range(len(faces))},
                            deviation_mm=dict.fromkeys(range(len(faces)), 0.0))
    if any("stored_as" in info.params for info in before):
        shape, _ = canonical_shape(shape, size_mm=_size_mm(shape))
        faces = face_list(shape)
    maker = BRepOffset_MakeOffset()
    # Skin mode, no self-intersection handling, intersection joins: faces
    # keep their surfaces and neighbours are re-trimmed where they now meet.
    maker.Initialize(shape, 0.0, OFFSET_TOLERANCE_MM, BRepOffset_Skin, True, False,
                     GeomAbs_Intersection, False, False)
    for face_id, distance in moves.items():
        maker.SetOffsetOnFace(faces[face_id], distance)
    maker.MakeOffsetShape()
    if not maker.IsDone():
        raise ReflectionError(f"OpenCascade could not offset faces {sorted(moves)} ({maker.Error().name})")
    result = _as_solid(maker.Shape())
    if not BRepCheck_Analyzer(result).IsValid():
        raise ReflectionError(f"offsetting faces {sorted(moves)} gave an invalid solid")
    expected = [moved_info(info, moves.get(info.face_id, 0.0)) for info in before]
    matches, deviation = match_faces(expected, describe_faces(result), size_mm=_size_mm(shape))
    logger.debug("offset faces %s: matches %s deviations %s", moves, matches, deviation)
    return OffsetResult(shape=result, matches=matches, deviation_mm=deviation)


def moved_info(info: FaceInfo, offset_mm: float) -> FaceInfo:
    """The parameters ``info``'s surface has after moving ``offset_mm`` outwards.

    A cylinder's radius changes by ``sign * offset`` (a hole, sign −1, grows
    when material is removed); a cone keeps its axis and angle and its
    reference radius changes by ``sign * offset / cos(half angle)``.
    """
    if offset_mm == 0.0:
        return info
    params = dict(info.params)
    if info.kind == "plane":
        params["offset_mm"] = info.params["offset_mm"] + offset_mm
        params["point"] = [c + offset_mm * n for c, n in zip(info.params["point"], info.params["normal"], strict=True)]
    elif info.kind in ("cylinder", "sphere"):
        params["radius_mm"] = info.params["radius_mm"] + info.sign * offset_mm
    elif info.kind == "cone":
        half_angle = math.radians(info.params["half_angle_deg"])
        params["ref_radius_mm"] = info.params["ref_radius_mm"] + info.sign * offset_mm / math.cos(half_angle)
    else:
        raise ValueError(f"cannot predict a moved {info.kind} face")
    return FaceInfo(face_id=info.face_id, kind=info.kind, area_mm2=info.area_mm2, params=params, sign=info.sign)


def match_faces(expected: list[FaceInfo], after: list[FaceInfo], *,
                size_mm: float) -> tuple[dict[int, int], dict[int, float]]:
    """Pair each expected face with the closest face of the same type in ``after``.

    Returns
    -------
    matches : dict of int to int
        Expected face id → face id in ``after``.
    deviation_mm : dict of int to float
        Surface deviation of each pair (:func:`core.cad.faces.surface_deviation_mm`).
    """
    matches: dict[int, int] = {}
    deviation: dict[int, float] = {}
    for info in expected:
        best, best_dev = -1, math.inf
        for other in after:
            dev = surface_deviation_mm(info, other, size_mm)
            if dev < best_dev:
                best, best_dev = other.face_id, dev
        if best >= 0:
            matches[info.face_id] = best
            deviation[info.face_id] = best_dev
    return matches, deviation


def _as_solid(shape: Any) -> Any:
    """The offset algorithm returns a closed shell; make it (back) a solid."""
    from OCP.BRepBuilderAPI import BRepBuilderAPI_MakeSolid
    from OCP.ShapeFix import ShapeFix_Solid
    from OCP.TopAbs import TopAbs_SHELL, TopAbs_SOLID
    from OCP.TopExp import TopExp_Explorer
    from OCP.TopoDS import TopoDS

    if shape.ShapeType() == TopAbs_SOLID:
        return shape
    exp = TopExp_Explorer(shape, TopAbs_SOLID)
    if exp.More():
        return TopoDS.Solid(exp.Current())
    exp = TopExp_Explorer(shape, TopAbs_SHELL)
    if not exp.More():
        raise ReflectionError("the offset produced no shell")
    shell = TopoDS.Shell(exp.Current())
    solid = BRepBuilderAPI_MakeSolid(shell).Solid()
    # Orient the shell so the solid's volume is positive (outward normals).
    fix = ShapeFix_Solid(solid)
    fix.Perform()
    return fix.Solid()


def _size_mm(shape: Any) -> float:
    return bounding_diagonal_mm(shape)
