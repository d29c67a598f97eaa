"""The pose search: candidate poses refined level by level, scored, distinct ones kept.

:func:`core.registration.align.register` runs it on three grids: every
candidate briefly on the coarse one (:func:`coarse_search`), the best
few through middle and fine ICP stages (:func:`refine`), then one more
stage at a wider inlier distance when the scan is noisier than it looked
(:func:`widen_for_noise`). Poses whose rotations are within
:data:`DISTINCT_DEG` of a better one are the same pose (:func:`distinct`).
"""

from __future__ import annotations

import logging
from collections.abc import Callable

import numpy as np

from core.registration.candidates import Candidate, fpfh_candidates, pca_candidates
from core.registration.icp import (
    IcpStage,
    Level,
    PoseScore,
    residual_sigma,
    robust_icp,
    rotation_angle_deg,
    score_pose,
)
from core.registration.inputs import Scales

logger = logging.getLogger(__name__)

#: How many distinct coarse poses are refined.
KEEP_CANDIDATES = 3

#: Poses whose rotations differ by less than this are the same pose.
DISTINCT_DEG = 5.0

#: The final inlier distance is at least this many robust sigmas of the
#: residuals at the best pose. Plane fits over a few neighbours cannot see
#: noise as wide as the point spacing (the neighbours are picked inside it),
#: so a noisy scan measures quieter than it is; without this its own noise,
#: cut off by too narrow a window, would look like surfaces that cross.
NOISE_SIGMAS = 4.0

#: ...but it grows to at most this many times the grid-derived distance,
#: and the residuals are measured within that widest window.
MAX_WIDEN = 3.0


def refine(candidates: list[Candidate], src: Level, tgt: Level, stages: list[IcpStage],
            tau: float, *, runner_up_points: int | None = None) -> list[tuple[Candidate, PoseScore]]:
    """ICP every candidate through ``stages`` at one level; scored, best first.

    With ``runner_up_points`` every candidate but the first (the favourite)
    moves on at most that many of the source sample's points; all are
    scored on the whole sample, so the scores still compare like with like.
    """
    inits = np.stack([c.transform for c in candidates])
    normals = src.sample_normals  # None: normals unoriented, pairs by distance alone

    def icp(points: np.ndarray, point_normals: np.ndarray | None, starts: np.ndarray) -> np.ndarray:
        return robust_icp(points, tgt.points, tgt.normals, starts, stages, target_tree=tgt.tree,
                          source_normals=point_normals, matcher=tgt.matcher)

    if runner_up_points is None or len(candidates) == 1 or len(src.sample) <= runner_up_points:
        poses = icp(src.sample, normals, inits)
    else:
        stride = int(np.ceil(len(src.sample) / runner_up_points))
        # The sample is random already: every stride-th point is too.
        few = src.sample[::stride], None if normals is None else normals[::stride]
        poses = np.concatenate([icp(src.sample, normals, inits[:1]), icp(*few, inits[1:])])
    scored = [(Candidate(c.name, pose), score_pose(src.sample, tgt.tree, tgt.normals, pose, tau,
                                                   source_normals=normals, matcher=tgt.matcher))
              for c, pose in zip(candidates, poses, strict=True)]
    scored.sort(key=lambda cs: -cs[1].score)
    return scored



def coarse_search(src: Level, tgt: Level, scales: Scales, seed: int,
                  lap: Callable[[str], None], *, keep: int = KEEP_CANDIDATES,
                  at_least: float | None = None) -> list[Candidate]:
    """Every candidate, briefly refined and scored on the coarse grid; the best ``keep`` distinct ones.

    With ``at_least``, every distinct pose scoring at least that fraction of
    the best is kept, ``keep`` or more (up to ``2 * keep``): evidence other
    than the fit is to judge them.
    ``lap`` is called with each step's name as it ends (the registration's clock).
    """
    lap("coarse grid")
    candidates = pca_candidates(src.points, tgt.points)
    candidates.extend(fpfh_candidates(src.pcd, tgt.pcd, scales.coarse, seed=seed))
    lap("fpfh ransac")
    # Centroids of partial views can be a tenth of the object apart, so the
    # first stage reaches far; the second settles on the surface.
    reach = [IcpStage(0.15 * scales.size, 4.0 * scales.coarse, 6)]
    settle = [IcpStage(3.0 * scales.coarse, 1.5 * scales.coarse, 8)]
    scored = refine(candidates, src, tgt, reach, 2.0 * scales.coarse)
    # Hopeless poses stop here: only the better third settles on the surface.
    # Counted among distinct poses: the copies one good fit gathers (a flat
    # part's flip reached from five starts) must not crowd out the rest.
    survivors = [c for c, _ in distinct(scored)[:max(2 * keep, len(scored) // 3)]]
    scored = refine(survivors, src, tgt, settle, 2.0 * scales.coarse)
    poses = distinct(scored)
    shortlist = poses[:keep]
    if at_least is not None:
        floor = at_least * poses[0][1].score
        shortlist += [cs for cs in poses[keep:2 * keep] if cs[1].score >= floor]
    lap("coarse icp")
    logger.debug("coarse shortlist: %s", [(c.name, round(s.score, 3)) for c, s in shortlist])
    return [c for c, _ in shortlist]



def widen_for_noise(final: list[tuple[Candidate, PoseScore]], src: Level, tgt: Level,
                     inlier: float) -> tuple[list[tuple[Candidate, PoseScore]], float]:
    """Widen the inlier distance to ``NOISE_SIGMAS`` residual sigmas when the scan is that noisy.

    The finalists get one more ICP stage at the wider distance and are
    re-scored with it; the acceptance checks then judge them against it.
    A different object gains nothing: its residuals spread over whatever
    window they are given, so it still fails the residual check.
    """
    sigma = residual_sigma(src.sample, tgt.tree, tgt.normals, final[0][0].transform, MAX_WIDEN * inlier,
                           source_normals=src.sample_normals, matcher=tgt.matcher)
    wide = min(NOISE_SIGMAS * sigma, MAX_WIDEN * inlier)
    if not wide > inlier:
        return final, inlier
    logger.debug("residual sigma %.3g: inlier distance widened from %.3g to %.3g", sigma, inlier, wide)
    stages = [IcpStage(wide, wide, 10)]
    return distinct(refine([c for c, _ in final], src, tgt, stages, wide)), wide



def distinct(scored: list[tuple[Candidate, PoseScore]]) -> list[tuple[Candidate, PoseScore]]:
    """Drop poses within ``DISTINCT_DEG`` of a better one (input sorted best first)."""
    kept: list[tuple[Candidate, PoseScore]] = []
    for cand, score in scored:
        if all(rotation_angle_deg(cand.transform, k.transform) > DISTINCT_DEG for k, _ in kept):
            kept.append((cand, score))
    return kept
