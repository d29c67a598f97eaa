"""Open3D ray-casting scenes over triangles and the tensors they take, built one way.

Open3D is imported on first use (it costs seconds at start-up). Its stubs
declare ``Tensor``'s constructor with the dtype and device required (at run
time both default to the array's dtype and the CPU); these helpers pass
both, so the callers stay typed.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    import open3d as o3d


def tensor(array: np.ndarray, *, integer: bool = False) -> o3d.core.Tensor:
    """A CPU copy of ``array`` as Open3D float32 (or, with ``integer``, uint32)."""
    import open3d as o3d

    if integer:
        return o3d.core.Tensor(np.asarray(array, dtype=np.uint32), o3d.core.uint32,
                               o3d.core.Device("CPU:0"))
    return o3d.core.Tensor(np.asarray(array, dtype=np.float32), o3d.core.float32,
                           o3d.core.Device("CPU:0"))


def raycasting_scene(vertices: np.ndarray, faces: np.ndarray) -> o3d.t.geometry.RaycastingScene:
    """A scene holding the triangles ``faces`` (f, 3) int over ``vertices`` (v, 3) float."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(tensor(vertices), tensor(faces, integer=True))
    return scene
