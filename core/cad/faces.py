"""Faces of a B-rep: ids, types, parameters and exact point-to-face distances.

Signs follow the solid: a distance is positive on the side the face's outward
normal points to (outside the material, where added material would be) and
negative inside the material (where material was removed).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

logger = logging.getLogger(__name__)

#: OCP surface types handled analytically, by name.
KINDS = {"GeomAbs_Plane": "plane", "GeomAbs_Cylinder": "cylinder", "GeomAbs_Cone": "cone",
         "GeomAbs_Sphere": "sphere", "GeomAbs_Torus": "torus", "GeomAbs_BSplineSurface": "bspline",
         "GeomAbs_BezierSurface": "bezier", "GeomAbs_SurfaceOfRevolution": "revolution",
         "GeomAbs_SurfaceOfExtrusion": "extrusion", "GeomAbs_OffsetSurface": "offset"}
ANALYTIC = ("plane", "cylinder", "cone", "sphere")
#: How far a B-spline face may stray from a plane, cylinder, cone or sphere
#: and still be taken for one (mm): far below any scanner's noise.
RECOGNITION_TOL_MM = 1e-4


@dataclass(frozen=True)
class FaceInfo:
    """One face's type and the parameters of its surface.

    Attributes
    ----------
    face_id : int
        Position in :func:`face_list`.
    kind : str
        ``plane``, ``cylinder``, ``cone``, ``sphere`` or another surface type.
    area_mm2 : float
    params : dict
        plane: ``point``, ``normal`` (outward), ``offset_mm`` (signed distance of
        the plane from the origin along ``normal``); cylinder: ``axis_point``,
        ``axis_direction``, ``radius_mm``, ``concave`` (a hole: material
        outside the radius); cone: also ``half_angle_deg``, ``ref_radius_mm``;
        sphere: ``center``, ``radius_mm``, ``concave``.
    sign : float
        +1 when the outward normal points away from the axis/centre (a boss),
        −1 when it points towards it (a hole); +1 for planes.
    """

    face_id: int
    kind: str
    area_mm2: float
    params: dict[str, Any] = field(default_factory=dict)
    sign: float = 1.0

    def as_dict(self) -> dict[str, Any]:
        return {"face_id": self.face_id, "type": self.kind, "area_mm2": self.area_mm2, **self.params}


def face_list(shape: Any) -> list[Any]:
    """The faces of ``shape`` in OCP's indexed-map order (face id = position)."""
    from OCP.collections import IndexedMap_TopoDS_Shape_TopTools_ShapeMapHasher as IndexedMap
    from OCP.TopAbs import TopAbs_FACE
    from OCP.TopExp import TopExp
    from OCP.TopoDS import TopoDS

    faces = IndexedMap()
    TopExp.MapShapes_s(shape, TopAbs_FACE, faces)
    return [TopoDS.Face(faces.FindKey(i)) for i in range(1, faces.Extent() + 1)]


def face_area_mm2(face: Any) -> float:
    from OCP.BRepGProp import BRepGProp
    from OCP.GProp import GProp_GProps

    props = GProp_GProps()
    BRepGProp.SurfaceProperties_s(face, props)
    return float(props.Mass())


def outward_normal(face: Any, u: float, v: float) -> np.ndarray:
    """(3,) unit normal of ``face`` at (u, v), pointing out of the material."""
    from OCP.BRepAdaptor import BRepAdaptor_Surface
    from OCP.gp import gp_Pnt, gp_Vec
    from OCP.TopAbs import TopAbs_REVERSED

    surf = BRepAdaptor_Surface(face)
    p, du, dv = gp_Pnt(), gp_Vec(), gp_Vec()
    surf.D1(u, v, p, du, dv)
    n = np.cross(_vec(du), _vec(dv))
    n /= max(float(np.linalg.norm(n)), 1e-300)
    return -n if face.Orientation() == TopAbs_REVERSED else n


def describe_face(face: Any, face_id: int) -> FaceInfo:
    """Type and parameters of one face (see :class:`FaceInfo`).

    CAD tools often export planes, cylinders, cones and spheres as B-spline
    surfaces; those are recognised as what they are (OCP's canonical
    recognition within :data:`RECOGNITION_TOL_MM`) and marked with
    ``params["stored_as"]``.
    """
    from OCP.BRepAdaptor import BRepAdaptor_Surface
    from OCP.BRepTools import BRepTools

    surf = BRepAdaptor_Surface(face)
    kind = KINDS.get(surf.GetType().name, "other")
    umin, umax, vmin, vmax = BRepTools.UVBounds_s(face)
    u_mid, v_mid = 0.5 * (umin + umax), 0.5 * (vmin + vmax)
    n_out = outward_normal(face, u_mid, v_mid)
    p_mid = _xyz(surf.Value(u_mid, v_mid))
    area = face_area_mm2(face)
    params: dict[str, Any] = {}
    native = {"plane": surf.Plane, "cylinder": surf.Cylinder, "cone": surf.Cone, "sphere": surf.Sphere}
    if kind in native:
        g = native[kind]()
    else:
        stored_as = kind
        kind, g = recognise_surface(face)
        if g is None:
            return FaceInfo(face_id=face_id, kind=stored_as, area_mm2=area, params={})
        params["stored_as"] = stored_as
    sign = 1.0
    if kind == "plane":
        origin = _xyz(g.Location())
        params.update({"point": origin.tolist(), "normal": n_out.tolist(), "offset_mm": float(origin @ n_out)})
    elif kind in ("cylinder", "cone"):
        axis_point, axis_dir = _xyz(g.Axis().Location()), _xyz(g.Axis().Direction())
        radial = _radial(p_mid[None], axis_point, axis_dir)[0]
        sign = 1.0 if float(n_out @ radial) >= 0 else -1.0
        params.update({"axis_point": axis_point.tolist(), "axis_direction": axis_dir.tolist(), "concave": sign < 0})
        if kind == "cylinder":
            params["radius_mm"] = float(g.Radius())
        else:
            params["ref_radius_mm"] = float(g.RefRadius())
            params["half_angle_deg"] = math.degrees(g.SemiAngle())
    elif kind == "sphere":
        center = _xyz(g.Location())
        sign = 1.0 if float(n_out @ (p_mid - center)) >= 0 else -1.0
        params.update({"center": center.tolist(), "radius_mm": float(g.Radius()), "concave": sign < 0})
    return FaceInfo(face_id=face_id, kind=kind, area_mm2=area, params=params, sign=sign)


def recognise_surface(face: Any) -> tuple[str, Any]:
    """The canonical surface a free-form face really is, or ``("other", None)``."""
    from OCP.gp import gp_Cone, gp_Cylinder, gp_Pln, gp_Sphere
    from OCP.ShapeAnalysis import ShapeAnalysis_CanonicalRecognition

    for kind, make, test in (("plane", gp_Pln, "IsPlane"), ("cylinder", gp_Cylinder, "IsCylinder"),
                             ("cone", gp_Cone, "IsCone"), ("sphere", gp_Sphere, "IsSphere")):
        surface = make()
        try:
            if getattr(ShapeAnalysis_CanonicalRecognition(face), test)(RECOGNITION_TOL_MM, surface):
                return kind, surface
        except RuntimeError:  # OCP raises on surfaces it cannot analyse
            continue
    return "other", None


def describe_faces(shape: Any) -> list[FaceInfo]:
    """:func:`describe_face` for every face of ``shape``, in face-id order."""
    return [describe_face(f, i) for i, f in enumerate(face_list(shape))]


def signed_surface_distance(info: FaceInfo, points: np.ndarray) -> np.ndarray | None:
    """Signed distance from points to the face's (untrimmed) analytic surface.

    Parameters
    ----------
    points : (n, 3) float64, mm

    Returns
    -------
    (n,) float64 or None
        Positive outside the material; None for non-analytic surfaces (use
        :func:`signed_face_distance_generic`).
    """
    p = info.params
    points = np.asarray(points, dtype=np.float64)
    if info.kind == "plane":
        return points @ np.asarray(p["normal"]) - p["offset_mm"]
    if info.kind == "sphere":
        return info.sign * (np.linalg.norm(points - np.asarray(p["center"]), axis=1) - p["radius_mm"])
    if info.kind in ("cylinder", "cone"):
        origin, axis = np.asarray(p["axis_point"]), np.asarray(p["axis_direction"])
        rel = points - origin
        z = rel @ axis
        rho = np.linalg.norm(rel - z[:, None] * axis, axis=1)
        if info.kind == "cylinder":
            return info.sign * (rho - p["radius_mm"])
        alpha = math.radians(p["half_angle_deg"])
        # Distance to the generating line in the meridian half-plane.
        return info.sign * (rho - (p["ref_radius_mm"] + z * math.tan(alpha))) * math.cos(alpha)
    return None


def signed_face_distance_generic(face: Any, points: np.ndarray) -> np.ndarray:
    """Signed distance to any face's surface by OCP's point projection (slow: per point).

    Returns
    -------
    (n,) float64
        NaN where the projection failed.
    """
    from OCP.BRep import BRep_Tool
    from OCP.GeomAPI import GeomAPI_ProjectPointOnSurf
    from OCP.gp import gp_Pnt

    surface = BRep_Tool.Surface_s(face)
    out = np.full(len(points), np.nan)
    for i, xyz in enumerate(np.asarray(points, dtype=np.float64)):
        proj = GeomAPI_ProjectPointOnSurf(gp_Pnt(*xyz), surface)
        if proj.NbPoints() == 0:
            continue
        u, v = proj.LowerDistanceParameters()
        foot = _xyz(proj.NearestPoint())
        out[i] = math.copysign(proj.LowerDistance(), float((xyz - foot) @ outward_normal(face, u, v)))
    return out


def exact_face_distance(face: Any, points: np.ndarray) -> np.ndarray:
    """Unsigned distance from each point to the trimmed face (BRepExtrema), mm.

    Exact (trim boundaries included) but slow: use it for checks, not bulk work.
    """
    from OCP.BRepBuilderAPI import BRepBuilderAPI_MakeVertex
    from OCP.BRepExtrema import BRepExtrema_DistShapeShape
    from OCP.gp import gp_Pnt

    out = np.empty(len(points))
    for i, xyz in enumerate(np.asarray(points, dtype=np.float64)):
        vertex = BRepBuilderAPI_MakeVertex(gp_Pnt(*xyz)).Vertex()
        dist = BRepExtrema_DistShapeShape(vertex, face)
        out[i] = dist.Value() if dist.IsDone() else np.nan
    return out


def surface_deviation_mm(before: FaceInfo, after: FaceInfo, size_mm: float) -> float:
    """How far ``after``'s surface lies from ``before``'s, in mm, over a part of size ``size_mm``.

    Angles count as the displacement they cause at ``size_mm``; different
    types or orientations are infinitely far.
    """
    if before.kind != after.kind or before.sign != after.sign:
        return math.inf
    a, b = before.params, after.params
    if before.kind == "plane":
        cos = float(np.clip(np.dot(a["normal"], b["normal"]), -1.0, 1.0))
        if cos < 0:
            return math.inf
        return abs(a["offset_mm"] - b["offset_mm"]) + math.acos(cos) * size_mm
    if before.kind in ("cylinder", "cone"):
        da, db = np.asarray(a["axis_direction"]), np.asarray(b["axis_direction"])
        angle = math.acos(min(1.0, abs(float(da @ db))))
        # Distance between the axes: offset of b's axis point from a's axis line.
        rel = np.asarray(b["axis_point"]) - np.asarray(a["axis_point"])
        axis_gap = float(np.linalg.norm(rel - (rel @ da) * da))
        if before.kind == "cylinder":
            return abs(a["radius_mm"] - b["radius_mm"]) + axis_gap + angle * size_mm
        # Cones: compare radii at b's reference plane, measured in a's frame.
        z = float(rel @ da) * (1.0 if float(da @ db) > 0 else -1.0)
        ra = a["ref_radius_mm"] + z * math.tan(math.radians(a["half_angle_deg"]))
        return (abs(ra - b["ref_radius_mm"]) + axis_gap + angle * size_mm
                + abs(math.radians(a["half_angle_deg"] - b["half_angle_deg"])) * size_mm)
    if before.kind == "sphere":
        return abs(a["radius_mm"] - b["radius_mm"]) + float(np.linalg.norm(np.subtract(a["center"], b["center"])))
    return math.inf


def _radial(points: np.ndarray, axis_point: np.ndarray, axis_dir: np.ndarray) -> np.ndarray:
    rel = points - axis_point
    radial = rel - (rel @ axis_dir)[:, None] * axis_dir
    return radial / np.maximum(np.linalg.norm(radial, axis=1, keepdims=True), 1e-300)


def _xyz(p: Any) -> np.ndarray:
    return np.array([p.X(), p.Y(), p.Z()], dtype=np.float64)


def _vec(v: Any) -> np.ndarray:
    return np.array([v.X(), v.Y(), v.Z()], dtype=np.float64)
