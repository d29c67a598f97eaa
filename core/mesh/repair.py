"""Turn a real user's triangle soup into a closed, oriented, manifold volume.

:func:`repair_mesh` runs these steps, each reported when it changed something:

1. merge vertices closer than a tiny fraction of the object's size;
2. drop faces that collapsed to a line or point, and duplicate faces (an
   oppositely wound pair is an internal membrane: both go);
3. split non-manifold edges and vertices (:mod:`core.mesh.nonmanifold`):
   two solids touching at an edge or a vertex become two touching manifold
   pieces, as manifold3d expects;
4. close holes whose boundary loop has at most ``max_hole_edges`` edges with
   a fan around the loop's centroid (small cracks and pinholes, not missing
   halves of an object);
5. make the winding consistent per connected piece and outward facing
   (positive signed volume; a shell nested inside another one faces inward);
6. check the result with manifold3d.

The geometry is kept: no vertex moves except by the merge tolerance, and the
only new vertices are hole centroids. Nothing is voxelised or remeshed.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from core.errors import InputError
from core.mesh.checks import mesh_checks
from core.mesh.edges import HalfEdges, face_components, row_groups, signed_volume, used_vertices
from core.mesh.nonmanifold import split_non_manifold
from core.mesh.shells import nesting_depth
from core.mesh.solid import manifold_refusal

logger = logging.getLogger(__name__)

#: Vertices closer than this fraction of the bounding diagonal are one vertex.
MERGE_TOLERANCE_REL = 1e-6
#: Holes with more boundary edges than this stay open (and make repair fail)
#: unless the caller passes ``max_hole_edges``.
DEFAULT_MAX_HOLE_EDGES = 100
#: Closed pieces enclosing less than this fraction of the bounding box's
#: volume are flat sheets or slivers, not material; they are dropped.
MIN_PIECE_VOLUME_REL = 1e-9


@dataclass(frozen=True)
class RepairResult:
    """A repaired mesh and what was done to get it.

    Attributes
    ----------
    mesh : trimesh.Trimesh
        Watertight, consistently wound, outward facing, manifold.
    steps : tuple of str
        Human-readable steps that changed something, in order.
    """

    mesh: trimesh.Trimesh
    steps: tuple[str, ...]


def repair_mesh(mesh: trimesh.Trimesh, *, max_hole_edges: int | None = None,
                path: str | Path | None = None) -> RepairResult:
    """Repair ``mesh`` into a volume usable as a manifold3d operand.

    Parameters
    ----------
    mesh : trimesh.Trimesh
        Any triangle mesh (vertices need not be merged).
    max_hole_edges : int, optional
        Largest hole (boundary edges) to close; default
        :data:`DEFAULT_MAX_HOLE_EDGES`.
    path : str or Path, optional
        The file the mesh came from, named in errors.

    Returns
    -------
    RepairResult

    Raises
    ------
    InputError
        ``"cannot be repaired: ..."`` when the mesh has larger holes, is
        non-orientable, encloses no volume, or manifold3d still rejects it.
    """
    try:
        return _repair(mesh, max_hole_edges, path)
    except InputError:
        if not mesh_checks(mesh).closed_volume:
            raise
    # Already a closed volume that the steps above would spoil (merging the
    # close but distinct vertices of a boolean's output can pinch it): kept.
    logger.info("repair would break a mesh that is already a closed volume; kept as it is")
    return RepairResult(mesh=trimesh.Trimesh(np.array(mesh.vertices), np.array(mesh.faces),
                                             process=False), steps=())


def _repair(mesh: trimesh.Trimesh, max_hole_edges: int | None,
            path: str | Path | None) -> RepairResult:
    limit = DEFAULT_MAX_HOLE_EDGES if max_hole_edges is None else int(max_hole_edges)
    if path is None and mesh.metadata.get("file_path"):
        path = mesh.metadata["file_path"]
    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    faces = np.asarray(mesh.faces, dtype=np.int64).reshape(-1, 3)
    if len(faces) == 0:
        raise InputError("cannot be repaired: no triangles", path)
    if not np.isfinite(vertices).all():
        raise InputError("cannot be repaired: NaN or infinite vertex coordinates", path)
    steps: list[str] = []
    diagonal = float(np.linalg.norm(np.ptp(vertices[used_vertices(faces, len(vertices))], axis=0)))
    if diagonal <= 0:
        raise InputError("cannot be repaired: all vertices coincide", path)

    vertices, faces, merged = _merge_vertices(vertices, faces, MERGE_TOLERANCE_REL * diagonal)
    if merged:
        steps.append(f"merged {merged} duplicate vertices")
    faces, collapsed, duplicates = _drop_bad_faces(faces)
    if collapsed:
        steps.append(f"removed {collapsed} collapsed faces")
    if duplicates:
        steps.append(f"removed {duplicates} duplicate faces")
    if len(faces) == 0:
        raise InputError("cannot be repaired: no triangles left after removing duplicates", path)

    vertices, faces, split_edges, split_vertices = split_non_manifold(vertices, faces)
    if split_edges:
        steps.append(f"split {split_edges} non-manifold edges")
    if split_vertices:
        steps.append(f"split {split_vertices} non-manifold vertices")

    vertices, faces, closed, largest, too_big = _close_holes(vertices, faces, limit)
    if too_big:
        raise InputError(
            f"cannot be repaired: {len(too_big)} holes larger than {limit} edges "
            f"(largest {max(too_big)} edges)", path)
    if closed:
        steps.append(f"closed {closed} holes (max {largest} edges)")
        # A centroid fan can leave a vertex whose umbrella is two disks.
        vertices, faces, _, again = split_non_manifold(vertices, faces)
        if again:
            steps.append(f"split {again} non-manifold vertices after closing holes")

    faces, flipped = _orient(vertices, faces, path)
    if flipped:
        steps.append(f"fixed winding of {flipped} faces")
    vertices, faces, dropped = _drop_empty_pieces(vertices, faces, diagonal)
    if dropped:
        steps.append(f"removed {dropped} pieces enclosing no volume")
    if len(faces) == 0:
        raise InputError("cannot be repaired: encloses no volume", path)

    result = trimesh.Trimesh(vertices, faces, process=False)
    refusal = manifold_refusal(result)
    if refusal is not None:
        raise InputError(f"cannot be repaired: manifold3d rejects the result ({refusal})", path)
    for step in steps:
        logger.info("%s: %s", path or "mesh", step)
    return RepairResult(mesh=result, steps=tuple(steps))


# -- steps ---------------------------------------------------------------------

def _merge_vertices(vertices: np.ndarray, faces: np.ndarray,
                    tolerance: float) -> tuple[np.ndarray, np.ndarray, int]:
    """Merge vertices within ``tolerance``; drop unused ones. Returns (v, f, merged)."""
    used = used_vertices(faces, len(vertices))
    tree = cKDTree(vertices[used])
    pairs = tree.query_pairs(tolerance, output_type="ndarray")
    n = len(used)
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    _, labels = connected_components(graph, directed=False)
    # Each cluster keeps its first vertex's position (no averaging: geometry stays put).
    _, first = np.unique(labels, return_index=True)
    remap = np.full(len(vertices), -1, dtype=np.int64)
    remap[used] = labels
    merged = len(vertices) - len(first)
    return vertices[used[first]], remap[faces], merged


def _drop_bad_faces(faces: np.ndarray) -> tuple[np.ndarray, int, int]:
    """Remove faces with a repeated vertex and duplicate faces."""
    ok = (faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 2] != faces[:, 0])
    collapsed = int((~ok).sum())
    faces = faces[ok]
    # A face's identity is its sorted vertex triple; its orientation is the
    # parity of the permutation that sorts it.
    order = np.argsort(faces, axis=1)
    key = np.take_along_axis(faces, order, axis=1)
    parity = _permutation_parity(order)
    group, counts = row_groups(key)
    keep = np.ones(len(faces), dtype=bool)
    for g in np.flatnonzero(counts > 1):
        members = np.flatnonzero(group == g)
        plus = members[parity[members] == 0]
        minus = members[parity[members] == 1]
        keep[members] = False
        # Opposite pairs cancel (an internal membrane); what is left over keeps one copy.
        surplus = len(plus) - len(minus)
        if surplus > 0:
            keep[plus[0]] = True
        elif surplus < 0:
            keep[minus[0]] = True
    return faces[keep], collapsed, int((~keep).sum())


def _permutation_parity(order: np.ndarray) -> np.ndarray:
    """(n, 3) permutations of 0..2 -> (n,) 0 for even, 1 for odd."""
    inversions = ((order[:, 0] > order[:, 1]).astype(int) + (order[:, 0] > order[:, 2])
                  + (order[:, 1] > order[:, 2]))
    return inversions % 2


def _boundary_loops(faces: np.ndarray) -> list[list[int]]:
    """Directed boundary loops as lists of vertices, following the faces' winding."""
    half = HalfEdges.of(faces)
    boundary = half.directed[half.counts[half.edge] == 1]
    nxt: dict[int, list[int]] = {}
    for u, v in boundary.tolist():
        nxt.setdefault(u, []).append(v)
    loops: list[list[int]] = []
    while nxt:
        start = next(iter(nxt))
        loop = [start]
        cur = start
        while True:
            targets = nxt[cur]
            v = targets.pop()
            if not targets:
                del nxt[cur]
            if v == start:
                break
            loop.append(v)
            cur = v
            if cur not in nxt:  # an open chain (only on inconsistent winding)
                break
        loops.append(loop)
    return loops


def _close_holes(vertices: np.ndarray, faces: np.ndarray,
                 limit: int) -> tuple[np.ndarray, np.ndarray, int, int, list[int]]:
    """Fan-fill boundary loops of at most ``limit`` edges. Returns (v, f, closed, largest, too big)."""
    loops = _boundary_loops(faces)
    new_vertices: list[np.ndarray] = []
    new_faces: list[list[int]] = []
    too_big = [len(loop) for loop in loops if len(loop) > limit]
    closed, largest = 0, 0
    next_index = len(vertices)
    for loop in loops:
        if len(loop) > limit or len(loop) < 3:
            continue
        closed += 1
        largest = max(largest, len(loop))
        # The new faces run against the boundary's half-edges (u -> v).
        if len(loop) == 3:
            new_faces.append([loop[2], loop[1], loop[0]])
            continue
        new_vertices.append(vertices[loop].mean(axis=0))
        centre = next_index
        next_index += 1
        for i, u in enumerate(loop):
            v = loop[(i + 1) % len(loop)]
            new_faces.append([v, u, centre])
    if new_vertices:
        vertices = np.vstack([vertices, np.asarray(new_vertices)])
    if new_faces:
        faces = np.vstack([faces, np.asarray(new_faces, dtype=np.int64)])
    return vertices, faces, closed, largest, too_big


def _orient(vertices: np.ndarray, faces: np.ndarray,
            path: str | Path | None) -> tuple[np.ndarray, int]:
    """Consistent, outward winding per piece. Returns (faces, number flipped)."""
    original = faces.copy()
    n = len(faces)
    half = HalfEdges.of(faces)
    h1, h2 = half.neighbours()
    f1, f2 = half.face[h1], half.face[h2]
    # Two faces agree when they run along their shared edge in opposite directions.
    agree = half.directed[h1, 0] != half.directed[h2, 0]
    # Doubled graph: node f is "face f as is", node n + f is "face f flipped".
    # Agreeing neighbours link as-is to as-is; disagreeing ones link as-is to
    # flipped. A face linked to its own flipped self is on a Moebius strip.
    rows = np.concatenate([f1, f1 + n])
    cols = np.concatenate([np.where(agree, f2, f2 + n), np.where(agree, f2 + n, f2)])
    graph = coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(2 * n, 2 * n))
    _, labels = connected_components(graph, directed=False)
    if (labels[:n] == labels[n:]).any():
        raise InputError("cannot be repaired: surface is not orientable", path)
    # Of each mirror pair of components, the one with the lower label is kept as is.
    flip = labels[:n] > labels[n:]
    faces = faces.copy()
    faces[flip] = faces[flip][:, ::-1]
    faces = _face_outward(vertices, faces)
    flipped = int((faces != original).any(axis=1).sum())
    return faces, flipped


def _face_outward(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Flip pieces so each encloses positive volume, or negative when nested in another."""
    count, labels = face_components(faces)
    volumes = np.array([signed_volume(vertices, faces[labels == k]) for k in range(count)])
    depth = np.zeros(count, dtype=int)
    if count > 1:
        depth = nesting_depth(vertices, faces, labels, count)
    faces = faces.copy()
    for k in range(count):
        want_positive = depth[k] % 2 == 0
        if (volumes[k] > 0) != want_positive and volumes[k] != 0:
            sel = labels == k
            faces[sel] = faces[sel][:, ::-1]
    return faces


def _drop_empty_pieces(vertices: np.ndarray, faces: np.ndarray,
                       diagonal: float) -> tuple[np.ndarray, np.ndarray, int]:
    """Remove closed pieces that enclose (almost) nothing, e.g. a filled flat sheet."""
    count, labels = face_components(faces)
    threshold = MIN_PIECE_VOLUME_REL * diagonal**3
    keep = np.ones(len(faces), dtype=bool)
    dropped = 0
    for k in range(count):
        sel = labels == k
        if abs(signed_volume(vertices, faces[sel])) <= threshold:
            keep[sel] = False
            dropped += 1
    faces = faces[keep]
    used = used_vertices(faces, len(vertices))
    remap = np.full(len(vertices), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    return vertices[used], remap[faces], dropped
