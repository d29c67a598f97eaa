"""A scan ready for the pipeline: from the scanner, or a file dropped into the watched folder."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from core.io.files import read_geometry
from core.types import PointCloud
from drivers.base import DeviceIdentity


@dataclass(frozen=True)
class CapturedScan:
    """A scan ready for the pipeline, from the scanner or a dropped file."""

    cloud: PointCloud
    #: A scanner's identity, or the fields of one for a dropped file (no device).
    identity: DeviceIdentity | dict[str, str]
    units: str
    trigger: str
    trigger_detail: dict[str, Any] = field(default_factory=dict)
    meta: dict[str, Any] = field(default_factory=dict)


def scan_from_file(path: Path, trigger: str, detail: dict[str, Any] | None = None) -> CapturedScan:
    """A dropped scan file as a :class:`CapturedScan`.

    Vendor software exports either clouds or meshes; a scan mesh's vertices
    are the measured points, so those (with vertex normals) are the cloud.
    """
    geometry = read_geometry(path)
    if geometry.cloud is not None:
        cloud = geometry.cloud
    else:
        assert geometry.mesh is not None
        mesh = geometry.mesh
        cloud = PointCloud(points=np.asarray(mesh.vertices, dtype=np.float64),
                           normals=np.asarray(mesh.vertex_normals, dtype=np.float64), source=path)
    identity = {"driver": "drop-folder", "model": "", "serial": "", "firmware": "",
                "profile": path.suffix.lower().lstrip(".")}
    return CapturedScan(cloud=cloud, identity=identity, units=str(geometry.meta.get("units", "mm")),
                        trigger=trigger, trigger_detail={**(detail or {}), "file": str(path)})
