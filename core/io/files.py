"""Reading scans and models, writing point clouds with extra properties.

Readers are looked up by suffix in :data:`READERS`, so new formats (STEP
lands in :mod:`core.cad`) slot in with :func:`register_reader`. Every
problem with a file is raised as :class:`core.errors.InputError` whose
message names the file.
"""

from __future__ import annotations

import contextlib
import io
import logging
import struct
import zipfile
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from core.errors import InputError, UnsupportedFormatError
from core.io.atomic import atomic_path, atomic_write_bytes
from core.io.checks import check_binary_stl, check_geometry, check_pcd_header, check_readable
from core.io.ply_ascii import check_binary_ply_header, is_ascii_ply, read_ascii_ply
from core.types import Geometry, PointCloud

if TYPE_CHECKING:
    import trimesh  # imported where used: it costs 0.4 s to import

logger = logging.getLogger(__name__)

Reader = Callable[[Path], Geometry]
READERS: dict[str, Reader] = {}

#: Suffixes read as triangle meshes by trimesh.
MESH_SUFFIXES = (".stl", ".obj", ".off", ".3mf")
#: Errors the readers' libraries raise on malformed bytes (trimesh's 3MF
#: reader a BadZipFile, plyfile a struct.error, Open3D a RuntimeError).
_LIBRARY_ERRORS = (OSError, ValueError, KeyError, IndexError, TypeError, AttributeError,
                   RuntimeError, EOFError, struct.error, zipfile.BadZipFile, UnicodeError)
#: Packages whose own exception types (OpenCascade's ``Standard_Failure``,
#: say, a plain ``Exception``) are also a malformed file when a reader raises them.
_LIBRARY_PACKAGES = ("OCP", "open3d", "trimesh", "plyfile", "manifold3d", "numpy", "lxml")


def register_reader(suffixes: tuple[str, ...], reader: Reader) -> None:
    """Make ``reader`` handle files ending in any of ``suffixes``."""
    for suffix in suffixes:
        READERS[suffix.lower()] = reader


def read_geometry(path: str | Path) -> Geometry:
    """Read a scan or a model, whichever the file holds.

    A PLY with faces is a mesh unless it says it is a range image
    (``obj_info is_mesh 0`` or a ``range_grid`` element, as the Stanford
    scans do); then its vertices are a point cloud.

    Raises
    ------
    InputError
        Missing, unreadable, unknown format, empty or non-finite.
    """
    path = Path(path)
    check_readable(path)
    reader = READERS.get(path.suffix.lower())
    if reader is None:
        known = ", ".join(sorted(READERS))
        raise UnsupportedFormatError(f"unknown format {path.suffix or '(no suffix)'!r} (known: {known})", path)
    try:
        geometry = reader(path)
    except InputError:
        raise
    except MemoryError:
        raise InputError(f"{path.suffix[1:].upper()} file declares more data than memory holds",
                         path) from None
    except Exception as exc:
        if not isinstance(exc, _LIBRARY_ERRORS) and not type(exc).__module__.startswith(_LIBRARY_PACKAGES):
            raise
        raise InputError(f"unreadable {path.suffix[1:].upper()} file ({_short(exc)})", path) from exc
    check_geometry(geometry, path)
    return geometry


def read_cloud(path: str | Path) -> PointCloud:
    """Read any file as a point cloud: a scan as it is, a mesh as its vertices."""
    geometry = read_geometry(path)
    if geometry.cloud is not None:
        return geometry.cloud
    assert geometry.mesh is not None
    mesh = geometry.mesh
    return PointCloud(points=np.asarray(mesh.vertices, dtype=np.float64),
                      normals=np.asarray(mesh.vertex_normals, dtype=np.float64), source=Path(path))


def read_mesh(path: str | Path) -> trimesh.Trimesh:
    """Read a file that must hold a triangle mesh (a PLY range image counts)."""
    path = Path(path)
    geometry = read_geometry(path)
    if geometry.mesh is not None:
        return geometry.mesh
    raw = geometry.meta.get("faces")
    if raw is not None and len(raw):
        import trimesh

        assert geometry.cloud is not None
        return trimesh.Trimesh(geometry.cloud.points, raw, process=False)
    raise InputError("holds a point cloud, not a mesh", path)


def require_points(cloud: PointCloud, minimum: int, what: str = "registration") -> None:
    """Raise :class:`InputError` when ``cloud`` has fewer than ``minimum`` points."""
    if len(cloud) < minimum:
        raise InputError(f"only {len(cloud)} points, {what} needs at least {minimum}", cloud.source)


# -- readers -----------------------------------------------------------------

def _read_ply(path: Path) -> Geometry:
    with open(path, "rb") as fh:
        magic = fh.read(4)
    if magic.rstrip(b"\r\n") != b"ply":
        raise InputError("unreadable PLY file (it does not start with 'ply')", path)
    if is_ascii_ply(path):
        ascii_ply = read_ascii_ply(path)
        names, obj_info = list(ascii_ply.elements), list(ascii_ply.obj_info)
        vertex, polygons = ascii_ply.vertex, ascii_ply.faces
        if "vertex" not in names:
            raise InputError("PLY file has no vertex element", path)
    else:
        check_binary_ply_header(path)
        names, obj_info, vertex, polygons = _read_binary_ply(path)
    props = tuple(vertex)
    if not {"x", "y", "z"} <= set(props):
        raise InputError("PLY vertex element lacks x, y or z", path)
    points = np.column_stack([vertex["x"], vertex["y"], vertex["z"]]).astype(np.float64)
    normals = None
    if {"nx", "ny", "nz"} <= set(props):
        normals = np.column_stack([vertex["nx"], vertex["ny"], vertex["nz"]]).astype(np.float64)
    extra = {p: np.asarray(vertex[p]) for p in props if p not in ("x", "y", "z", "nx", "ny", "nz")}
    faces = _triangulate(polygons) if polygons else None
    range_image = "range_grid" in names or any(" ".join(str(c).split()) == "is_mesh 0" for c in obj_info)
    if faces is not None and len(faces):
        if faces.max(initial=-1) >= len(points) or faces.min(initial=0) < 0:
            raise InputError("PLY face refers to a vertex that does not exist", path)
        if not range_image:
            import trimesh

            return Geometry(path=path, mesh=trimesh.Trimesh(points, faces, process=False))
    cloud = PointCloud(points=points, normals=normals, fields=extra, source=path)
    return Geometry(path=path, cloud=cloud, meta={"faces": faces} if faces is not None else {})


def _read_binary_ply(path: Path) -> tuple[list[str], list[str], dict[str, np.ndarray],
                                          list[np.ndarray] | None]:
    from plyfile import PlyData, PlyParseError

    try:
        ply = PlyData.read(str(path))
    except PlyParseError as exc:
        raise InputError(f"unreadable PLY file ({_short(exc)})", path) from exc
    names = [el.name for el in ply.elements]
    if "vertex" not in names:
        raise InputError("PLY file has no vertex element", path)
    data = ply["vertex"].data
    vertex = {p: np.asarray(data[p]) for p in data.dtype.names or ()
              if np.asarray(data[p]).dtype != object}
    polygons = None
    if "face" in names and ply["face"].count > 0:
        face_el = ply["face"].data
        key = "vertex_indices" if "vertex_indices" in face_el.dtype.names else face_el.dtype.names[0]
        column = face_el[key]
        if column.dtype != object:  # plyfile may hand back a fixed-size (n, k) table
            polygons = list(np.asarray(column).reshape(len(column), -1))
        else:
            polygons = [np.asarray(f) for f in column]
    return names, [str(c) for c in ply.obj_info], vertex, polygons


def _triangulate(polygons: list[np.ndarray]) -> np.ndarray:
    sizes = {len(p) for p in polygons}
    if sizes == {3}:
        return np.asarray(polygons, dtype=np.int64).reshape(-1, 3)
    tris: list[list[int]] = []
    for poly in polygons:
        for i in range(1, len(poly) - 1):
            tris.append([int(poly[0]), int(poly[i]), int(poly[i + 1])])
    return np.asarray(tris, dtype=np.int64).reshape(-1, 3)


def _read_pcd(path: Path) -> Geometry:
    import open3d as o3d

    check_pcd_header(path)
    with quiet_open3d():
        pcd = o3d.io.read_point_cloud(path, format="pcd")
    points = np.asarray(pcd.points, dtype=np.float64)
    if len(points) == 0:
        head = path.read_bytes()[:64]
        if not head.lstrip().startswith((b"#", b"VERSION", b"FIELDS")):
            raise InputError("unreadable PCD file (no PCD header)", path)
    normals = np.asarray(pcd.normals, dtype=np.float64) if pcd.has_normals() else None
    return Geometry(path=path, cloud=PointCloud(points=points, normals=normals, source=path))


def _read_text_points(path: Path) -> Geometry:
    text = path.read_text(errors="replace")
    rows: list[list[float]] = []
    for lineno, line in enumerate(text.splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith(("#", "//")):
            continue
        parts = line.replace(",", " ").replace(";", " ").split()
        try:
            values = [float(p) for p in parts]
        except ValueError:
            if not rows:  # a header line such as "x,y,z"
                continue
            raise InputError(f"line {lineno} is not numbers: {line[:40]!r}", path) from None
        if len(values) < 3:
            raise InputError(f"line {lineno} has {len(values)} values, need x y z", path)
        rows.append(values)
    if not rows:
        return Geometry(path=path, cloud=PointCloud(points=np.zeros((0, 3)), source=path))
    width = min(len(r) for r in rows)
    data = np.array([r[:width] for r in rows], dtype=np.float64)
    normals = data[:, 3:6] if width >= 6 else None
    return Geometry(path=path, cloud=PointCloud(points=data[:, :3], normals=normals, source=path))


def _read_trimesh(path: Path) -> Geometry:
    import trimesh

    if path.suffix.lower() == ".stl":
        check_binary_stl(path)
    with contextlib.redirect_stdout(io.StringIO()):
        loaded = trimesh.load(str(path), force="mesh", process=False)
    if not isinstance(loaded, trimesh.Trimesh):
        raise InputError("holds no triangle mesh", path)
    if path.suffix.lower() == ".stl":
        # STL stores every triangle's corners again: joined, the triangles
        # share edges and the mesh is closed (unjoined, a watertight model
        # read as open, and distances to it lost their inside and outside:
        # 722 of a glued handle's 996 points came out as no data). Faces keep
        # their order and number, so per-face provenance still lines up.
        # (A file of absurd coordinates is refused by the checks after this.)
        with np.errstate(invalid="ignore", over="ignore"):
            loaded.merge_vertices()
    return Geometry(path=path, mesh=loaded)


def _read_step(path: Path) -> Geometry:
    # OCP is heavy and optional: import it only when a STEP file is read.
    from core.cad.step import read_step_geometry

    return read_step_geometry(path)


register_reader((".ply",), _read_ply)
register_reader((".step", ".stp"), _read_step)
register_reader((".pcd",), _read_pcd)
register_reader((".xyz", ".csv", ".txt", ".pts"), _read_text_points)
register_reader(MESH_SUFFIXES, _read_trimesh)


def _short(exc: BaseException) -> str:
    text = " ".join(str(exc).split()) or type(exc).__name__
    return text[:120]


@contextlib.contextmanager
def quiet_open3d() -> Iterator[None]:
    """Keep Open3D (which prints warnings on stdout) and friends quiet."""
    import open3d as o3d

    previous = o3d.utility.get_verbosity_level()
    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    try:
        with contextlib.redirect_stdout(io.StringIO()):
            yield
    finally:
        o3d.utility.set_verbosity_level(previous)


# -- writers ------------------------------------------------------------------

def write_ply(path: str | Path, points: np.ndarray, normals: np.ndarray | None = None,
              properties: Mapping[str, np.ndarray] | None = None, *, binary: bool = True) -> Path:
    """Write a point cloud PLY with extra per-point scalar properties.

    Parameters
    ----------
    points : (n, 3) float
    normals : (n, 3) float, optional
        Written as ``nx ny nz``.
    properties : mapping of name to (n,) array, optional
        Floats are written as ``float``, integers as ``int``, under the names
        given. CloudCompare shows only ``scalar_<name>`` properties (as
        ``<name>``) and MeshLab only ``quality``: :func:`core.changes.labels.label_properties`
        names a change detection's labels so.

    The file is written under a temporary name and renamed into place.
    """
    from plyfile import PlyData, PlyElement

    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must be (n, 3), got {points.shape}")
    n = len(points)
    columns: list[tuple[str, str, np.ndarray]] = [
        ("x", "f4", points[:, 0]), ("y", "f4", points[:, 1]), ("z", "f4", points[:, 2])]
    if normals is not None:
        normals = np.asarray(normals, dtype=np.float64).reshape(n, 3)
        columns += [("nx", "f4", normals[:, 0]), ("ny", "f4", normals[:, 1]), ("nz", "f4", normals[:, 2])]
    for name, values in (properties or {}).items():
        values = np.asarray(values).reshape(-1)
        if len(values) != n:
            raise ValueError(f"property {name!r} has {len(values)} values for {n} points")
        if np.issubdtype(values.dtype, np.integer) or values.dtype == bool:
            columns.append((name, "i4", values.astype(np.int32)))
        else:
            columns.append((name, "f4", values.astype(np.float32)))
    data = np.empty(n, dtype=[(name, dt) for name, dt, _ in columns])
    for name, _, values in columns:
        data[name] = values
    element = PlyElement.describe(data, "vertex")
    with atomic_path(path) as tmp:
        PlyData([element], text=not binary).write(str(tmp))
    return Path(path)


def write_mesh(path: str | Path, mesh: trimesh.Trimesh) -> Path:
    """Write a mesh in the format its suffix names (STL, OBJ, OFF, PLY, 3MF)."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in (*MESH_SUFFIXES, ".ply"):
        raise UnsupportedFormatError(f"cannot write meshes as {suffix or '(no suffix)'!r}", path)
    # Export to memory: trimesh's 3MF writer otherwise leaves its file handle
    # for the garbage collector (a ResourceWarning at some random later time).
    data = mesh.export(file_type=suffix[1:])
    atomic_write_bytes(path, data.encode() if isinstance(data, str) else bytes(data))
    return path
