"""Aligning a scan onto a scan or a model from any pose (the paper's steps 2–3, done better).

The pipeline, with every distance derived from the data (the bunny is in
metres, the knight in millimetres):

1. Scales (:mod:`core.registration.inputs`): ``size`` is the larger
   bounding diagonal, ``spacing`` the larger median nearest-neighbour gap,
   ``noise`` the larger plane-fit residual. Three voxel grids: coarse
   (``size / COARSE_DIVISIONS``), middle and fine (never finer than the
   spacing or a few noise widths).
2. Candidates on the coarse grid: the 24 PCA frame rotations (the
   paper's sign flips plus axis permutations) and a seeded FPFH + RANSAC
   pose (:mod:`core.registration.candidates`).
3. Each candidate gets a short robust ICP on the coarse grid and a cheap
   score; only the best few *distinct* poses go on.
4. Those are refined coarse to fine with Tukey point-to-plane ICP whose
   correspondence distance shrinks stage by stage, so carved regions and
   areas only one cloud saw fall out as outliers (:mod:`core.registration.icp`).
5. The best fine score wins; a different pose (rotation more than
   ``DISTINCT_DEG`` away) scoring within ``AMBIGUOUS_RATIO`` of it marks
   the result ambiguous (a symmetric part: ask the user).
6. The inlier distance widens to ``NOISE_SIGMAS`` robust sigmas of the
   winner's residuals (at most ``MAX_WIDEN`` times) when the scan is
   noisier than its plane-fit estimate said: noise as wide as the point
   spacing hides from neighbour fits, and would otherwise be cut off by
   the window and look like a misfit.
7. The winner is polished at full resolution on the mutual overlap
   (:mod:`core.registration.polish`): raw source points against raw target points, so
   the centroids' tangent planes no longer shift the pose on curved
   partial overlaps; kept only when its robust score improves.
8. Too little overlap at the final inlier distance, or inlier residuals
   spread across the whole window (surfaces that cross rather than
   coincide), raise :class:`core.errors.RegistrationError`: a different
   object, say.
9. Neither cloud may be mostly scatter (:func:`core.registration.checks.check_not_scatter`,
   checked before the search): points scattered through space, which any
   source "fits" with fitness 1, have a local dimension of 3 where a
   surface has 2.
"""

from __future__ import annotations

import logging
import time

import numpy as np

from core.errors import InputError, RegistrationError
from core.points.kdtree import KDTree
from core.points.normals import estimate_normals
from core.points.sampling import density_for_spacing
from core.registration.candidates import Candidate, fpfh_candidate, pca_candidates
from core.registration.checks import check_not_scatter
from core.registration.icp import (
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
from core.registration.inputs import (
    FINE_DIVISIONS,
    MIN_POINTS,
    Scales,
    derive_scales,
    model_size,
    reference_spacing,
    sample_model,
    usable_points,
)
from core.registration.polish import SiteNormals, polish
from core.registration.result import Registration
from core.types import Geometry, PointCloud

logger = logging.getLogger(__name__)

__all__ = ["MIN_POINTS", "Registration", "estimate_normals", "register", "register_geometry"]

# -- tolerances, all relative to the data's scale, in one place ---------------
#: Most source points sent through ICP and scoring at each level (a
#: random subset; the target keeps all its points for correspondences).
#: The polish sets the final precision, but it starts from the fine pose and
#: keeps some memory of it: an 8k fine sample left the bracket's median
#: translation 10 % worse than 20k (measured), for 0.05 s saved.
ICP_POINTS = {"coarse": 400, "middle": 2000, "fine": 20000}
#: Most raw points of each cloud the full-resolution polish uses (random
#: subsets): its cost is a kd-tree over the target's and a query of the
#: source's per iteration.
POLISH_POINTS = {"source": 50000, "target": 400000}
#: Most source points the fine ICP moves a runner-up pose with (the
#: favourite gets the whole fine sample). A runner-up's pose only has to be
#: good enough for the ambiguity test, which scores it on the whole sample.
RUNNER_UP_POINTS = 5000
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
        Too few points, non-finite or past-physical coordinates, points that
        coincide, lie on a line or in a plane, a bad mask or ``init``, more
        points than memory holds.
    RegistrationError
        No pose lays enough of the source onto the target, or the points near
        either aligned cloud are mostly scatter (a cloud that is mostly noise).
    """
    started = time.perf_counter()
    # Open3D prints warnings (RANSAC's "too few correspondences") on stdout.
    with open3d_errors_only():
        try:
            return _register(source, target, seed, exclude_source, init, started)
        except MemoryError:
            raise InputError(f"{len(source)} source and {len(target)} target points need more memory "
                             f"than is available", source.source) from None
        except np.linalg.LinAlgError as exc:
            raise RegistrationError(f"no alignment: a least-squares solve failed ({exc})") from exc


def _register(source: PointCloud, target: PointCloud, seed: int, exclude_source: np.ndarray | None,
              init: np.ndarray | None, started: float) -> Registration:
    clock = _Clock(started)
    # open3d_errors_only() has just imported Open3D: ~0.6 s in a fresh process, nothing after.
    clock.lap("open3d import")
    src_points, src_normals = usable_points(source, exclude_source, "source")
    tgt_points, tgt_normals = usable_points(target, None, "target")
    if init is not None:
        init = np.asarray(init, dtype=np.float64)
        if init.shape != (4, 4) or not np.isfinite(init).all():
            raise InputError(f"init must be a finite (4, 4) transform, got shape {init.shape}")
    # Before any search: a cloud that is mostly scatter is refused whatever the pose.
    check_not_scatter(src_points, tgt_points, (source.source, target.source), seed=seed)
    clock.lap("scatter check")
    # One tree over the raw target serves the scale estimate and the polish.
    tgt_tree = KDTree(tgt_points)
    scales = derive_scales(src_points, tgt_points, target_tree=tgt_tree,
                           sources=(source.source, target.source))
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
    final = _distinct(_refine(finalists, fine_src, fine_tgt, fine_stages, scales.inlier,
                              runner_up_points=RUNNER_UP_POINTS))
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
    final, polished = _polish_best(final, src_points, tgt_points, tgt_tree, fine_src, fine_tgt, scales,
                                   inlier, seed)
    clock.lap("polish")
    return _result(final, scales, inlier, polished, clock)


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
        spacing = reference_spacing(reference, "source" if reference is src_cloud else "target")
    else:
        spacing = max(model_size(source), model_size(target)) / FINE_DIVISIONS
    density = density_for_spacing(spacing)
    src = src_cloud if src_cloud is not None else sample_model(source, density, seed)
    tgt = tgt_cloud if tgt_cloud is not None else sample_model(target, density, seed + 1)
    return register(src, tgt, seed=seed)


# -- steps ----------------------------------------------------------------------

def _refine(candidates: list[Candidate], src: Level, tgt: Level, stages: list[IcpStage],
            tau: float, *, runner_up_points: int | None = None) -> list[tuple[Candidate, PoseScore]]:
    """ICP every candidate through ``stages`` at one level; scored, best first.

    With ``runner_up_points`` every candidate but the first (the favourite)
    moves on at most that many of the source sample's points; all are
    scored on the whole sample, so the scores still compare like with like.
    """
    inits = np.stack([c.transform for c in candidates])
    if runner_up_points is None or len(candidates) == 1 or len(src.sample) <= runner_up_points:
        poses = robust_icp(src.sample, tgt.points, tgt.normals, inits, stages, target_tree=tgt.tree)
    else:
        stride = int(np.ceil(len(src.sample) / runner_up_points))
        few = src.sample[::stride]  # the sample is random already: every stride-th point is too
        poses = np.concatenate([
            robust_icp(src.sample, tgt.points, tgt.normals, inits[:1], stages, target_tree=tgt.tree),
            robust_icp(few, tgt.points, tgt.normals, inits[1:], stages, target_tree=tgt.tree)])
    scored = [(Candidate(c.name, pose), score_pose(src.sample, tgt.tree, tgt.normals, pose, tau))
              for c, pose in zip(candidates, poses, strict=True)]
    scored.sort(key=lambda cs: -cs[1].score)
    return scored


def _coarse_search(src: Level, tgt: Level, scales: Scales, seed: int,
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


def _polish_best(final: list[tuple[Candidate, PoseScore]], src_points: np.ndarray,
                 tgt_points: np.ndarray, tgt_tree: KDTree, fine_src: Level, fine_tgt: Level,
                 scales: Scales, inlier: float,
                 seed: int) -> tuple[list[tuple[Candidate, PoseScore]], bool]:
    """The winner polished at full resolution (:mod:`core.registration.polish`), re-scored on the fine grid.

    Raw target points take the normal of their nearest fine-grid centroid:
    fitted over a few noise widths, where a per-point fit would tilt with
    the noise. The runner-ups keep their fine poses and scores (the
    ambiguity test compares like with like).
    """
    rng = np.random.default_rng(seed)
    source = _subset(src_points, POLISH_POINTS["source"], rng)
    target = _subset(tgt_points, POLISH_POINTS["target"], rng)
    best, best_score = final[0]
    outcome = polish(source, target, SiteNormals(target, fine_tgt.tree, fine_tgt.normals),
                     best.transform, max_distance=inlier, side_limit=scales.fine,
                     target_tree=tgt_tree if target is tgt_points else None)
    if not outcome.accepted:
        return final, False
    pose = outcome.transform
    rescored = score_pose(fine_src.sample, fine_tgt.tree, fine_tgt.normals, pose, inlier)
    logger.debug("polished: fine score %.4f -> %.4f", best_score.score, rescored.score)
    # Overlap and residual are reported for the pose returned; the score the
    # ambiguity test compares stays the fine stage's, like the runner-ups'.
    score = PoseScore(best_score.score, rescored.fitness, rescored.rmse)
    return [(Candidate(best.name, pose), score), *final[1:]], True


def _subset(points: np.ndarray, limit: int, rng: np.random.Generator) -> np.ndarray:
    """At most ``limit`` of ``(n, 3)`` points, a random subset in their original order."""
    if len(points) <= limit:
        return points
    return points[np.sort(rng.choice(len(points), limit, replace=False))]


def _distinct(scored: list[tuple[Candidate, PoseScore]]) -> list[tuple[Candidate, PoseScore]]:
    """Drop poses within ``DISTINCT_DEG`` of a better one (input sorted best first)."""
    kept: list[tuple[Candidate, PoseScore]] = []
    for cand, score in scored:
        if all(rotation_angle_deg(cand.transform, k.transform) > DISTINCT_DEG for k, _ in kept):
            kept.append((cand, score))
    return kept


def _result(final: list[tuple[Candidate, PoseScore]], scales: Scales, inlier: float,
            polished: bool, clock: _Clock) -> Registration:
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
                        voxel_size=scales.fine, polished=polished, seconds=clock.total, timings=dict(clock.laps))
