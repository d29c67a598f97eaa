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

#: A pinch's vertices are pulled apart by this many float32 steps (of the
#: largest coordinate): far below any scanner's noise, far above rounding.
PINCH_STEPS = 64


def as_stored(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """``mesh`` with its vertices rounded to float32, coinciding ones joined and collapsed faces dropped.

    Faces are kept in their order (those that collapsed to a line or a
    point left out), so per-face values of the result can be computed from
    it; nothing else about the mesh is changed.

    Vertices that coincide without an edge between them are a pinch: two
    sheets of a closed surface touching (a Poisson surface folded onto
    itself, a boolean's solids meeting at an edge). Joined, they would make
    the surface open or its faces turn the wrong way, in our reader and in
    every slicer's. They are pulled apart instead, each a few float32 steps
    into its own side (:data:`PINCH_STEPS`), leaving a hairline gap.

    Returns
    -------
    trimesh.Trimesh
        Not re-processed (``process=False``); the input itself when no two
        vertices coincide in float32.
    """
    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    rounded = vertices.astype(np.float32).astype(np.float64)
    unique, inverse = np.unique(rounded, axis=0, return_inverse=True)
    if len(unique) == len(rounded):
        return mesh
    pinched = _pinched(np.asarray(mesh.faces), inverse.reshape(-1), len(unique))
    if pinched.any():
        vertices = vertices.copy()
        step = PINCH_STEPS * float(np.spacing(np.float32(np.abs(vertices).max())))
        normals = np.asarray(mesh.vertex_normals)
        vertices[pinched] -= step * normals[pinched]
        rounded = vertices.astype(np.float32).astype(np.float64)
        unique, inverse = np.unique(rounded, axis=0, return_inverse=True)
    faces = inverse.reshape(-1)[np.asarray(mesh.faces)]
    kept = (faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 0] != faces[:, 2])
    out = trimesh.Trimesh(unique, faces[kept], process=False)
    out.remove_unreferenced_vertices()
    return out


def _pinched(faces: np.ndarray, joined: np.ndarray, groups: int) -> np.ndarray:
    """Vertices that would be joined to another with no edge between them to collapse.

    Parameters
    ----------
    faces : (f, 3) int
    joined : (v,) int
        Each vertex's float32 position, as an index into the unique positions.
    groups : int
        How many unique positions there are.

    Returns
    -------
    (v,) bool
    """
    shared = np.bincount(joined, minlength=groups)[joined] > 1
    edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    collapsing = edges[joined[edges[:, 0]] == joined[edges[:, 1]]]
    # A vertex at one end of a collapsing edge goes with its neighbour (the
    # sliver between them is dropped), and so does every vertex of its group.
    collapses = np.zeros(groups, dtype=bool)
    collapses[joined[collapsing.reshape(-1)]] = True
    return shared & ~collapses[joined]
