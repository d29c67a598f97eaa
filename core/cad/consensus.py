"""Which faces moved, and the pose, decided together.

Registration aligns the scan to the majority of the surface; when the face
that changed is itself a large share of what the scanner saw (a big face
built up while the part stood on its bottom), the majority can be wrong and
the change shows up on the *other* faces. Here each hypothesis "these faces
moved by their own offsets, every other face stayed" is fitted as a rigid
motion plus one offset per moved face, by Gauss-Newton on the exact
point-to-surface distances with a Tukey kernel shrunk in stages (wide
first, so the other basin can be reached); the hypothesis with the least
robust cost plus a penalty per moved face wins, greedily from none.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np

from core.cad.faces import ANALYTIC, FaceInfo, signed_surface_distance

logger = logging.getLogger(__name__)

#: Tukey kernel widths in noise standard deviations: stages from wide to final.
KERNEL_STAGES_SIGMAS = (16.0, 8.0, 4.685)
ITERATIONS_PER_STAGE = 6
#: A moved face must explain at least this many points' worth of cost.
PENALTY_POINTS = 30
MAX_MOVED_FACES = 4
MAX_POINTS = 6_000
MAX_CANDIDATES = 40


@dataclass(frozen=True)
class Consensus:
    """The winning hypothesis.

    Attributes
    ----------
    transform : (4, 4) float64
        Correction to apply to the points (model frame → model frame).
    moved : dict of int to float
        Face id → offset (mm) of the faces this hypothesis moves.
    cost : float
        Robust cost plus penalties.
    tried : int
        Hypotheses fitted.
    """

    transform: np.ndarray
    moved: dict[int, float]
    cost: float
    tried: int


def surface_gradient(info: FaceInfo, points: np.ndarray) -> np.ndarray:
    """(n, 3) gradient of :func:`signed_surface_distance` (the outward unit normal)."""
    p = info.params
    if info.kind == "plane":
        return np.broadcast_to(np.asarray(p["normal"]), points.shape).copy()
    if info.kind == "sphere":
        rel = points - np.asarray(p["center"])
        return info.sign * rel / np.maximum(np.linalg.norm(rel, axis=1, keepdims=True), 1e-12)
    axis = np.asarray(p["axis_direction"])
    rel = points - np.asarray(p["axis_point"])
    radial = rel - (rel @ axis)[:, None] * axis
    radial /= np.maximum(np.linalg.norm(radial, axis=1, keepdims=True), 1e-12)
    if info.kind == "cylinder":
        return info.sign * radial
    alpha = math.radians(p["half_angle_deg"])
    return info.sign * (math.cos(alpha) * radial - math.sin(alpha) * axis)


def _analytic_distance(info: FaceInfo, points: np.ndarray) -> np.ndarray:
    """:func:`signed_surface_distance` of a face the fit keeps (only analytic faces' points are)."""
    distance = signed_surface_distance(info, points)
    if distance is None:
        raise ValueError(f"face {info.face_id} ({info.kind}) has no analytic distance")
    return distance


def find_consensus(points: np.ndarray, face_id: np.ndarray, infos: list[FaceInfo], *,
                   sigma: float, seed: int = 0, candidates: list[int] | None = None) -> Consensus:
    """Fit the pose correction and the set of moved faces (see the module docstring).

    Parameters
    ----------
    points : (n, 3) float64
        Scan points in the model frame (mm), already roughly aligned.
    face_id : (n,) int64
        Their faces (−1 for none, ignored).
    infos : list of FaceInfo
    sigma : float
        Scan noise standard deviation (mm).
    candidates : list of int, optional
        Faces that may have moved (default: every face with enough points).

    Notes
    -----
    Longer than the house's ~80 lines on purpose: the residuals and the
    Gauss-Newton fit are closures over the one point subset and its face
    groups, which every hypothesis of the greedy search reuses.
    """
    rng = np.random.default_rng(seed)
    usable = np.flatnonzero(np.isin(face_id, [i.face_id for i in infos if i.kind in ANALYTIC]))
    if len(usable) > MAX_POINTS:
        usable = np.sort(rng.choice(usable, MAX_POINTS, replace=False))
    pts, fid = points[usable], face_id[usable]
    centre = pts.mean(axis=0) if len(pts) else np.zeros(3)
    counts = {i.face_id: int((fid == i.face_id).sum()) for i in infos}
    # Faces with too few points to carry weight are left out of the fit.
    kept_faces = [f for f, n in counts.items() if n >= PENALTY_POINTS]
    inside = np.isin(fid, kept_faces)
    pts, fid = pts[inside], fid[inside]
    groups = {f: np.flatnonzero(fid == f) for f in kept_faces}
    by_id = {i.face_id: i for i in infos}
    c_final = KERNEL_STAGES_SIGMAS[-1] * sigma
    penalty = PENALTY_POINTS * c_final**2 / 6.0
    pool = groups if candidates is None else [f for f in candidates if f in groups]
    candidates = sorted(pool, key=lambda f: -len(groups[f]))[:MAX_CANDIDATES]

    owner = np.full(len(pts), -1, dtype=np.int64)
    for f, g in groups.items():
        owner[g] = f

    def residuals(cur: np.ndarray, offsets: dict[int, float]) -> tuple[np.ndarray, np.ndarray]:
        r = np.zeros(len(cur))
        grad = np.zeros_like(cur)
        for f, g in groups.items():
            r[g] = _analytic_distance(by_id[f], cur[g]) - offsets.get(f, 0.0)
            grad[g] = surface_gradient(by_id[f], cur[g])
        return r, grad

    def fit(moved: tuple[int, ...]) -> tuple[float, np.ndarray, dict[int, float]]:
        transform = np.eye(4)
        offsets = {f: float(np.median(_analytic_distance(by_id[f], pts[groups[f]]))) for f in moved}
        jac = np.zeros((len(pts), 6 + len(moved)))
        for j, f in enumerate(moved):
            jac[owner == f, 6 + j] = -1.0
        for k_sigma in KERNEL_STAGES_SIGMAS:
            c = k_sigma * sigma
            for _ in range(ITERATIONS_PER_STAGE):
                cur = pts @ transform[:3, :3].T + transform[:3, 3]
                r, grad = residuals(cur, offsets)
                jac[:, :3] = np.cross(cur - centre, grad)
                jac[:, 3:6] = grad
                w = np.where(np.abs(r) < c, (1.0 - (r / c) ** 2) ** 2, 0.0)
                jtj = jac.T @ (w[:, None] * jac)
                jtj += np.eye(len(jtj)) * (1e-9 * np.trace(jtj) + 1e-12)
                step = np.linalg.solve(jtj, -(jac.T @ (w * r)))
                transform = _small_motion(step[:3], step[3:6], centre) @ transform
                for j, f in enumerate(moved):
                    offsets[f] += float(step[6 + j])
                if np.linalg.norm(step) < 1e-7:
                    break
        cur = pts @ transform[:3, :3].T + transform[:3, 3]
        r, _ = residuals(cur, offsets)
        return float(np.sum(_tukey(r, c_final))) + penalty * len(moved), transform, offsets

    best_cost, best_t, best_off = fit(())
    chosen: tuple[int, ...] = ()
    tried = 1
    while len(chosen) < MAX_MOVED_FACES:
        round_best = None
        for f in candidates:
            if f in chosen:
                continue
            trial = (*chosen, f)
            cost, t, off = fit(trial)
            tried += 1
            if cost < best_cost and (round_best is None or cost < round_best[0]):
                round_best = (cost, t, off, trial)
        if round_best is None:
            break
        best_cost, best_t, best_off, chosen = round_best
    logger.debug("consensus: moved %s, cost %.4g after %d hypotheses", best_off, best_cost, tried)
    return Consensus(transform=best_t, moved=best_off, cost=best_cost, tried=tried)


def _tukey(r: np.ndarray, c: float) -> np.ndarray:
    inside = np.abs(r) < c
    return np.where(inside, c**2 / 6.0 * (1.0 - (1.0 - np.minimum((r / c) ** 2, 1.0)) ** 3), c**2 / 6.0)


def _small_motion(omega: np.ndarray, t: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """Rotation by ``omega`` (axis-angle, rad) about ``centre``, then translation ``t``."""
    angle = float(np.linalg.norm(omega))
    if angle < 1e-15:
        rot = np.eye(3)
    else:
        k = omega / angle
        kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
        rot = np.eye(3) + math.sin(angle) * kx + (1 - math.cos(angle)) * (kx @ kx)
    out = np.eye(4)
    out[:3, :3] = rot
    out[:3, 3] = centre - rot @ centre + t
    return out
