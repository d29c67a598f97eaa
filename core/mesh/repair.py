"""Turn a real user's triangle soup into a closed, oriented, manifold volume.

:func:`repair_mesh` runs these steps, each reported when it changed something:

1. merge vertices closer than a tiny fraction of the object's size;
2. drop faces that collapsed to a line or point, and duplicate faces (an
   oppositely wound pair is an internal membrane: both go);
3. split non-manifold edges and vertices: where more than two faces meet at
   an edge, faces are paired around the edge so that each pair bounds the
   same solid wedge, then every vertex is duplicated once per fan of faces
   that is connected through its edges (two solids touching at an edge or a
   vertex become two touching manifold pieces, as manifold3d expects);
4. close holes whose boundary loop has at most ``max_hole_edges`` edges with
   a fan around the loop's centroid (small cracks and pinholes, not missing
   halves of an object);
5. make the winding consistent per connected piece and outward facing
   (positive signed volume; a shell nested inside another one faces inward);
6. check the result with manifold3d.

The geometry is kept: no vertex moves except by the merge tolerance, and the
only new vertices are hole centroids. Nothing is voxelised or remeshed.

:func:`to_manifold` and :func:`from_manifold` convert between trimesh and
manifold3d without re-merging vertices (which would undo step 3).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import manifold3d
import numpy as np
import trimesh
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from core.errors import InputError, NotManifoldError

logger = logging.getLogger(__name__)

#: Vertices closer than this fraction of the bounding diagonal are one vertex.
MERGE_TOLERANCE_REL = 1e-6
#: Holes with more boundary edges than this stay open (and make repair fail)
#: unless the caller passes ``max_hole_edges``.
DEFAULT_MAX_HOLE_EDGES = 100
#: What manifold3d raises on a mesh it refuses: ``ManifoldError`` from 4.0 on
#: (earlier versions set ``status()`` instead); bad arrays raise the others.
_MANIFOLD_ERRORS: tuple[type[BaseException], ...] = (
    *((manifold3d.ManifoldError,) if hasattr(manifold3d, "ManifoldError") else ()),
    ValueError, RuntimeError, TypeError)
#: Closed pieces enclosing less than this fraction of the bounding box's
#: volume are flat sheets or slivers, not material; they are dropped.
MIN_PIECE_VOLUME_REL = 1e-9
#: A closed shell enclosing less than this fraction of the largest shell's
#: volume is a speck, not a part (a glued-on part is far larger).
MIN_SHELL_VOLUME_REL = 1e-4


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
        checks = mesh_checks(mesh)
        if not (checks["watertight"] and checks["winding_consistent"] and checks["manifold"]
                and checks["volume"] > 0):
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
    diagonal = float(np.linalg.norm(np.ptp(vertices[_used(faces, len(vertices))], axis=0)))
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

    vertices, faces, split_edges, split_vertices = _split_non_manifold(vertices, faces)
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
        vertices, faces, _, again = _split_non_manifold(vertices, faces)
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


def mesh_checks(mesh: trimesh.Trimesh) -> dict[str, Any]:
    """Facts about a mesh that say whether it can be printed and used in booleans.

    Returns
    -------
    dict
        ``watertight`` (every edge has exactly two faces), ``winding_consistent``
        (every edge is used once in each direction), ``manifold`` (manifold3d
        accepts it), ``volume`` (signed, in the mesh's units cubed), ``genus``
        (summed over pieces), ``euler_number``, ``faces``.
    """
    faces = np.asarray(mesh.faces, dtype=np.int64).reshape(-1, 3)
    directed = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    undirected = np.sort(directed, axis=1)
    _, counts = _unique_rows(undirected, return_counts=True)
    watertight = bool(len(faces)) and bool((counts == 2).all())
    _, directed_counts = _unique_rows(directed, return_counts=True)
    winding = watertight and bool((directed_counts == 1).all())
    manifold_ok = manifold_refusal(mesh) is None
    used = _used(faces, len(mesh.vertices))
    euler = int(len(used) - len(counts) + len(faces))
    pieces = _face_components(faces)[0] if len(faces) else 0
    return {
        "watertight": watertight,
        "winding_consistent": winding,
        "manifold": bool(manifold_ok),
        "volume": float(_signed_volume(np.asarray(mesh.vertices, dtype=np.float64), faces)),
        "genus": int(pieces - euler // 2) if watertight else None,
        "euler_number": euler,
        "faces": len(faces),
    }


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
    return None if status == manifold3d.Error.NoError else status.name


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


# -- steps ---------------------------------------------------------------------

def _merge_vertices(vertices: np.ndarray, faces: np.ndarray,
                    tolerance: float) -> tuple[np.ndarray, np.ndarray, int]:
    """Merge vertices within ``tolerance``; drop unused ones. Returns (v, f, merged)."""
    used = _used(faces, len(vertices))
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
    _, group, counts = _unique_rows(key, return_inverse=True, return_counts=True)
    group = group.reshape(-1)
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


def _split_non_manifold(vertices: np.ndarray,
                        faces: np.ndarray) -> tuple[np.ndarray, np.ndarray, int, int]:
    """Give every fan of faces its own vertex copy. Returns (v, f, edges, vertices split)."""
    n_faces = len(faces)
    directed = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    face_of = np.tile(np.arange(n_faces), 3)
    corner_a = np.concatenate([np.zeros(n_faces, int), np.ones(n_faces, int), np.full(n_faces, 2)])
    corner_b = (corner_a + 1) % 3
    undirected = np.sort(directed, axis=1)
    _, edge_id, counts = _unique_rows(undirected, return_inverse=True, return_counts=True)
    edge_id = edge_id.reshape(-1)
    order = np.argsort(edge_id, kind="stable")
    starts = np.concatenate([[0], np.cumsum(counts)])
    # Pairs of half-edge indices (into ``directed``) that are glued together.
    two = np.flatnonzero(counts == 2)
    glue = [np.column_stack([order[starts[two]], order[starts[two] + 1]])]
    many = np.flatnonzero(counts > 2)
    for e in many:
        members = order[starts[e]:starts[e + 1]]
        glue.append(_pair_around_edge(vertices, faces, directed, face_of, members))
    pairs = np.concatenate(glue) if glue else np.zeros((0, 2), int)
    # Corners (face, k) are nodes; glueing two half-edges joins the corners
    # that sit on the same vertex.
    h1, h2 = pairs[:, 0], pairs[:, 1]
    f1, f2 = face_of[h1], face_of[h2]
    same_dir = directed[h1, 0] == directed[h2, 0]
    c1a, c1b = corner_a[h1], corner_b[h1]
    c2a = np.where(same_dir, corner_a[h2], corner_b[h2])
    c2b = np.where(same_dir, corner_b[h2], corner_a[h2])
    rows = np.concatenate([f1 * 3 + c1a, f1 * 3 + c1b])
    cols = np.concatenate([f2 * 3 + c2a, f2 * 3 + c2b])
    n_corners = 3 * n_faces
    graph = coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(n_corners, n_corners))
    _, labels = connected_components(graph, directed=False)
    corner_vertex = faces.reshape(-1)
    _, first = np.unique(labels, return_index=True)
    source = corner_vertex[first]  # original vertex of each fan
    # The first fan of each vertex keeps the vertex's index, so a mesh that
    # needed no splitting comes back unchanged; extra copies go at the end.
    primary = np.zeros(len(first), dtype=bool)
    _, first_fan = np.unique(source, return_index=True)
    primary[first_fan] = True
    index = np.empty(len(first), dtype=np.int64)
    index[primary] = source[primary]
    extra = np.flatnonzero(~primary)
    index[extra] = len(vertices) + np.arange(len(extra))
    new_vertices = np.vstack([vertices, vertices[source[extra]]])
    new_faces = index[labels].reshape(-1, 3)
    return new_vertices, new_faces, len(many), len(extra)


def _pair_around_edge(vertices: np.ndarray, faces: np.ndarray, directed: np.ndarray,
                      face_of: np.ndarray, members: np.ndarray) -> np.ndarray:
    """Pair the half-edges of a non-manifold edge so each pair bounds one solid wedge.

    Faces are sorted by the angle of their third vertex around the edge. A
    face wound along the edge's reference direction faces towards increasing
    angle, so the solid lies just before it; a face wound against it has the
    solid just after it. Each face wound against is glued to its successor.
    """
    a, b = directed[members[0]]
    axis = vertices[b] - vertices[a]
    axis /= np.linalg.norm(axis)
    ref = None
    angles, signs = [], []
    for h in members:
        face = faces[face_of[h]]
        third = face[(face != a) & (face != b)][0]
        radial = vertices[third] - vertices[a]
        radial -= axis * float(radial @ axis)
        if ref is None:
            ref = radial / (np.linalg.norm(radial) or 1.0)
        angles.append(np.arctan2(float(np.cross(ref, radial) @ axis), float(ref @ radial)))
        signs.append(1 if directed[h, 0] == a else -1)
    sorted_idx = np.argsort(angles)
    ring = members[sorted_idx]
    ring_signs = np.asarray(signs)[sorted_idx]
    k = len(ring)
    out: list[tuple[int, int]] = []
    alternating = all(ring_signs[i] != ring_signs[(i + 1) % k] for i in range(k))
    if alternating:
        for i in range(k):
            if ring_signs[i] == -1:
                out.append((int(ring[i]), int(ring[(i + 1) % k])))
    else:  # inconsistent winding around the edge: pair neighbours, orient later
        out = [(int(ring[i]), int(ring[i + 1])) for i in range(0, k - 1, 2)]
    return np.asarray(out, dtype=np.int64).reshape(-1, 2)


def _boundary_loops(faces: np.ndarray) -> list[list[int]]:
    """Directed boundary loops as lists of vertices, following the faces' winding."""
    directed = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    undirected = np.sort(directed, axis=1)
    _, inv, counts = _unique_rows(undirected, return_inverse=True, return_counts=True)
    boundary = directed[counts[inv.reshape(-1)] == 1]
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


def _face_components(faces: np.ndarray) -> tuple[int, np.ndarray]:
    """Connected pieces of faces that share an edge."""
    n = len(faces)
    directed = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    undirected = np.sort(directed, axis=1)
    face_of = np.tile(np.arange(n), 3)
    order = np.lexsort((undirected[:, 1], undirected[:, 0]))
    su = undirected[order]
    same = (su[1:] == su[:-1]).all(axis=1)
    r, c = face_of[order[:-1][same]], face_of[order[1:][same]]
    graph = coo_matrix((np.ones(len(r)), (r, c)), shape=(n, n))
    count, labels = connected_components(graph, directed=False)
    return int(count), labels


def _orient(vertices: np.ndarray, faces: np.ndarray,
            path: str | Path | None) -> tuple[np.ndarray, int]:
    """Consistent, outward winding per piece. Returns (faces, number flipped)."""
    original = faces.copy()
    n = len(faces)
    directed = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    undirected = np.sort(directed, axis=1)
    face_of = np.tile(np.arange(n), 3)
    order = np.lexsort((undirected[:, 1], undirected[:, 0]))
    su = undirected[order]
    same = (su[1:] == su[:-1]).all(axis=1)
    h1, h2 = order[:-1][same], order[1:][same]
    f1, f2 = face_of[h1], face_of[h2]
    # Two faces agree when they run along their shared edge in opposite directions.
    agree = directed[h1, 0] != directed[h2, 0]
    # Doubled graph: node f is "face f as is", node n + f is "face f flipped".
    # Agreeing neighbours link as-is to as-is; disagreeing ones link as-is to
    # flipped. A face linked to its own flipped self is on a Moebius strip.
    rows = np.concatenate([np.where(agree, f1, f1), np.where(agree, f1 + n, f1 + n)])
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
    count, labels = _face_components(faces)
    volumes = np.array([_signed_volume(vertices, faces[labels == k]) for k in range(count)])
    depth = np.zeros(count, dtype=int)
    if count > 1:
        depth = _nesting_depth(vertices, faces, labels, count)
    faces = faces.copy()
    for k in range(count):
        want_positive = depth[k] % 2 == 0
        if (volumes[k] > 0) != want_positive and volumes[k] != 0:
            sel = labels == k
            faces[sel] = faces[sel][:, ::-1]
    return faces


def _nesting_depth(vertices: np.ndarray, faces: np.ndarray, labels: np.ndarray,
                   count: int) -> np.ndarray:
    """How many other pieces contain each piece (tested at one of its vertices)."""
    import open3d as o3d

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
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(vertices.astype(np.float32), piece.astype(np.uint32))
        inside = scene.compute_occupancy(o3d.core.Tensor(probes)).numpy() > 0.5
        inside[k] = False
        depth += inside.astype(int)
    return depth


def _drop_empty_pieces(vertices: np.ndarray, faces: np.ndarray,
                       diagonal: float) -> tuple[np.ndarray, np.ndarray, int]:
    """Remove closed pieces that enclose (almost) nothing, e.g. a filled flat sheet."""
    count, labels = _face_components(faces)
    threshold = MIN_PIECE_VOLUME_REL * diagonal**3
    keep = np.ones(len(faces), dtype=bool)
    dropped = 0
    for k in range(count):
        sel = labels == k
        if abs(_signed_volume(vertices, faces[sel])) <= threshold:
            keep[sel] = False
            dropped += 1
    faces = faces[keep]
    used = _used(faces, len(vertices))
    remap = np.full(len(vertices), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    return vertices[used], remap[faces], dropped


def _signed_volume(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Signed enclosed volume by the divergence theorem (positive when outward)."""
    if len(faces) == 0:
        return 0.0
    a, b, c = vertices[faces[:, 0]], vertices[faces[:, 1]], vertices[faces[:, 2]]
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def _unique_rows(rows: np.ndarray, **kwargs: bool) -> Any:
    """``np.unique(rows, axis=0, ...)`` for small non-negative int rows, via one int64 key.

    Row-wise unique sorts a structured view and is several times slower; the
    returned first element is the keys, not the rows (callers only use the rest).
    """
    rows = np.asarray(rows, dtype=np.int64)
    base = int(rows.max(initial=0)) + 1
    if base ** rows.shape[1] >= 2**62:
        return np.unique(rows, axis=0, **kwargs)
    key = np.zeros(len(rows), dtype=np.int64)
    for column in range(rows.shape[1]):
        key = key * base + rows[:, column]
    return np.unique(key, **kwargs)


def _used(faces: np.ndarray, n_vertices: int) -> np.ndarray:
    """Sorted indices of the vertices that some face uses."""
    return np.flatnonzero(np.bincount(faces.reshape(-1), minlength=n_vertices))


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
    used = _used(faces, len(vertices))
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
    count, labels = _face_components(faces)
    depth = _nesting_depth(np.asarray(mesh.vertices, dtype=np.float64), faces, labels, count) \
        if count > 1 else np.zeros(1, dtype=int)
    inner = int((depth > 0).sum())
    return count - inner, inner


def _real_shells(vertices: np.ndarray, faces: np.ndarray, like: trimesh.Trimesh | None,
                 min_volume_rel: float) -> tuple[np.ndarray, np.ndarray, int] | None:
    """Labels per face, the shell labels to keep and the shell count; None to keep all."""
    if len(faces) == 0:
        return None
    count, labels = _face_components(faces)
    if count == 1:
        return None
    volumes = np.abs([_signed_volume(vertices, faces[labels == k]) for k in range(count)])
    depth = _nesting_depth(vertices, faces, labels, count)
    outer_wanted, inner_wanted = shell_counts(like) if like is not None else (count, 0)
    big = volumes >= min_volume_rel * volumes.max()
    kept: list[int] = []
    for nested, wanted in ((False, outer_wanted), (True, inner_wanted)):
        candidates = [k for k in np.argsort(-volumes) if big[k] and (depth[k] > 0) == nested]
        kept += [int(k) for k in candidates[:max(wanted, 1 if not nested else 0)]]
    if len(kept) == count:
        return None
    return labels, np.array(sorted(kept)), count
