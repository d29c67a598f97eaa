"""Edge adjacency of a triangle mesh, computed in one place, and the facts built on it.

:class:`HalfEdges` holds every face's three directed edges and the undirected
edge each belongs to; the checks, the repair steps and the shell functions all
read a mesh's topology from it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components


@dataclass(frozen=True)
class HalfEdges:
    """The half-edges of ``f`` triangles and the undirected edges they glue into.

    Half-edge ``h`` is side ``h // f`` (0: vertex 0 to 1, 1: 1 to 2, 2: 2 to 0)
    of face ``h % f``.

    Attributes
    ----------
    directed : (3f, 2) int64
        From and to vertex of each half-edge, in the face's winding.
    face : (3f,) int64
        The face of each half-edge.
    edge : (3f,) int64
        The undirected edge of each half-edge; edges are numbered in the
        order of their sorted vertex pairs.
    counts : (e,) int64
        Half-edges on each edge: 2 on a closed manifold surface, 1 on a
        border, more where faces fan around one edge.
    order : (3f,) int64
        Half-edges sorted by edge (stable: by index within an edge).
    """

    directed: np.ndarray
    face: np.ndarray
    edge: np.ndarray
    counts: np.ndarray
    order: np.ndarray

    @classmethod
    def of(cls, faces: np.ndarray) -> HalfEdges:
        """The half-edges of ``faces`` (f, 3) int."""
        faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
        directed = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
        edge, counts = row_groups(np.sort(directed, axis=1))
        return cls(directed=directed, face=np.tile(np.arange(len(faces)), 3), edge=edge,
                   counts=counts, order=np.argsort(edge, kind="stable"))

    @property
    def starts(self) -> np.ndarray:
        """(e + 1,) int64: edge ``e``'s half-edges are ``order[starts[e]:starts[e + 1]]``."""
        return np.concatenate([[0], np.cumsum(self.counts)])

    def neighbours(self) -> tuple[np.ndarray, np.ndarray]:
        """``(h1, h2)``: each half-edge and the next one on the same edge (a chain per edge)."""
        same = self.edge[self.order[1:]] == self.edge[self.order[:-1]]
        return self.order[:-1][same], self.order[1:][same]

    def components(self) -> tuple[int, np.ndarray]:
        """Connected pieces of faces that share an edge: ``(count, (f,) label)``."""
        n = len(self.face) // 3
        h1, h2 = self.neighbours()
        graph = coo_matrix((np.ones(len(h1)), (self.face[h1], self.face[h2])), shape=(n, n))
        count, labels = connected_components(graph, directed=False)
        return int(count), labels


def row_groups(rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Which group of equal rows each row is in, and the groups' sizes.

    ``np.unique(rows, axis=0, return_inverse=True, return_counts=True)``
    without the unique rows themselves; for small non-negative int rows via
    one int64 key (row-wise unique sorts a structured view and is several
    times slower). Groups are numbered in the rows' lexicographic order.

    Parameters
    ----------
    rows : (n, k) int

    Returns
    -------
    group : (n,) int64
    counts : (g,) int64
    """
    rows = np.asarray(rows, dtype=np.int64)
    base = int(rows.max(initial=0)) + 1
    if base ** rows.shape[1] >= 2**62:
        _, group, counts = np.unique(rows, axis=0, return_inverse=True, return_counts=True)
    else:
        key = np.zeros(len(rows), dtype=np.int64)
        for column in range(rows.shape[1]):
            key = key * base + rows[:, column]
        _, group, counts = np.unique(key, return_inverse=True, return_counts=True)
    return np.asarray(group, dtype=np.int64).reshape(-1), np.asarray(counts, dtype=np.int64)


def used_vertices(faces: np.ndarray, n_vertices: int) -> np.ndarray:
    """Sorted indices of the vertices that some face uses."""
    return np.flatnonzero(np.bincount(faces.reshape(-1), minlength=n_vertices))


def signed_volume(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Signed enclosed volume by the divergence theorem (positive when outward)."""
    if len(faces) == 0:
        return 0.0
    a, b, c = vertices[faces[:, 0]], vertices[faces[:, 1]], vertices[faces[:, 2]]
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def face_components(faces: np.ndarray) -> tuple[int, np.ndarray]:
    """Connected pieces of faces that share an edge: ``(count, (f,) label)``."""
    return HalfEdges.of(faces).components()
