"""Random points on a B-rep (the paper's Algorithm 1).

For each face: its share of the points from its area; random (u, v) in the
face's parameter box; the surface point there, kept only when it lies inside
the face's trim boundary (OCP's 2-D face classifier), until the face has its
share. A (u, v) box maps to space unevenly (a sphere's poles, a cone's apex),
so candidates are also kept with probability |dS/du × dS/dv| / max: the
accepted points are uniform in space, not in (u, v).
"""

from __future__ import annotations

import logging
from typing import Any

import numpy as np

from core.cad.faces import face_area_mm2, face_list
from core.errors import InputError
from core.points.sampling import SurfaceSample, check_sample_memory

logger = logging.getLogger(__name__)

#: Candidates drawn per round for one face, and the cap on rounds before a
#: face whose trim leaves almost none of its (u, v) box is given up as sampled.
BATCH = 512
MAX_ROUNDS = 400


def sample_brep(shape: Any, *, density: float | None = None, count: int | None = None,
                seed: int = 0) -> SurfaceSample:
    """Area-weighted uniform random points on the trimmed faces of a B-rep.

    Parameters
    ----------
    shape : OCP TopoDS_Shape
    density : float, optional
        Points per mm².
    count : int, optional
        Total number of points. Give exactly one of ``density`` and ``count``.
    seed : int
        Same seed, same shape: same points.

    Returns
    -------
    SurfaceSample
    """
    if (density is None) == (count is None):
        raise ValueError("give exactly one of density and count")
    faces = face_list(shape)
    if not faces:
        raise ValueError("shape has no faces")
    areas = np.array([face_area_mm2(f) for f in faces])
    total = float(areas.sum())
    if not total > 0:
        raise InputError("shape has zero surface area")
    if density is not None:
        if not density > 0:
            raise ValueError(f"density must be positive, got {density}")
        count = max(1, round(density * total))
    assert count is not None
    if count <= 0:
        raise ValueError(f"count must be positive, got {count}")
    check_sample_memory(count)
    shares = _apportion(areas, count)
    rng = np.random.default_rng(seed)
    points, normals, owners = [], [], []
    for face_id, (face, share) in enumerate(zip(faces, shares, strict=True)):
        if share == 0:
            continue
        p, n = sample_face(face, int(share), rng)
        points.append(p)
        normals.append(n)
        owners.append(np.full(len(p), face_id, dtype=np.int64))
    return SurfaceSample(points=np.vstack(points), normals=np.vstack(normals), face_index=np.concatenate(owners))


def sample_face(face: Any, count: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """``count`` uniform random points inside one trimmed face.

    Returns
    -------
    points : (k, 3) float64
    normals : (k, 3) float64, outward
        ``k == count`` unless the face's trim keeps almost nothing of its
        (u, v) box (then a warning is logged and fewer are returned).
    """
    from OCP.BRepAdaptor import BRepAdaptor_Surface
    from OCP.BRepTools import BRepTools
    from OCP.gp import gp_Pnt, gp_Pnt2d, gp_Vec
    from OCP.IntTools import IntTools_FClass2d
    from OCP.TopAbs import TopAbs_IN, TopAbs_ON, TopAbs_REVERSED

    surf = BRepAdaptor_Surface(face)
    umin, umax, vmin, vmax = BRepTools.UVBounds_s(face)
    classifier = IntTools_FClass2d(face, 1e-9)
    flip = -1.0 if face.Orientation() == TopAbs_REVERSED else 1.0
    p, du, dv = gp_Pnt(), gp_Vec(), gp_Vec()

    def evaluate(u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        xyz = np.empty((len(u), 3))
        cross = np.empty((len(u), 3))
        for i in range(len(u)):
            surf.D1(float(u[i]), float(v[i]), p, du, dv)
            xyz[i] = (p.X(), p.Y(), p.Z())
            cross[i] = (du.Y() * dv.Z() - du.Z() * dv.Y(), du.Z() * dv.X() - du.X() * dv.Z(),
                        du.X() * dv.Y() - du.Y() * dv.X())
        return xyz, cross

    # The Jacobian's maximum over the box, from a grid; raised later if a
    # candidate exceeds it (the bias from that is far below sampling noise).
    gu, gv = np.meshgrid(np.linspace(umin, umax, 17), np.linspace(vmin, vmax, 17))
    _, grid_cross = evaluate(gu.ravel(), gv.ravel())
    jac_max = float(np.linalg.norm(grid_cross, axis=1).max())
    kept_p: list[np.ndarray] = []
    kept_n: list[np.ndarray] = []
    have = 0
    for _ in range(MAX_ROUNDS):
        u = rng.uniform(umin, umax, BATCH)
        v = rng.uniform(vmin, vmax, BATCH)
        xyz, cross = evaluate(u, v)
        jac = np.linalg.norm(cross, axis=1)
        jac_max = max(jac_max, float(jac.max()))
        keep = (rng.random(BATCH) * jac_max < jac) & (jac > 0)
        for i in np.flatnonzero(keep):
            # Inside the trim boundary (holes in a face count as outside).
            if classifier.Perform(gp_Pnt2d(float(u[i]), float(v[i]))) not in (TopAbs_IN, TopAbs_ON):
                keep[i] = False
        if keep.any():
            kept_p.append(xyz[keep])
            kept_n.append(flip * cross[keep] / jac[keep, None])
            have += int(keep.sum())
        if have >= count:
            break
    else:
        logger.warning("face kept only %d of %d points after %d rounds (trim leaves little of its uv box)",
                       have, count, MAX_ROUNDS)
    if not kept_p:
        return np.zeros((0, 3)), np.zeros((0, 3))
    return np.vstack(kept_p)[:count], np.vstack(kept_n)[:count]


def _apportion(weights: np.ndarray, total: int) -> np.ndarray:
    """Integers proportional to ``weights`` summing to ``total`` (largest remainder)."""
    exact = weights / weights.sum() * total
    shares = np.floor(exact).astype(np.int64)
    remainder = total - int(shares.sum())
    if remainder > 0:
        shares[np.argsort(-(exact - shares), kind="stable")[:remainder]] += 1
    return shares
