"""Between trimesh and manifold3d, vertex indices kept exactly.

:func:`to_manifold` and :func:`from_manifold` convert without re-merging
vertices (which would undo :mod:`core.mesh.repair`'s splitting of
non-manifold vertices); :func:`manifold_refusal` says why manifold3d refuses
a mesh, whichever way the installed version reports it.
"""

from __future__ import annotations

import manifold3d
import numpy as np
import trimesh

from core.errors import NotManifoldError

#: What manifold3d raises on a mesh it refuses: ``ManifoldError`` from 4.0 on
#: (earlier versions set ``status()`` instead); bad arrays raise the others.
_MANIFOLD_ERRORS: tuple[type[BaseException], ...] = (
    *((manifold3d.ManifoldError,) if hasattr(manifold3d, "ManifoldError") else ()),
    ValueError, RuntimeError, TypeError)


def manifold_refusal(mesh: trimesh.Trimesh) -> str | None:
    """Why manifold3d refuses ``mesh`` as a solid, or None when it takes it.

    manifold3d before 4.0 reports a refused mesh through ``Manifold.status()``;
    4.0 raises ``ManifoldError`` from the constructor instead. Both come out
    here as the status name (``"NotManifold"``, ...) or the error's message.
    """
    try:
        solid = _manifold_of(mesh)
    except _MANIFOLD_ERRORS as exc:
        return str(exc) or type(exc).__name__
    status = solid.status()
    return None if status == manifold3d.Error.NoError else str(status.name)


def to_manifold(mesh: trimesh.Trimesh) -> manifold3d.Manifold:
    """The mesh as a manifold3d solid, vertex indices kept exactly (no merging).

    Raises
    ------
    NotManifoldError
        manifold3d refuses the mesh (open edges, an edge of four faces, ...),
        whichever way the installed manifold3d says so.
    """
    try:
        solid = _manifold_of(mesh)
    except _MANIFOLD_ERRORS as exc:
        raise NotManifoldError(f"not a manifold solid ({exc or type(exc).__name__})") from exc
    status = solid.status()
    if status != manifold3d.Error.NoError:
        raise NotManifoldError(f"not a manifold solid ({status.name})")
    return solid


def _manifold_of(mesh: trimesh.Trimesh) -> manifold3d.Manifold:
    # Fresh writeable copies: nanobind refuses trimesh's read-only cached arrays.
    m64 = manifold3d.Mesh64(
        vert_properties=np.array(mesh.vertices, dtype=np.float64, order="C"),
        tri_verts=np.array(mesh.faces, dtype=np.uint64, order="C"))
    return manifold3d.Manifold(m64)


def from_manifold(solid: manifold3d.Manifold) -> trimesh.Trimesh:
    """A manifold3d solid as a trimesh (not re-processed, so it stays manifold)."""
    m64 = solid.to_mesh64()
    vertices = np.asarray(m64.vert_properties, dtype=np.float64)[:, :3]
    faces = np.asarray(m64.tri_verts, dtype=np.int64).reshape(-1, 3)
    return trimesh.Trimesh(vertices, faces, process=False)
