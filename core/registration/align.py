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
   score; only the best few *distinct* poses go on (:mod:`core.registration.search`).
4. Those are refined coarse to fine with Tukey point-to-plane ICP whose
   correspondence distance shrinks stage by stage, so carved regions and
   areas only one cloud saw fall out as outliers (:mod:`core.registration.icp`).
   When both clouds' normals face outward (a station scan, a sampled
   model), every pair in every stage and every score must face the same
   way (:mod:`core.registration.pairs`): a face is never pulled onto the
   other face of a thin wall.
4b. When both clouds carry sensor positions, the distinct middle-grid poses
   scoring at least ``EVIDENCE_RATIO`` of the best (``EVIDENCE_KEEP`` came
   from the coarse search, up to twice as many while they scored that
   ratio of its best) are judged by the lines of sight
   (:mod:`core.registration.evidence`): a pose that puts points where the
   other scan looked through empty space (a block kept upside down) is
   ruled out, however well it fits, and reported as such. A pose they let
   stand is first slid to the translation they contradict least, when that
   clearly contradicts less (a part turned over, whose right rotation ICP
   left millimetres off where only its sides meet), and all are weighed
   again from there.
5. The best fine score wins; a different pose (rotation more than
   :data:`~core.registration.search.DISTINCT_DEG` away) scoring within ``AMBIGUOUS_RATIO`` of it marks
   the result ambiguous (a symmetric part: ask the user).
6. The inlier distance widens to :data:`~core.registration.search.NOISE_SIGMAS` robust
   sigmas of the winner's residuals (at most ``MAX_WIDEN`` times) when the scan is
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

import dataclasses
import logging
import time
from collections.abc import Callable

import numpy as np

from core.errors import InputError, RegistrationError
from core.points.freespace import LinesOfSight
from core.points.kdtree import KDTree
from core.points.normals import estimate_normals
from core.points.sampling import density_for_spacing, random_subset
from core.registration.candidates import Candidate
from core.registration.checks import check_not_scatter
from core.registration.evidence import (
    CONTRADICTION_FLOOR,
    SeenThrough,
    Weighed,
    lines_of,
    seen_through,
    slid_by_sight,
    weigh,
)
from core.registration.icp import (
    IcpStage,
    Level,
    PoseScore,
    grid,
    open3d_errors_only,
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
from core.registration.pairs import normals_oriented
from core.registration.polish import SiteNormals, polish
from core.registration.result import Alternative, Ambiguity, Registration
from core.registration.search import (
    DISTINCT_DEG,
    KEEP_CANDIDATES,
    coarse_search,
    distinct,
    refine,
    widen_for_noise,
)
from core.registration.spin import part_axis, settled, turned_best
from core.registration.turn_evidence import BALANCE_SHARE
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
#: ...and the middle ICP, when the lines of sight are to judge up to
#: ``EVIDENCE_KEEP`` poses (the favourite keeps its whole sample).
MIDDLE_RUNNER_UP_POINTS = 1000
#: Below this fraction of source points within the inlier distance the
#: alignment is refused.
MIN_FITNESS = 0.3
#: A runner-up scoring at least this fraction of the best is a near tie.
AMBIGUOUS_RATIO = 0.9
#: With lines of sight on both sides (:mod:`core.registration.evidence`), poses
#: scoring at least this fraction of the best stay in the running to be judged by
#: them: a part turned over between two scans shares only its sides with itself,
#: and the right pose then fits a fraction of what the flip that lays one scan's
#: bottom onto the other's top fits (measured: 0.59 on an 83x66x11 block, 0.38 on
#: an 88x36x6 plate). Below MIN_FITNESS of it, the right pose would hardly pass
#: the overlap check anyway.
EVIDENCE_RATIO = MIN_FITNESS
#: ...and at least this many distinct coarse poses go on to be refined (the right
#: one was sixth of the 24 PCA frames on that block), up to twice as many while
#: they score EVIDENCE_RATIO of the best (on a 78x42x11 block the right one was
#: eleventh: the flips and half turns about other axes all fit better).
EVIDENCE_KEEP = 8
#: Of two poses that fit about as well (``AMBIGUOUS_RATIO``), the one the
#: lines of sight contradict clearly less wins: both sides lower, about
#: alike (:data:`~core.registration.turn_evidence.BALANCE_SHARE`), both
#: together at most this share of the other's...
TIE_SHARE = 0.6
#: ...and at least this share of the tested points fewer (the right pose's
#: own share is 0.1-0.7 % at 0.1 mm noise, cells at edges the grid cannot
#: resolve). A channel block at 0.5 mm noise, unchanged: the half turn fit
#: 0.496, the right pose 0.484, and their lines of sight said 3.8 % and
#: 2.1 % (340 and 281 points against 165 and 184); distances took the half
#: turn and made a 2,539 mm3 "addition".
TIE_MIN_SHARE = 0.005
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
    check_not_scatter(src_points, tgt_points, (source.source, target.source), seed=seed,
                      surfaces=("face_id" in source.fields, "face_id" in target.fields))
    # Where each scanner looked from: evidence against near-symmetric poses.
    src_lines, tgt_lines = lines_of(source, exclude_source), lines_of(target)
    sight = src_lines is not None and tgt_lines is not None and init is None
    grids: list[tuple[SeenThrough | None, SeenThrough | None]] = []

    def free() -> tuple[SeenThrough | None, SeenThrough | None]:
        """The space each cloud's lines of sight crossed, made once when first asked."""
        if not grids:
            grids.append((None if src_lines is None else seen_through(src_lines, seed=seed),
                          None if tgt_lines is None else seen_through(tgt_lines, seed=seed)))
        return grids[0]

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
    # Outward normals on both sides (a station scan, a sampled model): pairs
    # must face the same way (core.registration.pairs). Normals of arbitrary
    # sign, or none, leave pairing by distance alone.
    oriented = normals_oriented(*src_grid, seed=seed) and normals_oriented(*tgt_grid, seed=seed)
    clock.lap("binning")

    def level(name: str, voxel: float, *, source_normals: bool = False) -> tuple[Level, Level]:
        limit, gridded = ICP_POINTS[name], name == "fine"
        src = Level.of(*src_grid, voxel, limit=limit, seed=seed, need_normals=source_normals,
                       gridded=gridded)
        if not oriented:
            src = dataclasses.replace(src, sample_normals=None)
        return src, Level.of(*tgt_grid, voxel, limit=limit, seed=seed, gridded=gridded)

    if init is None:
        # FPFH needs normals on the source too; ICP only on the target.
        coarse_src, coarse_tgt = level("coarse", scales.coarse, source_normals=True)
        shortlist = coarse_search(coarse_src, coarse_tgt, scales, seed, clock.lap,
                                  keep=EVIDENCE_KEEP if sight else KEEP_CANDIDATES,
                                  at_least=EVIDENCE_RATIO if sight else None)
    else:
        shortlist = [Candidate("init", init)]

    middle_src, middle_tgt = level("middle", scales.middle)
    clock.lap("middle grid")
    middle_stages = [IcpStage(2.0 * scales.coarse, scales.coarse, 8),
                     IcpStage(scales.coarse, 0.5 * scales.coarse, 8)]
    refined = refine(shortlist, middle_src, middle_tgt, middle_stages, 2.0 * scales.middle,
                     runner_up_points=MIDDLE_RUNNER_UP_POINTS if sight else None)
    clock.lap("middle icp")
    # Poses the lines of sight contradict go no further (reported, not refined).
    refined, ruled_out, weighed = _judged(refined, middle_src, middle_tgt, src_lines, tgt_lines, seed, free)
    clock.lap("lines of sight")
    best_middle = refined[0][1].score
    # Only poses still in the running get the (dearer) fine stage.
    finalists = [c for c, s in refined if s.score >= AMBIGUOUS_RATIO * best_middle * 0.9]

    fine_src, fine_tgt = level("fine", scales.fine)
    clock.lap("fine grid")
    fine_stages = [IcpStage(3.0 * scales.middle, scales.middle, 10),
                   IcpStage(2.0 * scales.inlier, scales.inlier, 15)]
    final = distinct(refine(finalists, fine_src, fine_tgt, fine_stages, scales.inlier,
                            runner_up_points=RUNNER_UP_POINTS))
    final, inlier = widen_for_noise(final, fine_src, fine_tgt, scales.inlier)
    final = _sighted_tie(final, weighed)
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
    # ICP leaves a turned part's angle about its axis to chance: its features decide it.
    # The axis is fitted once, for the turn now and the one after the polish.
    axis = part_axis(tgt_points, tgt_normals, seed=seed)
    final = turned_best(final, axis, (src_points, src_normals), (tgt_points, tgt_normals),
                        lambda pose: refine([Candidate("turned", pose)], fine_src, fine_tgt,
                                            [IcpStage(2.0 * inlier, inlier, 15)], inlier)[0],
                        inlier=inlier, oriented=oriented, seed=seed,
                        keep_unturned="face_id" in target.fields or "face_id" in source.fields, free=free)
    clock.lap("spin")
    final, polished = _polish_best(final, src_points, src_normals if oriented else None, tgt_points,
                                   tgt_tree, fine_src, fine_tgt, scales, inlier, seed)
    clock.lap("polish")
    final = settled(final, axis, (src_points, src_normals), (tgt_points, tgt_normals), inlier=inlier,
                    oriented=oriented, seed=seed)
    clock.lap("spin after polish")
    return _result(final, ruled_out, weighed, oriented, scales, inlier, polished, clock)


def _sighted_tie(final: list[tuple[Candidate, PoseScore]], weighed: Weighed) -> list[tuple[Candidate, PoseScore]]:
    """``final`` with a near tie the lines of sight clearly prefer put first (:data:`TIE_SHARE`).

    The pose it displaces stays second, marked ``overruled``: change
    detection takes it back only when it is clearly better.
    """
    best, best_score = final[0]
    mine = weighed.evidence.get(best.name)
    if mine is None:
        return final
    theirs = (mine.source_seen_through, mine.target_seen_through)
    for i, (c, s) in enumerate(final[1:], start=1):
        found = weighed.evidence.get(c.name)
        if (found is None or s.score < AMBIGUOUS_RATIO * best_score.score
                or rotation_angle_deg(best.transform, c.transform) <= DISTINCT_DEG):
            continue
        sides = (found.source_seen_through, found.target_seen_through)
        drops = [b - a for a, b in zip(sides, theirs, strict=True)]
        # Both sides must clear, about alike: a change contradicts one side
        # only, and a pose that hides it there clears that side alone (a vase
        # with a glued block: 2.3 % -> 0.9 % on the block's side, 0.2 % -> 0.1 %
        # on the other).
        # And the pose displaced must be contradicted past what a right pose
        # shows at cells the grid cannot resolve (CONTRADICTION_FLOOR): a
        # turned shaft with a glued block went from 0.9 % + 0.4 % to a wrong
        # 0.4 % + 0.1 %.
        if (min(drops) >= 0.0 and sum(sides) <= TIE_SHARE * sum(theirs) and sum(drops) >= TIE_MIN_SHARE
                and min(drops) >= BALANCE_SHARE * max(drops) and max(theirs) > CONTRADICTION_FLOOR):
            logger.info("lines of sight: %s (score %.3f) contradicted %.1f%% + %.1f%%, %s (score %.3f) "
                        "%.1f%% + %.1f%%: %s wins the tie", c.name, s.score, 100 * sides[0], 100 * sides[1],
                        best.name, best_score.score, 100 * theirs[0], 100 * theirs[1], c.name)
            return [(dataclasses.replace(c, won_by_sight=best.name), s),
                    (dataclasses.replace(best, overruled=True), best_score),
                    *[pair for j, pair in enumerate(final[1:], start=1) if j != i]]
    return final


def _judged(refined: list[tuple[Candidate, PoseScore]], src: Level, tgt: Level,
            src_lines: LinesOfSight | None, tgt_lines: LinesOfSight | None, seed: int,
            free: Callable[[], tuple[SeenThrough | None, SeenThrough | None]],
            ) -> tuple[list[tuple[Candidate, PoseScore]], list[tuple[Candidate, PoseScore]], Weighed]:
    """The middle-grid poses the lines of sight allow, those they rule out, and what they said.

    Only distinct poses scoring at least ``EVIDENCE_RATIO`` of the best are
    judged; without sensor positions on both clouds, or with one such pose,
    nothing is.
    """
    best = refined[0][1].score
    poses = distinct(refined)  # a duplicate of a ruled-out pose must not slip through
    plausible = [(c, s) for c, s in poses if s.score >= EVIDENCE_RATIO * best]
    if src_lines is None or tgt_lines is None or len(plausible) < 2:
        return refined, [], Weighed({}, [], {})
    weighed = weigh([(c.name, c.transform, s.score) for c, s in plausible], src.points, tgt.points,
                    src_lines, tgt_lines, seed=seed, free=free())
    # A pose the lines of sight let stand may still sit off where the two
    # scans' overlap hardly fixes it (a part turned over: only its sides
    # meet); the translation they contradict least puts it right, and the
    # poses are weighed again from there (the ruled-out ones as they were).
    source_free, target_free = free()
    if source_free is not None and target_free is not None:
        slid: dict[str, np.ndarray] = {}
        for c, _ in plausible:
            moved = None if c.name in weighed.ruled_out else slid_by_sight(
                c.transform, src.points, tgt.points, source_free, target_free, seed=seed)
            if moved is not None:
                slid[c.name] = moved
        if slid:
            poses = [(dataclasses.replace(c, transform=slid[c.name]) if c.name in slid else c, s)
                     for c, s in poses]
            plausible = [(c, s) for c, s in poses if s.score >= EVIDENCE_RATIO * best]
            weighed = weigh([(c.name, c.transform, s.score) for c, s in plausible], src.points, tgt.points,
                            src_lines, tgt_lines, seed=seed, free=free())
    return ([(c, s) for c, s in poses if c.name not in weighed.ruled_out],
            [(c, s) for c, s in poses if c.name in weighed.ruled_out], weighed)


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

def _polish_best(final: list[tuple[Candidate, PoseScore]], src_points: np.ndarray,
                 src_normals: np.ndarray | None,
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
    keep = random_subset(len(src_points), POLISH_POINTS["source"], rng)
    source = src_points[keep]
    target = tgt_points[random_subset(len(tgt_points), POLISH_POINTS["target"], rng)]
    best, best_score = final[0]
    outcome = polish(source, target, SiteNormals(target, fine_tgt.tree, fine_tgt.normals),
                     best.transform, max_distance=inlier, side_limit=scales.fine,
                     target_tree=tgt_tree if len(target) == len(tgt_points) else None,
                     source_normals=None if src_normals is None else src_normals[keep])
    if not outcome.accepted:
        return final, False
    pose = outcome.transform
    rescored = score_pose(fine_src.sample, fine_tgt.tree, fine_tgt.normals, pose, inlier,
                          source_normals=fine_src.sample_normals, matcher=fine_tgt.matcher)
    logger.debug("polished: fine score %.4f -> %.4f", best_score.score, rescored.score)
    # Overlap and residual are reported for the pose returned; the score the
    # ambiguity test compares stays the fine stage's, like the runner-ups'.
    score = PoseScore(best_score.score, rescored.fitness, rescored.rmse)
    return [(dataclasses.replace(best, transform=pose), score), *final[1:]], True


def _result(final: list[tuple[Candidate, PoseScore]], ruled_out: list[tuple[Candidate, PoseScore]],
            weighed: Weighed, normals_used: bool, scales: Scales, inlier: float, polished: bool,
            clock: _Clock) -> Registration:
    best, best_score = final[0]

    def alternative(c: Candidate, s: PoseScore) -> Alternative:
        found = weighed.evidence.get(c.name)
        entry = Alternative(candidate=c.name, transform=c.transform, score=s.score, fitness=s.fitness,
                            rmse=s.rmse, rotation_deg=rotation_angle_deg(best.transform, c.transform),
                            seen_through=None if found is None else found.seen_through,
                            contradicted=c.name in weighed.ruled_out)
        if c.overruled:
            entry["overruled"] = True
        if c.sighted:
            entry["sighted"] = True
        return entry

    alternatives = tuple(alternative(c, s) for c, s in [*final, *ruled_out])
    ambiguity = None
    if len(final) > 1 and best_score.score > 0:
        runner, runner_score = final[1]
        ratio = runner_score.score / best_score.score
        if ratio >= AMBIGUOUS_RATIO:
            ambiguity = Ambiguity(candidate=runner.name, score_ratio=float(ratio),
                                  rotation_deg=rotation_angle_deg(best.transform, runner.transform))
            logger.warning("ambiguous alignment: %s scores %.0f%% of the best, %.0f° away",
                           runner.name, 100 * ratio, ambiguity["rotation_deg"])
    decided_by, reason = _reason(best, best_score, ruled_out, weighed, normals_used)
    return Registration(transform=best.transform, rmse=best_score.rmse, fitness=best_score.fitness,
                        candidate=best.name, ambiguous=ambiguity is not None, ambiguity=ambiguity,
                        alternatives=alternatives, inlier_distance=inlier,
                        voxel_size=scales.fine, polished=polished, seconds=clock.total,
                        timings=dict(clock.laps), normals_used=normals_used, decided_by=decided_by,
                        reason=reason)


def _reason(best: Candidate, best_score: PoseScore, ruled_out: list[tuple[Candidate, PoseScore]],
            weighed: Weighed, normals_used: bool) -> tuple[str, str]:
    """Why ``best`` won: ``("score" | "lines of sight", the same in words)``."""
    facing = "pairs facing the same way" if normals_used else "pairs by distance (normals not oriented)"
    mine = weighed.scores.get(best.name)
    if best.won_by_sight and best.name in weighed.evidence and best.won_by_sight in weighed.evidence:
        other, own = weighed.evidence[best.won_by_sight], weighed.evidence[best.name]
        return "lines of sight", (
            f"{best.won_by_sight} fits about as well but puts {other.source_seen_through:.1%} and "
            f"{other.target_seen_through:.1%} of the points where the other scan saw through or its table "
            f"stood; {best.name} (score {best_score.score:.3f}, {facing}) {own.source_seen_through:.1%} and "
            f"{own.target_seen_through:.1%}")
    beaten = [c for c, _ in ruled_out if mine is not None and weighed.scores[c.name] > mine]
    if mine is None or not beaten:
        return "score", f"{best.name} fits best ({facing}: score {best_score.score:.3f})"
    others = "; ".join(f"{c.name} fits better (score {weighed.scores[c.name]:.3f} on the middle grid) "
                       f"but puts {weighed.evidence[c.name].seen_through:.1%} of the points where the "
                       f"other scan saw through or its table stood" for c in beaten)
    return "lines of sight", (f"{others}; {best.name} (score {mine:.3f}, {facing}) "
                              f"{weighed.evidence[best.name].seen_through:.1%}")
