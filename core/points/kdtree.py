"""Nearest-neighbour queries for the registration path, on Open3D's kd-tree.

Registration runs in a short-lived process (``station register``) where
start-up is a large share of the wall time: Open3D is loaded anyway, while
``scipy.spatial`` would add 0.2-0.35 s of imports for the same exact
nearest neighbours. :class:`KDTree` answers the two queries ICP, the
polish and the scale estimates make, with ``scipy.spatial.cKDTree``'s
conventions (a missing neighbour has distance ``inf`` and index ``n``), so
the numerical code reads the same either way.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    import open3d as o3d  # imported where used: see the module docstring


class KDTree:
    """Exact k-nearest-neighbour search over a fixed set of points.

    Parameters
    ----------
    points : (n, 3) float
        The points searched; kept as :attr:`data` (float64).

    Notes
    -----
    Queries run on all cores (Open3D's nanoflann index, parallel over the
    query points).
    """

    def __init__(self, points: np.ndarray) -> None:
        import open3d as o3d

        self.data = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
        self._search = o3d.core.nns.NearestNeighborSearch(_tensor(self.data))
        if len(self.data) and not self._search.knn_index():
            raise RuntimeError(f"could not build a kd-tree over {len(self.data)} points")

    def __len__(self) -> int:
        return len(self.data)

    def query(self, points: np.ndarray, k: int = 1,
              distance_upper_bound: float = np.inf) -> tuple[np.ndarray, np.ndarray]:
        """The ``k`` nearest points of the tree to each query point.

        Parameters
        ----------
        points : (m, 3) float
        k : int
            Neighbours per query point, nearest first.
        distance_upper_bound : float
            Neighbours farther than this are reported missing.

        Returns
        -------
        distances : (m,) float64 for ``k == 1``, else (m, k)
            Euclidean distances; ``inf`` where missing.
        indices : (m,) int64 for ``k == 1``, else (m, k)
            Indices into :attr:`data`; ``len(self)`` where missing.
        """
        query = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
        n, m = len(self.data), len(query)
        k_found = min(int(k), n)
        distances = np.full((m, int(k)), np.inf)
        indices = np.full((m, int(k)), n, dtype=np.int64)
        if m and k_found:
            found, squared = self._search.knn_search(_tensor(query), k_found)
            distances[:, :k_found] = np.sqrt(squared.numpy())
            indices[:, :k_found] = found.numpy()
            far = distances > distance_upper_bound
            distances[far], indices[far] = np.inf, n
        if k == 1:
            return distances[:, 0], indices[:, 0]
        return distances, indices


def _tensor(points: np.ndarray) -> o3d.core.Tensor:
    """``(n, 3)`` float64 points copied into an Open3D CPU tensor.

    Open3D's stubs list ``dtype`` and ``device`` without the defaults they
    have at run time (the array's dtype, the CPU): both are passed.
    """
    import open3d as o3d

    return o3d.core.Tensor(points, o3d.core.float64, o3d.core.Device("CPU:0"))
