"""A mesh as a file in single precision will hold it.

STL and 3MF store vertex coordinates as 32-bit floats, and STL keeps no
vertex identity: a reader joins the triangles whose corners coincide. Two
vertices of a boolean's result (computed in double precision) that differ
by less than a float32 step are one vertex in the file: the sliver between
them collapses, and a model that was a closed volume in memory can come
back open, or with faces turned the wrong way. :func:`as_stored` gives the
mesh that comes back, so that it can be checked (and its provenance kept
per face) before it is written, not after.
"""

from __future__ import annotations

import numpy as np
import trimesh


def as_stored(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """``mesh`` with its vertices rounded to float32, coinciding ones joined and collapsed faces dropped.

    Faces are kept in their order (those that collapsed to a line or a
    point left out), so per-face values of the result can be computed from
    it; nothing else about the mesh is changed.

    Returns
    -------
    trimesh.Trimesh
        Not re-processed (``process=False``); the input itself when no two
        vertices coincide in float32.
    """
    rounded = np.asarray(mesh.vertices, dtype=np.float32).astype(np.float64)
    unique, inverse = np.unique(rounded, axis=0, return_inverse=True)
    if len(unique) == len(rounded):
        return mesh
    faces = inverse.reshape(-1)[np.asarray(mesh.faces)]
    kept = (faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 0] != faces[:, 2])
    out = trimesh.Trimesh(unique, faces[kept], process=False)
    out.remove_unreferenced_vertices()
    return out
