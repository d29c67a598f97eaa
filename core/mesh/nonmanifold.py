"""Non-manifold edges and vertices split, so two solids touching at an edge or a vertex become two manifold pieces.

Where more than two faces meet at an edge, faces are paired around the edge
so that each pair bounds the same solid wedge; then every vertex is
duplicated once per fan of faces that is connected through its edges, as
manifold3d expects.
"""

from __future__ import annotations

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from core.mesh.edges import HalfEdges


def split_non_manifold(vertices: np.ndarray,
                       faces: np.ndarray) -> tuple[np.ndarray, np.ndarray, int, int]:
    """Give every fan of faces its own vertex copy.

    Parameters
    ----------
    vertices : (v, 3) float
    faces : (f, 3) int

    Returns
    -------
    vertices : (v', 3) float64
        ``vertices`` followed by the extra copies.
    faces : (f, 3) int64
    edges : int
        Non-manifold edges (more than two faces) that were paired up.
    split : int
        Vertex copies added.
    """
    n_faces = len(faces)
    half = HalfEdges.of(faces)
    directed, face_of, counts, order = half.directed, half.face, half.counts, half.order
    corner_a = np.concatenate([np.zeros(n_faces, int), np.ones(n_faces, int), np.full(n_faces, 2)])
    corner_b = (corner_a + 1) % 3
    starts = half.starts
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

