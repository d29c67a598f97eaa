"""Aligning a scan onto a scan or a model from any pose (the paper's steps 2–3, done better).

The pipeline, with every distance derived from the data (the bunny is in
metres, the knight in millimetres):

1. Scales: ``size`` is the larger bounding diagonal, ``spacing`` the
   larger median nearest-neighbour gap, ``noise`` the larger plane-fit
   residual. Three voxel grids: coarse (``size / COARSE_DIVISIONS``),
   middle and fine (never finer than the spacing or a few noise widths).
2. Candidates on the coarse grid: the 24 PCA frame rotations (the
   paper's sign flips plus axis permutations) and a seeded FPFH + RANSAC
   pose (:mod:`core.candidates`).
3. Each candidate gets a short robust ICP on the coarse grid and a cheap
   score; only the best few *distinct* poses go on.
4. Those are refined coarse to fine with Tukey point-to-plane ICP whose
   correspondence distance shrinks stage by stage, so carved regions and
   areas only one cloud saw fall out as outliers (:mod:`core.icp`).
5. The best fine score wins; a different pose (rotation more than
   ``DISTINCT_DEG`` away) scoring within ``AMBIGUOUS_RATIO`` of it marks
   the result ambiguous (a symmetric part: ask the user).
6. The inlier distance widens to ``NOISE_SIGMAS`` robust sigmas of the
   winner's residuals (at most ``MAX_WIDEN`` times) when the scan is
   noisier than its plane-fit estimate said: noise as wide as the point
   spacing hides from neighbour fits, and would otherwise be cut off by
   the window and look like a misfit.
7. Too little overlap at the final inlier distance, or inlier residuals
   spread across the whole window (surfaces that cross rather than
   coincide), raise :class:`core.errors.RegistrationError`: a different
   object, say.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from core.candidates import Candidate, fpfh_candidate, pca_candidates
from core.errors import InputError, RegistrationError
from core.icp import (
    IcpStage,
    Level,
    PoseScore,
    grid,
    open3d_errors_only,
    residual_sigma,
    robust_icp,
    rotation_angle_deg,
    score_pose,
)
from core.normals import estimate_normals
from core.sampling import (
    bounding_diagonal,
    density_for_spacing,
    point_spacing,
    sample_mesh,
    surface_stats,
)
from core.types import Geometry, PointCloud

logger = logging.getLogger(__name__)

__all__ = ["MIN_POINTS", "Registration", "estimate_normals", "register", "register_geometry"]

# -- tolerances, all relative to the data's scale, in one place ---------------
#: Fewest points either cloud may have.
MIN_POINTS = 30
#: Coarse voxel = object size / this (a few hundred to a few thousand points).
COARSE_DIVISIONS = 40
#: Middle voxel = object size / this.
MIDDLE_DIVISIONS = 100
#: Fine voxel = object size / this, but never below the point spacing or
#: ``NOISE_VOXELS`` times the range noise.
FINE_DIVISIONS = 200
#: The fine voxel is at least this many times the measured range noise.
NOISE_VOXELS = 2.5
#: Final inlier distance, in fine voxels (a voxel grid's nearest neighbour
#: on a surface is up to ~0.7 voxel away even when aligned perfectly).
INLIER_VOXELS = 2.0
#: Most source points sent through ICP and scoring at each level (a
#: random subset; the target keeps all its points for correspondences).
#: The fine sample sets the final precision: 20k rather than 6k points
#: roughly halved the translation error on the simulated carved parts.
ICP_POINTS = {"coarse": 400, "middle": 2000, "fine": 20000}
#: How many distinct coarse poses are refined.
KEEP_CANDIDATES = 3
#: Poses whose rotations differ by less than this are the same pose.
DISTINCT_DEG = 5.0
#: A runner-up scoring at least this fraction of the best is a near tie.
AMBIGUOUS_RATIO = 0.9
#: Below this fraction of source points within the inlier distance the
#: alignment is refused.
MIN_FITNESS = 0.3
#: The final inlier distance is at least this many robust sigmas of the
#: residuals at the best pose. Plane fits over a few neighbours cannot see
#: noise as wide as the point spacing (the neighbours are picked inside it),
#: so a noisy scan measures quieter than it is; without this its own noise,
#: cut off by too narrow a window, would look like surfaces that cross.
NOISE_SIGMAS = 4.0
#: ...but it grows to at most this many times the grid-derived distance,
#: and the residuals are measured within that widest window.
MAX_WIDEN = 3.0
#: Above this fraction of the inlier distance, the inliers' point-to-plane
#: RMS residual says the surfaces only cross, not coincide (a different
#: object: residuals spread evenly over the window give ~0.45).
MAX_RMSE_FRACTION = 0.3


@dataclass(frozen=True)
class Registration:
    """The pose that lays SOURCE onto TARGET, and how far to trust it.

    Attributes
    ----------
    transform : (4, 4) float64
        Maps source coordinates into the target's frame.
    rmse : float
        Root mean square point-to-plane distance of inlier source points to the target
        (data units).
    fitness : float
        Fraction of (fine-grid) source points within ``inlier_distance``: the overlap.
    candidate : str
        Which initial alignment won (``"pca+x-y-z"``, ``"fpfh-ransac"``, ``"init"``).
    ambiguous : bool
        True when a different pose scored nearly as well.
    ambiguity : dict or None
        ``{"rotation_deg", "score_ratio", "candidate"}`` of the runner-up when ambiguous.
    alternatives : tuple of dict
        Refined poses, best first: ``{"candidate", "transform", "score", "fitness", "rmse",
        "rotation_deg"}`` (rotation relative to the winner).
    inlier_distance : float
        Distance (data units) within which a point counts as matched.
    voxel_size : float
        Fine voxel the final alignment ran on.
    seconds : float
        Wall time of :func:`register`.
    timings : dict of str to float
        Seconds spent in each step (grids, feature matching, ICP levels).
    """

    transform: np.ndarray
    rmse: float
    fitness: float
    candidate: str
    ambiguous: bool
    ambiguity: dict[str, Any] | None
    alternatives: tuple[dict[str, Any], ...] = field(default=())
    inlier_distance: float = 0.0
    voxel_size: float = 0.0
    seconds: float = 0.0
    timings: dict[str, float] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-ready fields."""
        return {
            "transform": np.asarray(self.transform).tolist(),
            "rmse": float(self.rmse),
            "fitness": float(self.fitness),
            "seconds": float(self.seconds),
            "candidate": self.candidate,
            "ambiguous": bool(self.ambiguous),
            "ambiguity": self.ambiguity,
            "inlier_distance": float(self.inlier_distance),
            "voxel_size": float(self.voxel_size),
            "timings": {k: float(v) for k, v in self.timings.items()},
            "alternatives": [
                {**alt, "transform": np.asarray(alt["transform"]).tolist()} for alt in self.alternatives],
        }


@dataclass(frozen=True)
class _Scales:
    size: float
    spacing: float
    noise: float
    coarse: float
    middle: float
    fine: float

    @property
    def inlier(self) -> float:
        return INLIER_VOXELS * self.fine


def register(source: PointCloud, target: PointCloud, *, seed: int = 0,
             exclude_source: np.ndarray | None = None,
             init: np.ndarray | None = None) -> Registration:
    """Align ``source`` onto ``target`` from any starting pose.

    Parameters
    ----------
    source, target : PointCloud
        ``(n, 3)`` and ``(m, 3)`` points in the same units; normals are used when present.
    seed : int
        Seeds RANSAC: same inputs and seed, same result.
    exclude_source : (n,) bool, optional
        Source points to leave out (a region known to have changed).
    init : (4, 4) float, optional
        A rough pose to refine; skips the global search.

    Returns
    -------
    Registration

    Raises
    ------
    InputError
        Too few points, non-finite coordinates, a bad mask or ``init``.
    RegistrationError
        No pose lays enough of the source onto the target.
    """
    started = time.perf_counter()
    # Open3D prints warnings (RANSAC's "too few correspondences") on stdout.
    with open3d_errors_only():
        return _register(source, target, seed, exclude_source, init, started)


def _register(source: PointCloud, target: PointCloud, seed: int, exclude_source: np.ndarray | None,
              init: np.ndarray | None, started: float) -> Registration:
    clock = _Clock(started)
    src_points, src_normals = _usable(source, exclude_source, "source")
    tgt_points, tgt_normals = _usable(target, None, "target")
    if init is not None:
        init = np.asarray(init, dtype=np.float64)
        if init.shape != (4, 4) or not np.isfinite(init).all():
            raise InputError(f"init must be a finite (4, 4) transform, got shape {init.shape}")
    scales = _scales(src_points, tgt_points)
    logger.debug("registration scales: %s", scales)
    clock.lap("scales")

    # The full clouds are binned once, on the fine grid; the coarser grids
    # are made from those centroids.
    src_grid = grid(src_points, src_normals, scales.fine)
    tgt_grid = grid(tgt_points, tgt_normals, scales.fine)
    clock.lap("binning")

    def level(name: str, voxel: float, *, source_normals: bool = False) -> tuple[Level, Level]:
        limit, gridded = ICP_POINTS[name], name == "fine"
        return (Level.of(*src_grid, voxel, limit=limit, seed=seed, need_normals=source_normals,
                         gridded=gridded),
                Level.of(*tgt_grid, voxel, limit=limit, seed=seed, gridded=gridded))

    if init is None:
        # FPFH needs normals on the source too; ICP only on the target.
        coarse_src, coarse_tgt = level("coarse", scales.coarse, source_normals=True)
        shortlist = _coarse_search(coarse_src, coarse_tgt, scales, seed, clock)
    else:
        shortlist = [Candidate("init", init)]

    middle_src, middle_tgt = level("middle", scales.middle)
    clock.lap("middle grid")
    middle_stages = [IcpStage(2.0 * scales.coarse, scales.coarse, 8),
                     IcpStage(scales.coarse, 0.5 * scales.coarse, 8)]
    refined = _refine(shortlist, middle_src, middle_tgt, middle_stages, 2.0 * scales.middle)
    best_middle = refined[0][1].score
    # Only poses still in the running get the (dearer) fine stage.
    finalists = [c for c, s in refined if s.score >= AMBIGUOUS_RATIO * best_middle * 0.9]
    clock.lap("middle icp")

    fine_src, fine_tgt = level("fine", scales.fine)
    clock.lap("fine grid")
    fine_stages = [IcpStage(3.0 * scales.middle, scales.middle, 10),
                   IcpStage(2.0 * scales.inlier, scales.inlier, 15)]
    final = _distinct(_refine(finalists, fine_src, fine_tgt, fine_stages, scales.inlier))
    final, inlier = _widen_for_noise(final, fine_src, fine_tgt, scales.inlier)
    clock.lap("fine icp")
    best_score = final[0][1]
    if best_score.fitness < MIN_FITNESS:
        raise RegistrationError(
            f"no trustworthy alignment: best overlap {best_score.fitness:.0%} of source points within "
            f"{inlier:.3g} (needs {MIN_FITNESS:.0%}); is it the same object?")
    if best_score.rmse > MAX_RMSE_FRACTION * inlier:
        raise RegistrationError(
            f"no trustworthy alignment: residual {best_score.rmse:.3g} is over "
            f"{MAX_RMSE_FRACTION:.0%} of the inlier distance {inlier:.3g}; is it the same object?")
    return _result(final, scales, inlier, clock)


class _Clock:
    """Wall time per step, so reports can say what dominates."""

    def __init__(self, started: float) -> None:
        self.started = self.last = started
        self.laps: dict[str, float] = {}

    def lap(self, name: str) -> None:
        now = time.perf_counter()
        self.laps[name] = self.laps.get(name, 0.0) + now - self.last
        self.last = now

    @property
    def total(self) -> float:
        return time.perf_counter() - self.started


def register_geometry(source: Geometry, target: Geometry, *, seed: int = 0) -> Registration:
    """Align two files' contents: scans, meshes or B-rep models, in any combination.

    A model is sampled at a density matched to the other input's point
    spacing (or, model to model, to ``size / FINE_DIVISIONS``).
    """
    src_cloud = source.cloud
    tgt_cloud = target.cloud
    if src_cloud is not None and tgt_cloud is not None:
        return register(src_cloud, tgt_cloud, seed=seed)  # nothing to sample
    reference = src_cloud if src_cloud is not None else tgt_cloud
    if reference is not None:
        spacing = point_spacing(reference.points)
    else:
        spacing = max(_model_size(source), _model_size(target)) / FINE_DIVISIONS
    density = density_for_spacing(spacing)
    src = src_cloud if src_cloud is not None else _sample_model(source, density, seed)
    tgt = tgt_cloud if tgt_cloud is not None else _sample_model(target, density, seed + 1)
    return register(src, tgt, seed=seed)


# -- steps ----------------------------------------------------------------------

def _refine(candidates: list[Candidate], src: Level, tgt: Level, stages: list[IcpStage],
            tau: float) -> list[tuple[Candidate, PoseScore]]:
    """ICP every candidate through ``stages`` at one level; scored, best first."""
    poses = robust_icp(src.sample, tgt.points, tgt.normals,
                       np.stack([c.transform for c in candidates]), stages, target_tree=tgt.tree)
    scored = [(Candidate(c.name, pose), score_pose(src.sample, tgt.tree, tgt.normals, pose, tau))
              for c, pose in zip(candidates, poses, strict=True)]
    scored.sort(key=lambda cs: -cs[1].score)
    return scored


def _coarse_search(src: Level, tgt: Level, scales: _Scales, seed: int,
                   clock: _Clock) -> list[Candidate]:
    """Every candidate, briefly refined and scored on the coarse grid; best distinct few."""
    clock.lap("coarse grid")
    candidates = pca_candidates(src.points, tgt.points)
    feature = fpfh_candidate(src.pcd, tgt.pcd, scales.coarse, seed=seed)
    if feature is not None:
        candidates.append(feature)
    clock.lap("fpfh ransac")
    # Centroids of partial views can be a tenth of the object apart, so the
    # first stage reaches far; the second settles on the surface.
    reach = [IcpStage(0.15 * scales.size, 4.0 * scales.coarse, 6)]
    settle = [IcpStage(3.0 * scales.coarse, 1.5 * scales.coarse, 8)]
    scored = _refine(candidates, src, tgt, reach, 2.0 * scales.coarse)
    # Hopeless poses stop here: only the better third settles on the surface.
    survivors = [c for c, _ in scored[:max(2 * KEEP_CANDIDATES, len(scored) // 3)]]
    scored = _refine(survivors, src, tgt, settle, 2.0 * scales.coarse)
    shortlist = _distinct(scored)[:KEEP_CANDIDATES]
    clock.lap("coarse icp")
    logger.debug("coarse shortlist: %s", [(c.name, round(s.score, 3)) for c, s in shortlist])
    return [c for c, _ in shortlist]


def _widen_for_noise(final: list[tuple[Candidate, PoseScore]], src: Level, tgt: Level,
                     inlier: float) -> tuple[list[tuple[Candidate, PoseScore]], float]:
    """Widen the inlier distance to ``NOISE_SIGMAS`` residual sigmas when the scan is that noisy.

    The finalists get one more ICP stage at the wider distance and are
    re-scored with it; the acceptance checks then judge them against it.
    A different object gains nothing: its residuals spread over whatever
    window they are given, so it still fails the residual check.
    """
    sigma = residual_sigma(src.sample, tgt.tree, tgt.normals, final[0][0].transform, MAX_WIDEN * inlier)
    wide = min(NOISE_SIGMAS * sigma, MAX_WIDEN * inlier)
    if not wide > inlier:
        return final, inlier
    logger.debug("residual sigma %.3g: inlier distance widened from %.3g to %.3g", sigma, inlier, wide)
    stages = [IcpStage(wide, wide, 10)]
    return _distinct(_refine([c for c, _ in final], src, tgt, stages, wide)), wide


def _distinct(scored: list[tuple[Candidate, PoseScore]]) -> list[tuple[Candidate, PoseScore]]:
    """Drop poses within ``DISTINCT_DEG`` of a better one (input sorted best first)."""
    kept: list[tuple[Candidate, PoseScore]] = []
    for cand, score in scored:
        if all(rotation_angle_deg(cand.transform, k.transform) > DISTINCT_DEG for k, _ in kept):
            kept.append((cand, score))
    return kept


def _result(final: list[tuple[Candidate, PoseScore]], scales: _Scales, inlier: float,
            clock: _Clock) -> Registration:
    best, best_score = final[0]
    alternatives = tuple(
        {"candidate": c.name, "transform": c.transform, "score": s.score, "fitness": s.fitness,
         "rmse": s.rmse, "rotation_deg": rotation_angle_deg(best.transform, c.transform)}
        for c, s in final)
    ambiguity = None
    if len(final) > 1 and best_score.score > 0:
        runner, runner_score = final[1]
        ratio = runner_score.score / best_score.score
        if ratio >= AMBIGUOUS_RATIO:
            ambiguity = {"candidate": runner.name, "score_ratio": float(ratio),
                         "rotation_deg": rotation_angle_deg(best.transform, runner.transform)}
            logger.warning("ambiguous alignment: %s scores %.0f%% of the best, %.0f° away",
                           runner.name, 100 * ratio, ambiguity["rotation_deg"])
    return Registration(transform=best.transform, rmse=best_score.rmse, fitness=best_score.fitness,
                        candidate=best.name, ambiguous=ambiguity is not None, ambiguity=ambiguity,
                        alternatives=alternatives, inlier_distance=inlier,
                        voxel_size=scales.fine, seconds=clock.total, timings=dict(clock.laps))


# -- inputs and scales --------------------------------------------------------------

def _usable(cloud: PointCloud, exclude: np.ndarray | None,
            role: str) -> tuple[np.ndarray, np.ndarray | None]:
    points = np.asarray(cloud.points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise InputError(f"{role} points must be (n, 3), got {points.shape}", cloud.source)
    normals = None if cloud.normals is None else np.asarray(cloud.normals, dtype=np.float64)
    if exclude is not None:
        exclude = np.asarray(exclude)
        if exclude.dtype != bool or exclude.shape != (len(points),):
            raise InputError(f"exclude_source must be a ({len(points)},) bool mask, got "
                             f"{exclude.dtype} {exclude.shape}", cloud.source)
        points = points[~exclude]
        normals = None if normals is None else normals[~exclude]
    if not np.isfinite(points).all():
        raise InputError(f"{role} has NaN or infinite coordinates", cloud.source)
    if len(points) < MIN_POINTS:
        raise InputError(f"only {len(points)} {role} points, registration needs at least {MIN_POINTS}",
                         cloud.source)
    if normals is not None and (normals.shape != points.shape or not np.isfinite(normals).all()):
        normals = None  # unusable normals are re-estimated rather than trusted
    return points, normals


def _scales(src: np.ndarray, tgt: np.ndarray) -> _Scales:
    for role, points in (("source", src), ("target", tgt)):
        if not bounding_diagonal(points) > 0:
            raise InputError(f"all {role} points coincide: nothing to align")
    size = max(bounding_diagonal(src), bounding_diagonal(tgt))
    (src_spacing, src_noise), (tgt_spacing, tgt_noise) = surface_stats(src), surface_stats(tgt)
    spacing, noise = max(src_spacing, tgt_spacing), max(src_noise, tgt_noise)
    # A grid finer than the noise would fit normals (and ICP) to the noise.
    fine = max(size / FINE_DIVISIONS, spacing, NOISE_VOXELS * noise)
    middle = max(size / MIDDLE_DIVISIONS, 1.5 * fine)
    coarse = max(size / COARSE_DIVISIONS, 1.5 * middle)
    return _Scales(size=size, spacing=spacing, noise=noise, coarse=coarse, middle=middle, fine=fine)


def _model_size(geometry: Geometry) -> float:
    if geometry.mesh is not None:
        return float(np.linalg.norm(geometry.mesh.extents))
    return 0.0


def _sample_model(geometry: Geometry, density: float, seed: int) -> PointCloud:
    if geometry.kind == "brep":
        from core.cad.sampling import sample_brep  # type: ignore[import-not-found]

        sample = sample_brep(geometry.brep, density=density, count=None, seed=seed)
    elif geometry.mesh is not None:
        sample = sample_mesh(geometry.mesh, density=density, seed=seed)
    else:
        raise InputError("holds neither a point cloud nor a model", geometry.path)
    return PointCloud(points=sample.points, normals=sample.normals,
                      fields={"face_id": sample.face_index}, source=geometry.path)
