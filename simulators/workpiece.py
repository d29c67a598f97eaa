"""The physical object on the turntable: a watertight mesh that can be carved and built up.

A :class:`Workpiece` is immutable: every tool returns a new one, so a test
can keep the "before" and "after" of a carve side by side. All booleans go
through manifold3d (exact, robust, manifold in and out). Units are mm.

:class:`WorkpieceFile` watches a file on disk so that a person or a test
can "carve" by writing a new STL: the simulator asks for ``current()``
before each scan and gets the new shape as soon as the file has changed.
"""

from __future__ import annotations

import hashlib
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path

import manifold3d
import numpy as np
import trimesh

from core.errors import InputError
from core.io.files import read_mesh, write_mesh
from core.mesh.checks import mesh_checks
from core.mesh.repair import repair_mesh
from core.mesh.solid import from_manifold, to_manifold

logger = logging.getLogger(__name__)

#: Largest distance between a tool's true round surface and its polygons, mm
#: (polygonal tools are then scaled to the true tool's volume).
TOOL_CHORD_ERROR_MM = 0.005
#: How far a tool extends back out of the surface, as a fraction of its
#: radius, so a cut that starts on the surface does not leave a skin.
ENTRY_OVERSHOOT = 1.0


@dataclass(frozen=True, eq=False)
class Workpiece:
    """A watertight solid in millimetres.

    Attributes
    ----------
    mesh : trimesh.Trimesh
        Watertight, outward facing, manifold (checked on construction).
    units : str
        Always ``"mm"``.
    repair_steps : tuple of str
        What :func:`core.mesh.repair.repair_mesh` did when it was loaded.
    """

    mesh: trimesh.Trimesh
    units: str = "mm"
    repair_steps: tuple[str, ...] = field(default=())

    def __post_init__(self) -> None:
        if self.units != "mm":
            raise ValueError(f"workpieces are in mm, got {self.units!r}")

    # -- construction -----------------------------------------------------------

    @classmethod
    def from_file(cls, path: str | Path, *, repair: bool = True) -> Workpiece:
        """Load an STL/OBJ/PLY/OFF/3MF in mm; repair it unless ``repair=False``.

        Raises
        ------
        InputError
            Unreadable, or not a closed volume (and not repairable).
        """
        mesh = read_mesh(path)
        return cls.from_mesh(mesh, repair=repair, path=path)

    @classmethod
    def from_mesh(cls, mesh: trimesh.Trimesh, *, repair: bool = True,
                  path: str | Path | None = None) -> Workpiece:
        """Wrap a mesh (mm), repairing it first unless ``repair=False``."""
        if repair:
            result = repair_mesh(mesh, path=path)
            return cls(mesh=result.mesh, repair_steps=result.steps)
        if not mesh_checks(mesh).closed_volume:
            raise InputError("not a closed, outward facing manifold volume (load with repair=True)", path)
        return cls(mesh=mesh)

    @classmethod
    def _from_solid(cls, solid: manifold3d.Manifold, what: str) -> Workpiece:
        if solid.is_empty():
            raise ValueError(f"{what} removed the whole workpiece")
        workpiece = cls(mesh=from_manifold(solid))
        workpiece.__dict__["_manifold"] = solid  # already converted: keep it for the next tool
        return workpiece

    # -- facts ------------------------------------------------------------------

    @property
    def volume(self) -> float:
        """Enclosed volume, mm³."""
        return float(self._solid().volume())

    @property
    def size_mm(self) -> float:
        """Bounding box diagonal, mm."""
        return float(np.linalg.norm(self.mesh.extents))

    def _solid(self) -> manifold3d.Manifold:
        # Converting a large mesh costs as much as a boolean: do it once per workpiece.
        # (The dataclass is frozen, so the cache goes straight into the instance dict.)
        solid = self.__dict__.get("_manifold")
        if solid is None:
            solid = to_manifold(self.mesh)
            self.__dict__["_manifold"] = solid
        return solid

    # -- removing material ---------------------------------------------------------

    def carve_sphere(self, center: np.ndarray, radius_mm: float) -> Workpiece:
        """Remove a ball (a ball-end burr pressed in)."""
        _positive(radius_mm=radius_mm)
        tool = _sphere(np.asarray(center, dtype=np.float64), radius_mm)
        return self._from_solid(self._solid() - tool, "carve_sphere")

    def drill(self, start: np.ndarray, direction: np.ndarray, radius_mm: float,
              depth_mm: float) -> Workpiece:
        """Drill a flat-bottomed hole ``depth_mm`` deep from ``start`` along ``direction``.

        The drill also reaches ``radius_mm`` back out of ``start``, so a start
        point on the surface leaves a clean entry.
        """
        _positive(radius_mm=radius_mm, depth_mm=depth_mm)
        axis = _unit(direction, "direction")
        back = ENTRY_OVERSHOOT * radius_mm
        segments = _segments(radius_mm)
        r = _cylinder_radius(radius_mm, segments)
        tool = manifold3d.Manifold.cylinder(depth_mm + back, r, r, segments)
        frame = _frame(axis)
        origin = np.asarray(start, dtype=np.float64) - axis * back
        return self._from_solid(self._solid() - _placed(tool, frame, origin), "drill")

    def saw_cut(self, center: np.ndarray, normal: np.ndarray, width_mm: float, depth_mm: float,
                length_mm: float, *, along: np.ndarray | None = None) -> Workpiece:
        """Cut a rectangular slot (a saw kerf, or a box taken out).

        Parameters
        ----------
        center : (3,)
            Middle of the slot's mouth, on the surface.
        normal : (3,)
            Outward surface normal there: the slot goes ``depth_mm`` against it.
        width_mm, depth_mm, length_mm : float
            Kerf width, depth into the part, length along the cut.
        along : (3,), optional
            Direction of the cut's length (made perpendicular to ``normal``);
            default the world axis most perpendicular to ``normal``.
        """
        _positive(width_mm=width_mm, depth_mm=depth_mm, length_mm=length_mm)
        n = _unit(normal, "normal")
        if along is None:
            along = np.eye(3)[int(np.argmin(np.abs(n)))]
        a = np.asarray(along, dtype=np.float64) - n * float(np.dot(along, n))
        a = _unit(a, "along (parallel to normal)")
        b = np.cross(n, a)
        back = ENTRY_OVERSHOOT * width_mm
        box = manifold3d.Manifold.cube([length_mm, width_mm, depth_mm + back], center=False)
        box = box.translate([-length_mm / 2, -width_mm / 2, 0.0])
        frame = np.column_stack([a, b, -n])  # box z runs into the part
        origin = np.asarray(center, dtype=np.float64) + n * back
        return self._from_solid(self._solid() - _placed(box, frame, origin), "saw_cut")

    def file_stroke(self, path_points: np.ndarray, radius_mm: float) -> Workpiece:
        """Remove what a round file of ``radius_mm`` sweeps along ``path_points`` (k, 3)."""
        _positive(radius_mm=radius_mm)
        pts = np.asarray(path_points, dtype=np.float64).reshape(-1, 3)
        if len(pts) < 1:
            raise ValueError("file_stroke needs at least one point")
        balls = [_sphere(p, radius_mm) for p in pts]
        if len(balls) == 1:
            tool = balls[0]
        else:
            # Each segment is the convex hull of its two end balls: a capsule.
            capsules = [manifold3d.Manifold.batch_hull([balls[i], balls[i + 1]])
                        for i in range(len(balls) - 1)]
            tool = manifold3d.Manifold.batch_boolean(capsules, manifold3d.OpType.Add)
        return self._from_solid(self._solid() - tool, "file_stroke")

    # -- adding material -------------------------------------------------------------

    def glue(self, part: trimesh.Trimesh) -> Workpiece:
        """Glue on a part (mm, same frame): the union, the part repaired first."""
        repaired = repair_mesh(part).mesh
        return self._from_solid(self._solid() + to_manifold(repaired), "glue")

    def add_sphere(self, center: np.ndarray, radius_mm: float) -> Workpiece:
        """Add a ball of material (a blob of filler)."""
        _positive(radius_mm=radius_mm)
        return self._from_solid(self._solid() + _sphere(np.asarray(center, float), radius_mm),
                                "add_sphere")

    def add_box(self, center: np.ndarray, size_mm: np.ndarray,
                rotation: np.ndarray | None = None) -> Workpiece:
        """Add a box ``size_mm`` (3,) centred at ``center``, axes rotated by ``rotation`` (3, 3)."""
        size = np.asarray(size_mm, dtype=np.float64).reshape(3)
        _positive(size_mm=float(size.min()))
        frame = np.eye(3) if rotation is None else np.asarray(rotation, dtype=np.float64)
        box = manifold3d.Manifold.cube(size.tolist(), center=True)
        return self._from_solid(self._solid() + _placed(box, frame, np.asarray(center, float)),
                                "add_box")

    # -- output ------------------------------------------------------------------------

    def save(self, path: str | Path) -> Path:
        """Write the mesh (format from the suffix, STL usual) atomically."""
        return write_mesh(path, self.mesh)


class WorkpieceFile:
    """A workpiece file that is re-read whenever it changes on disk.

    The file's inode, modification time and size are checked on every
    :meth:`current`; its SHA-256 decides whether it really changed (a
    touch without a change is no change). A file that cannot be read while
    it is being written keeps the previous workpiece until it can.
    """

    def __init__(self, path: str | Path, *, repair: bool = True) -> None:
        self.path = Path(path)
        self.repair = repair
        self.changed = False
        self.generation = 0  # how many distinct contents were loaded
        self._stat: tuple[int, int, int] | None = None
        self._digest: str | None = None
        self._workpiece: Workpiece | None = None

    def current(self) -> Workpiece:
        """The workpiece as the file holds it now; sets :attr:`changed`.

        Raises
        ------
        InputError
            The first load fails (later failures keep the last good one).
        """
        self.changed = False
        try:
            st = self.path.stat()
        except OSError as exc:
            if self._workpiece is None:
                raise InputError("no such file", self.path) from exc
            logger.warning("%s: cannot stat (%s); keeping the previous workpiece", self.path, exc)
            return self._workpiece
        # The inode changes on every atomic save, even within one mtime tick.
        stat = (st.st_ino, st.st_mtime_ns, st.st_size)
        if self._workpiece is not None and stat == self._stat:
            return self._workpiece
        data = self.path.read_bytes()
        digest = hashlib.sha256(data).hexdigest()
        self._stat = stat
        if self._workpiece is not None and digest == self._digest:
            return self._workpiece
        try:
            workpiece = Workpiece.from_file(self.path, repair=self.repair)
        except InputError:
            if self._workpiece is None:
                raise
            logger.warning("%s: unreadable now; keeping the previous workpiece", self.path)
            self._stat = None  # try again next time
            return self._workpiece
        self._digest = digest
        self._workpiece = workpiece
        self.changed = True
        self.generation += 1
        logger.info("%s: loaded workpiece generation %d (%.1f mm³)", self.path, self.generation,
                    workpiece.volume)
        return workpiece


# -- tools ------------------------------------------------------------------------------

def _segments(radius_mm: float) -> int:
    """Polygon count so the chord error stays under TOOL_CHORD_ERROR_MM (16..256)."""
    ratio = min(TOOL_CHORD_ERROR_MM / radius_mm, 1.0)
    n = math.pi / math.acos(1.0 - ratio) if ratio < 1.0 else 16
    return int(min(max(math.ceil(n), 16), 256))


def _sphere(center: np.ndarray, radius_mm: float) -> manifold3d.Manifold:
    """A polygonal ball scaled to the true ball's volume (so removed volumes are unbiased)."""
    segments = min(_segments(radius_mm), 128)  # spheres cost segments²
    ball = manifold3d.Manifold.sphere(radius_mm, segments)
    scale = (4 / 3 * math.pi * radius_mm**3 / ball.volume()) ** (1 / 3)
    return ball.scale([scale] * 3).translate(center.tolist())


def _cylinder_radius(radius_mm: float, segments: int) -> float:
    """Radius of a ``segments``-gon with the area of a circle of ``radius_mm``."""
    angle = 2 * math.pi / segments
    return radius_mm * math.sqrt(angle / math.sin(angle))


def _unit(vector: np.ndarray, name: str) -> np.ndarray:
    v = np.asarray(vector, dtype=np.float64).reshape(3)
    norm = float(np.linalg.norm(v))
    if not np.isfinite(norm) or norm < 1e-12:
        raise ValueError(f"{name} must be a non-zero vector")
    return v / norm


def _frame(z_axis: np.ndarray) -> np.ndarray:
    """A rotation (3, 3) whose third column is ``z_axis``."""
    helper = np.eye(3)[int(np.argmin(np.abs(z_axis)))]
    x = np.cross(helper, z_axis)
    x /= np.linalg.norm(x)
    return np.column_stack([x, np.cross(z_axis, x), z_axis])


def _placed(solid: manifold3d.Manifold, rotation: np.ndarray, origin: np.ndarray) -> manifold3d.Manifold:
    """``solid`` rotated by ``rotation`` (3, 3) then moved to ``origin``."""
    affine = np.column_stack([rotation, origin])  # manifold3d takes a (3, 4) matrix
    return solid.transform(affine)


def _positive(**values: float) -> None:
    for name, value in values.items():
        if not (np.isfinite(value) and value > 0):
            raise ValueError(f"{name} must be > 0, got {value}")
