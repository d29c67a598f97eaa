"""Plain data carried between the core's functions."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    import trimesh  # imported where used: it costs 0.4 s to import
    from OCP.TopoDS import TopoDS_Shape  # OpenCascade: only a B-rep model needs it

#: Per-point fields holding where the sensor looked from (its camera centre,
#: in the cloud's frame): a line of sight from there to the point crossed
#: nothing (see :mod:`core.points.freespace`). Written to PLY as vertex properties.
SENSOR_FIELDS = ("sensor_x", "sensor_y", "sensor_z")


@dataclass(frozen=True)
class PointCloud:
    """A scan or a sampled model.

    Attributes
    ----------
    points : (n, 3) float64
        Coordinates in the file's own units.
    normals : (n, 3) float64 or None
        Unit normals when the source had them (sampled meshes always do).
    fields : mapping of str to (n,) arrays
        Extra per-point properties (``view``, ``laser``, ``face_id``...);
        :data:`SENSOR_FIELDS` are positions and move with the cloud.
    source : Path or None
        The file it was read from, for error messages.
    """

    points: np.ndarray
    normals: np.ndarray | None = None
    fields: Mapping[str, np.ndarray] = field(default_factory=dict)
    source: Path | None = None

    def __len__(self) -> int:
        return int(self.points.shape[0])

    def subset(self, index: np.ndarray) -> PointCloud:
        """The points selected by a boolean mask or an index array."""
        return PointCloud(
            points=self.points[index],
            normals=None if self.normals is None else self.normals[index],
            fields={k: v[index] for k, v in self.fields.items()},
            source=self.source,
        )

    def transformed(self, transform: np.ndarray) -> PointCloud:
        """This cloud moved by a ``(4, 4)`` rigid transform."""
        rot = transform[:3, :3]
        pts = self.points @ rot.T + transform[:3, 3]
        nrm = None if self.normals is None else self.normals @ rot.T
        fields = dict(self.fields)
        sensors = self.sensor_positions()
        if sensors is not None:
            moved = sensors @ rot.T + transform[:3, 3]
            fields.update({name: moved[:, i] for i, name in enumerate(SENSOR_FIELDS)})
        return PointCloud(points=pts, normals=nrm, fields=fields, source=self.source)

    def sensor_positions(self) -> np.ndarray | None:
        """``(n, 3)`` where the sensor saw each point from, or None when the scan does not say."""
        if not all(name in self.fields for name in SENSOR_FIELDS):
            return None
        return np.column_stack([np.asarray(self.fields[name], dtype=np.float64)
                                for name in SENSOR_FIELDS])


@dataclass(frozen=True)
class Geometry:
    """What a file held: a point cloud, a triangle mesh, or (later) a B-rep.

    Exactly one of ``cloud`` and ``mesh`` is set, except for B-rep models,
    which set ``brep`` (an ``OCP`` shape) and ``mesh`` (its triangulation).
    """

    path: Path | None
    cloud: PointCloud | None = None
    mesh: trimesh.Trimesh | None = None
    brep: TopoDS_Shape | None = None
    meta: Mapping[str, Any] = field(default_factory=dict)

    @property
    def kind(self) -> str:
        """``"brep"``, ``"mesh"`` or ``"cloud"``."""
        if self.brep is not None:
            return "brep"
        return "mesh" if self.mesh is not None else "cloud"
