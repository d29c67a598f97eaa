"""STEP in and out, and the triangulation of a B-rep.

OpenCascade's STEP translator converts every length to millimetres when it
reads (its default ``xstep.cascade.unit``) and writes millimetres, so B-reps in
the station are always in mm; the file's own length unit is reported in
``meta["file_units"]``. The product name, unit, colour and layers the file
gives its part are read into ``meta["step_attributes"]``
(:mod:`core.cad.step_attributes`) and written again with an updated shape.
"""

from __future__ import annotations

import contextlib
import logging
import math
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import trimesh

from core.cad.faces import face_list
from core.cad.step_attributes import (
    StepAttributes,
    caf_reader,
    caf_writer,
    document_for,
    document_shape,
    new_document,
    read_attributes,
)
from core.errors import CoreError, InputError
from core.io.atomic import atomic_path
from core.types import Geometry

logger = logging.getLogger(__name__)

#: Triangulation chord tolerance as a share of the bounding diagonal, and the
#: angular deflection (rad): fine enough that mesh distances are far below scan noise.
LINEAR_DEFLECTION_REL = 2e-4
ANGULAR_DEFLECTION_RAD = 0.1


def read_step_geometry(path: str | Path) -> Geometry:
    """Read a STEP file as a B-rep plus its triangulation.

    Assemblies and compounds are reduced to their solids; several solids are
    fused into one shape. Closed shells without a solid are made solids.

    Returns
    -------
    Geometry
        ``brep`` the OCP shape (mm), ``mesh`` its triangulation, ``meta`` with
        ``units`` ("mm"), ``file_units``, ``solids``, ``faces``,
        ``triangle_face`` ((m,) int64, the face id of each triangle) and
        ``step_attributes`` (:class:`~core.cad.step_attributes.StepAttributes`).

    Raises
    ------
    InputError
        Unreadable, truncated, empty or holding no solid.
    """
    from OCP.IFSelect import IFSelect_RetDone

    path = Path(path)
    caf, doc = caf_reader(), new_document()
    with quiet_occt():
        status = caf.ReadFile(str(path))
        if status != IFSelect_RetDone:
            raise InputError(f"unreadable STEP file (OpenCascade read status {status.name})", path)
        file_units = _file_length_units(caf.Reader())
        if not caf.Transfer(doc):
            raise InputError("STEP file holds no shape (nothing transferred)", path)
        shape = document_shape(doc)
        attributes = read_attributes(doc, file_units)
    if shape is None or shape.IsNull():
        raise InputError("STEP file holds no shape", path)
    solid, n_solids = _as_solid(shape, path)
    geometry = brep_geometry(solid, path=path, file_units=file_units, solids=n_solids,
                             step_attributes=attributes)
    mesh = geometry.mesh
    assert mesh is not None  # brep_geometry always triangulates
    if len(mesh.faces) == 0:
        raise InputError("STEP solid has no surface that can be triangulated", path)
    logger.debug("read %s: %d solids, %d faces, %d triangles", path, n_solids, geometry.meta["faces"],
                 len(mesh.faces))
    return geometry


def brep_geometry(shape: Any, *, path: Path | None = None, **meta: Any) -> Geometry:
    """A :class:`Geometry` for a B-rep in memory: the shape, its triangulation, face ids.

    ``meta`` gets ``units`` ("mm"), ``faces`` and ``triangle_face`` ((m,) int64)
    plus whatever is passed in.
    """
    mesh, triangle_face = triangulate(shape)
    meta = {"units": "mm", "file_units": "mm", "solids": 1, **meta,
            "faces": len(face_list(shape)), "triangle_face": triangle_face}
    return Geometry(path=path, mesh=mesh, brep=shape, meta=meta)


def write_step(path: str | Path, shape: Any, attributes: StepAttributes | None = None) -> Path:
    """Write ``shape`` as an AP214 STEP file, atomically.

    Parameters
    ----------
    path : Path
    shape : OCP TopoDS_Shape
        In mm.
    attributes : StepAttributes, optional
        Product name, length unit, colour and layers to write (those of the
        model the shape was updated from); default: no name, mm.

    Raises
    ------
    CoreError
        The translator refused the shape.
    """
    from OCP.IFSelect import IFSelect_RetDone
    from OCP.Interface import Interface_Static
    from OCP.STEPControl import STEPControl_AsIs

    path = Path(path)
    attributes = attributes or StepAttributes()
    writer = caf_writer()
    Interface_Static.SetCVal_s("write.step.schema", "AP214IS")
    Interface_Static.SetCVal_s("write.step.unit", attributes.length_unit)
    with quiet_occt():
        if not writer.Transfer(document_for(shape, attributes), STEPControl_AsIs):
            raise CoreError(f"{path}: OpenCascade could not translate the shape to STEP")
        with atomic_path(path) as tmp:
            if writer.Write(str(tmp)) != IFSelect_RetDone:
                raise CoreError(f"{path}: OpenCascade could not write the STEP file")
    return path


@contextlib.contextmanager
def quiet_occt() -> Iterator[None]:
    """Keep OpenCascade's translators from printing on stdout (statistics, parse errors).

    Its printers are detached while the block runs; problems surface as
    exceptions instead, and stdout stays clean for ``--json`` output.
    """
    from OCP.Message import Message

    messenger = Message.DefaultMessenger_s()
    printers = messenger.Printers()
    saved = [printers.Value(i) for i in range(1, printers.Length() + 1)]
    for printer in saved:
        messenger.RemovePrinter(printer)
    try:
        yield
    finally:
        for printer in saved:
            messenger.AddPrinter(printer)


def bounding_diagonal_mm(shape: Any) -> float:
    """Length of the diagonal of the shape's axis-aligned bounding box."""
    from OCP.Bnd import Bnd_Box
    from OCP.BRepBndLib import BRepBndLib

    box = Bnd_Box()
    BRepBndLib.Add_s(shape, box)
    if box.IsVoid():
        return 0.0
    lo, hi = box.CornerMin(), box.CornerMax()
    return math.dist((lo.X(), lo.Y(), lo.Z()), (hi.X(), hi.Y(), hi.Z()))


def triangulate(shape: Any, *, linear_deflection: float | None = None,
                angular_deflection_rad: float = ANGULAR_DEFLECTION_RAD) -> tuple[trimesh.Trimesh, np.ndarray]:
    """Triangulate a B-rep; triangles are wound so normals point out of the material.

    Parameters
    ----------
    linear_deflection : float, optional
        Chord tolerance in mm; by default ``LINEAR_DEFLECTION_REL`` of the
        bounding diagonal, so it scales with the part.

    Returns
    -------
    mesh : trimesh.Trimesh
        Vertices shared along edges are merged (watertight for a closed solid).
    triangle_face : (m,) int64
        Face id (see :func:`core.cad.faces.face_list`) of each triangle.
    """
    from OCP.BRep import BRep_Tool
    from OCP.BRepMesh import BRepMesh_IncrementalMesh
    from OCP.TopAbs import TopAbs_REVERSED
    from OCP.TopLoc import TopLoc_Location

    if linear_deflection is None:
        linear_deflection = max(bounding_diagonal_mm(shape) * LINEAR_DEFLECTION_REL, 1e-6)
    BRepMesh_IncrementalMesh(shape, linear_deflection, False, angular_deflection_rad, True)
    vertices: list[np.ndarray] = []
    triangles: list[np.ndarray] = []
    owners: list[np.ndarray] = []
    offset = 0
    for face_id, face in enumerate(face_list(shape)):
        loc = TopLoc_Location()
        tri = BRep_Tool.Triangulation_s(face, loc)
        if tri is None:
            logger.warning("face %d has no triangulation; left out of the mesh", face_id)
            continue
        trsf = loc.Transformation()
        nodes = np.array([_xyz(tri.Node(i).Transformed(trsf)) for i in range(1, tri.NbNodes() + 1)])
        tris = np.array([tri.Triangle(i).Get() for i in range(1, tri.NbTriangles() + 1)], dtype=np.int64) - 1
        if face.Orientation() == TopAbs_REVERSED:
            tris = tris[:, ::-1]  # the face's material side is opposite its surface normal
        vertices.append(nodes)
        triangles.append(tris + offset)
        owners.append(np.full(len(tris), face_id, dtype=np.int64))
        offset += len(nodes)
    if not triangles:
        return trimesh.Trimesh(np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64), process=False), np.zeros(0, np.int64)
    mesh = trimesh.Trimesh(np.vstack(vertices), np.vstack(triangles), process=False)
    mesh.merge_vertices()  # keeps the face order, so triangle_face stays aligned
    return mesh, np.concatenate(owners)


def _xyz(p: Any) -> tuple[float, float, float]:
    return (p.X(), p.Y(), p.Z())


def _file_length_units(reader: Any) -> str:
    from OCP.collections import Sequence_TCollection_AsciiString

    try:
        lengths, angles, solid_angles = (Sequence_TCollection_AsciiString() for _ in range(3))
        reader.FileUnits(lengths, angles, solid_angles)
        names = sorted({lengths.Value(i).ToCString().lower() for i in range(1, lengths.Length() + 1)})
    except (AttributeError, TypeError, RuntimeError):  # older translators lack FileUnits
        return "unknown"
    return ",".join(names) if names else "unknown"


def _as_solid(shape: Any, path: Path) -> tuple[Any, int]:
    """One solid (or a fused shape) from whatever the file held."""
    from OCP.BRepAlgoAPI import BRepAlgoAPI_Fuse
    from OCP.BRepBuilderAPI import BRepBuilderAPI_MakeSolid
    from OCP.BRepCheck import BRepCheck_Analyzer
    from OCP.collections import List_TopoDS_Shape
    from OCP.ShapeFix import ShapeFix_Solid
    from OCP.TopAbs import TopAbs_SHELL, TopAbs_SOLID
    from OCP.TopExp import TopExp_Explorer
    from OCP.TopoDS import TopoDS

    solids = _explore(shape, TopAbs_SOLID, TopExp_Explorer)
    if not solids:
        shells = [TopoDS.Shell(s) for s in _explore(shape, TopAbs_SHELL, TopExp_Explorer)]
        closed = [s for s in shells if s.Closed()]
        if not closed:
            raise InputError("STEP file holds no solid (only open surfaces, curves or points)", path)
        solids = []
        for shell in closed:
            # ShapeFix orients the shell outwards (a surface model may face in).
            fix = ShapeFix_Solid(BRepBuilderAPI_MakeSolid(shell).Solid())
            fix.Perform()
            solids.append(fix.Solid())
    if len(solids) == 1:
        result = solids[0]
    else:
        # An assembly of parts: fuse them, so faces touching between parts vanish.
        fuse = BRepAlgoAPI_Fuse()
        args, tools = List_TopoDS_Shape(), List_TopoDS_Shape()
        args.Append(solids[0])
        for s in solids[1:]:
            tools.Append(s)
        fuse.SetArguments(args)
        fuse.SetTools(tools)
        fuse.Build()
        if not fuse.IsDone():
            raise InputError(f"STEP assembly of {len(solids)} solids could not be fused", path)
        result = fuse.Shape()
    if not BRepCheck_Analyzer(result).IsValid():
        logger.warning("%s: the solid fails OpenCascade's validity check; results may be off", path)
    return result, len(solids)


def _explore(shape: Any, kind: Any, explorer_cls: Any) -> list[Any]:
    found = []
    exp = explorer_cls(shape, kind)
    while exp.More():
        found.append(exp.Current())
        exp.Next()
    return found
