"""The closed shells of a mesh: which nest in which, bubbles and specks dropped, touching sheets drawn apart.

Booleans on scanned surfaces leave closed shells no real part has (a void
inside the material, a speck) and sheets that only touch at a vertex or an
edge; these functions find and remove them without remeshing.
"""

from __future__ import annotations

import logging

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from core.mesh.edges import face_components, signed_volume, used_vertices
from core.mesh.raycast import raycasting_scene, tensor

logger = logging.getLogger(__name__)

#: A closed shell enclosing less than this fraction of the largest shell's
#: volume is a speck, not a part (a glued-on part is far larger).
MIN_SHELL_VOLUME_REL = 1e-4


def nesting_depth(vertices: np.ndarray, faces: np.ndarray, labels: np.ndarray,
                   count: int) -> np.ndarray:
    """How many other pieces contain each piece (tested at one of its vertices)."""
    depth = np.zeros(count, dtype=int)
    # Probe at the centroid of each piece's largest face: a vertex could lie on
    # a neighbour's surface (pieces split at a shared edge touch there).
    probes = np.zeros((count, 3), dtype=np.float32)
    for k in range(count):
        tri = vertices[faces[labels == k]]
        areas = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
        probes[k] = tri[int(np.argmax(areas))].mean(axis=0)
    for k in range(count):
        piece = faces[labels == k]
        scene = raycasting_scene(vertices, piece)
        inside = scene.compute_occupancy(tensor(probes)).numpy() > 0.5
        inside[k] = False
        depth += inside.astype(int)
    return depth




def separate_touching(vertices: np.ndarray, faces: np.ndarray, distance: float) -> np.ndarray:
    """Draw apart vertices that share a position (or nearly) but not their triangles.

    Booleans and level sets (manifold3d) keep a closed, manifold mesh where
    two parts of a surface only touch, by giving the contact two vertices at
    one position. Formats without vertex identity (STL) and slicers weld
    them back into a non-manifold point or edge. Each copy is moved by
    ``distance`` towards the centre of its own ring of neighbours, so the
    sheets no longer touch and no triangle changes its neighbours.

    Parameters
    ----------
    vertices : (v, 3) float
    faces : (f, 3) int
    distance : float
        How far each copy moves (model units); much smaller than an edge.

    Returns
    -------
    vertices : (v, 3) float
        A copy, with the touching vertices moved.
    """
    vertices = np.array(vertices, dtype=np.float64)
    if len(vertices) == 0 or distance <= 0:
        return vertices
    # Copies at one position, and vertices of other sheets closer than
    # ``distance``: a reader welding vertices by a tolerance joins those too.
    pairs = cKDTree(vertices).query_pairs(distance, output_type="ndarray")
    touching = np.unique(pairs.ravel())
    if len(touching) == 0:
        return vertices
    faces = np.asarray(faces, dtype=np.int64)
    # Sum of each vertex's ring neighbours (each edge counted from both faces).
    ring_sum = np.zeros_like(vertices)
    ring_count = np.zeros(len(vertices))
    for a, b in ((0, 1), (1, 2), (2, 0), (1, 0), (2, 1), (0, 2)):
        np.add.at(ring_sum, faces[:, a], vertices[faces[:, b]])
        np.add.at(ring_count, faces[:, a], 1.0)
    has_ring = touching[ring_count[touching] > 0]
    towards = ring_sum[has_ring] / ring_count[has_ring, None] - vertices[has_ring]
    length = np.linalg.norm(towards, axis=1)
    ok = length > 0
    step = np.minimum(distance, 0.25 * length[ok])
    vertices[has_ring[ok]] += towards[ok] * (step / length[ok])[:, None]
    logger.debug("separated %d touching vertices by up to %.3g", int(ok.sum()), distance)
    return vertices


def drop_stray_shells(mesh: trimesh.Trimesh, *, like: trimesh.Trimesh | None = None,
                      min_volume_rel: float = MIN_SHELL_VOLUME_REL) -> tuple[trimesh.Trimesh, int]:
    """Keep the shells of the real object: drop bubbles inside the material and specks.

    A closed shell nested inside another one is a void no scanner could have
    seen, and a shell a tiny fraction of the object's volume is noise; both
    come out of booleans on scanned surfaces. Slicers print the first as a
    hole and admesh counts both as parts.

    Parameters
    ----------
    mesh : trimesh.Trimesh
        A closed, outward-oriented mesh (shells may share no edges).
    like : trimesh.Trimesh, optional
        The object before the change: as many outer shells and voids as it
        has are kept (the largest), so a hollow part stays hollow.
    min_volume_rel : float
        Shells enclosing less than this fraction of the largest shell's volume are dropped.

    Returns
    -------
    mesh : trimesh.Trimesh
        ``mesh`` itself when nothing was dropped.
    dropped : int
        Shells removed.
    """
    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    faces = np.asarray(mesh.faces, dtype=np.int64)
    keep = _real_shells(vertices, faces, like, min_volume_rel)
    if keep is None:
        return mesh, 0
    labels, kept, count = keep
    faces = faces[np.isin(labels, kept)]
    used = used_vertices(faces, len(vertices))
    remap = np.full(len(vertices), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    dropped = count - len(kept)
    logger.info("dropped %d stray shells (voids inside the material or specks)", dropped)
    return trimesh.Trimesh(vertices[used], remap[faces], process=False), dropped


def shell_counts(mesh: trimesh.Trimesh) -> tuple[int, int]:
    """``(outer, inner)``: closed shells of a mesh not nested in another, and those nested (voids)."""
    faces = np.asarray(mesh.faces, dtype=np.int64)
    if len(faces) == 0:
        return 0, 0
    count, labels = face_components(faces)
    depth = nesting_depth(np.asarray(mesh.vertices, dtype=np.float64), faces, labels, count) \
        if count > 1 else np.zeros(1, dtype=int)
    inner = int((depth > 0).sum())
    return count - inner, inner


def _real_shells(vertices: np.ndarray, faces: np.ndarray, like: trimesh.Trimesh | None,
                 min_volume_rel: float) -> tuple[np.ndarray, np.ndarray, int] | None:
    """Labels per face, the shell labels to keep and the shell count; None to keep all."""
    if len(faces) == 0:
        return None
    count, labels = face_components(faces)
    if count == 1:
        return None
    volumes = np.abs([signed_volume(vertices, faces[labels == k]) for k in range(count)])
    depth = nesting_depth(vertices, faces, labels, count)
    outer_wanted, inner_wanted = shell_counts(like) if like is not None else (count, 0)
    big = volumes >= min_volume_rel * volumes.max()
    kept: list[int] = []
    for nested, wanted in ((False, outer_wanted), (True, inner_wanted)):
        candidates = [k for k in np.argsort(-volumes) if big[k] and (depth[k] > 0) == nested]
        kept += [int(k) for k in candidates[:max(wanted, 1 if not nested else 0)]]
    if len(kept) == count:
        return None
    return labels, np.array(sorted(kept)), count
