"""Signed distances from scan points to a triangle mesh, for change detection.

Negative inside the old surface (material removed), positive outside
(added). Open3D's ``RaycastingScene`` finds the closest points; the sign
comes from ray-parity occupancy on a watertight mesh and from the face
normal otherwise. A point whose closest surface point lies on an open
border of the mesh, off to the side, is beyond what the model covers:
no data. Raw distances are then smoothed by the median over each point's
neighbourhood on the scan, so that noise averages out as it does in the
scan-to-scan comparison.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from scipy.spatial import cKDTree

from core.changes.m3c2 import masked_median
from core.mesh.edges import row_groups
from core.mesh.raycast import raycasting_scene, tensor

if TYPE_CHECKING:
    import trimesh  # a scan-to-scan diff never loads it (~0.9 s of imports)

logger = logging.getLogger(__name__)

#: Scan neighbours whose normals differ by more than this are another
#: surface (the other side of an edge) and are not averaged with.
SMOOTH_ANGLE_DEG = 60.0


class MeshDistance:
    """A mesh prepared for repeated closest-point queries.

    Parameters
    ----------
    mesh : trimesh.Trimesh
        Faces oriented outward.
    """

    def __init__(self, mesh: trimesh.Trimesh) -> None:
        self.mesh = mesh
        self.vertices = np.asarray(mesh.vertices, dtype=np.float64)
        self.faces = np.asarray(mesh.faces, dtype=np.int64)
        self.face_normals = np.asarray(mesh.face_normals, dtype=np.float64)
        self.watertight = bool(mesh.is_watertight)
        self.scene = raycasting_scene(self.vertices, self.faces)
        # Faces with an edge used once lie on an open border. (Grouped by one
        # int64 key per edge: row-wise np.unique took 1.5 s on 400k faces.)
        edges = np.sort(self.faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
        group, counts = row_groups(edges)
        border_edge = counts[group] == 1
        self.border_face = border_edge.reshape(-1, 3).any(axis=1)

    def signed(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Signed distance, closest face and a "beyond the border" mask.

        Parameters
        ----------
        points : (n, 3) float

        Returns
        -------
        distance : (n,) float64
        face : (n,) int64
        beyond_border : (n,) bool
        """
        query = tensor(points)
        ans = self.scene.compute_closest_points(query)
        closest = ans["points"].numpy().astype(np.float64)
        face = ans["primitive_ids"].numpy().astype(np.int64)
        offset = points - closest
        length = np.linalg.norm(offset, axis=1)
        along = np.einsum("ij,ij->i", offset, self.face_normals[face])
        if self.watertight:
            # Parity of ray crossings is right at edges and corners, where a
            # single face normal can give the wrong side.
            inside = self.scene.compute_occupancy(query, nsamples=3).numpy() > 0.5
            sign = np.where(inside, -1.0, 1.0)
            beyond = np.zeros(len(points), dtype=bool)
        else:
            sign = np.where(along < 0, -1.0, 1.0)
            lateral = np.sqrt(np.maximum(length**2 - along**2, 0.0))
            beyond = self.border_face[face] & (lateral > 0.5 * length)
        return sign * length, face, beyond

    def column(self, points: np.ndarray, axis: np.ndarray, sign: float) -> np.ndarray:
        """How much farther the first face along ``sign * axis`` is than the closest face.

        Parameters
        ----------
        points : (n, 3) float
        axis : (3,) float
            Unit direction.
        sign : float
            +1 or -1.

        Returns
        -------
        excess : (n,) float64
            Ray length to the first hit minus the closest distance (>= 0);
            NaN where the ray leaves the mesh without a hit, 0 for points on
            the wrong side (``sign`` +1 expects them inside, -1 outside).
        """
        direction = np.broadcast_to(float(sign) * np.asarray(axis, dtype=np.float64), (len(points), 3))
        rays = np.hstack([np.asarray(points, dtype=np.float64), direction]).astype(np.float32)
        hit = self.scene.cast_rays(tensor(rays))["t_hit"].numpy().astype(np.float64)
        signed = self.signed(np.asarray(points, dtype=np.float64))[0]
        excess = np.where(np.isfinite(hit), hit - np.abs(signed), np.nan)
        # A noisy point on the other side of the old surface than its
        # region's sign (inside for added, outside for removed) sends its ray
        # through the part or off into space: its excess is not its column's.
        return np.where(signed * float(sign) < 0, excess, 0.0)


@dataclass(frozen=True)
class ScanNeighbours:
    """Each scan point's same-facing neighbours within the averaging radius.

    Distances and angles within the scan do not change when it moves
    rigidly, so these are found once and serve every pose it is measured
    in. Held in row chunks: ``rows`` a slice of the scan, ``index`` (m, w)
    neighbour indices (any where ``use`` is false), ``use`` (m, w) bool.
    """

    chunks: tuple[tuple[slice, np.ndarray, np.ndarray], ...]


def scan_neighbours(points: np.ndarray, normals: np.ndarray, tree: cKDTree, radius: float,
                    expected_count: int, chunk: int = 20_000) -> ScanNeighbours:
    """The neighbours :func:`mesh_distances` takes its medians over.

    Parameters
    ----------
    points, normals : (n, 3) float
        The scan in any frame, outward unit normals.
    tree : cKDTree
        Over ``points``.
    radius : float
        Neighbourhood radius of the median.
    expected_count : int
        About how many points lie within ``radius``.
    """
    n = len(points)
    cos_min = float(np.cos(np.radians(SMOOTH_ANGLE_DEG)))
    k = int(min(max(4 * expected_count, 16), n))
    chunks = []
    for start in range(0, n, chunk):
        rows = slice(start, min(n, start + chunk))
        dist, nbr = tree.query(points[rows], k=k, distance_upper_bound=radius, workers=-1)
        valid = np.isfinite(dist)
        # Missing neighbours sort last: columns no row fills are dropped.
        width = max(int(valid.sum(axis=1).max(initial=0)), 1)
        valid, nbr = valid[:, :width], nbr[:, :width]
        safe = np.where(valid, nbr, 0).astype(np.int32 if n < 2**31 else np.int64)
        same_side = np.einsum("mkj,mj->mk", normals[safe], normals[rows]) > cos_min
        chunks.append((rows, safe, valid & same_side))
    return ScanNeighbours(tuple(chunks))


def mesh_distances(query: MeshDistance, points: np.ndarray, normals: np.ndarray, tree: cKDTree,
                   radius: float, expected_count: int, neighbours: ScanNeighbours | None = None,
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Smoothed signed scan-to-mesh distances.

    Parameters
    ----------
    query : MeshDistance
    points, normals : (n, 3) float
        Scan in the mesh's frame, outward unit normals.
    tree : cKDTree
        Over ``points``.
    radius : float
        Neighbourhood radius of the median.
    expected_count : int
        About how many points lie within ``radius``.
    neighbours : ScanNeighbours, optional
        :func:`scan_neighbours` of this scan with this radius, in any pose;
        found from ``tree`` when not given.

    Returns
    -------
    distance : (n,) float64
        NaN beyond the mesh's borders.
    n_reference : (n,) float64
        Infinite: the model is exact, it adds no noise.
    n_scan : (n,) int64
        Scan points in each median.
    reference_normals : (n, 3) float64
        Normal of the closest face.
    spread : (n,) float64
        Robust standard deviation (1.4826 MAD) of the raw distances in each
        median: the scan's local roughness.
    """
    raw, face, beyond = query.signed(points)
    raw = np.where(beyond, np.nan, raw)
    if neighbours is None:
        neighbours = scan_neighbours(points, normals, tree, radius, expected_count)
    smooth, count, spread = _neighbourhood_median(raw, neighbours)
    smooth[beyond] = np.nan
    return smooth, np.full(len(points), np.inf), count, query.face_normals[face], spread


def _neighbourhood_median(values: np.ndarray, neighbours: ScanNeighbours,
                          ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Median of ``values`` over each point's same-facing neighbours.

    Returns the median, the count of values it took (at least 1) and their
    robust spread (1.4826 MAD, 0 where none), each (n,).
    """
    n = len(values)
    out = np.full(n, np.nan)
    count = np.zeros(n, dtype=np.int64)
    spread = np.zeros(n)
    for rows, safe, same in neighbours.chunks:
        vals = values[safe]
        use = same & ~np.isnan(vals)
        filled = use.any(axis=1)
        block = masked_median(vals, use)
        mad = 1.4826 * masked_median(np.abs(vals - block[:, None]), use & filled[:, None])
        out[rows] = block
        spread[rows] = np.nan_to_num(mad)
        count[rows] = use.sum(axis=1)
    return out, np.maximum(count, 1), spread
