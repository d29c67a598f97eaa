"""Where a turned part is turned to about its axis, decided by its features.

A turned part's surface is nearly one of revolution. Point-to-plane pairs
on it exert no torque about its axis, so ICP lets the pose drift about that
axis to wherever noise and partial overlap put it: tens of degrees, on a
shaft with a flat and two cross holes, even from the true pose. Only the
features that break the symmetry (flats, cross holes, bolt holes, keyways,
a glued handle) say how the part is turned, and they are a percent or two
of its points. So, after ICP:

1. **The axis** is the rotation whose velocity field is most nearly tangent
   to the target's surface: each point ``p`` with normal ``n`` asks
   ``n · (a × p + ā) = 0``, a linear least-squares problem in ``(a, ā)``
   (Pottmann and Randrup, "Rotational and helical surface approximation for
   reverse engineering", 1998). The surface is one of revolution when most
   points satisfy it within :data:`SURFACE_DEG` and the fit is clearly
   better about that axis than about any other (:data:`AXIS_GAP`); a sphere
   or a plane, unchanged by several rotations, does not qualify. It is
   fitted once per registration (:func:`part_axis`) and serves every turn
   searched after.
2. **Features** are the points, of both clouds, that do not.
3. **Every turn** about the axis is scored by the source's features lying on
   the target's features and facing the same way, every :data:`STEP_DEG`,
   then finer about the best.
4. The pose turns only when the best turn's score beats the current pose's
   clearly, both measured above the median turn's (noise makes features
   that meet at any turn; :data:`TURN_GAIN`, :data:`MIN_GAIN_POINTS`): a
   part with true symmetry (three bolt holes at 120°) keeps the pose ICP found.
5. **Rivals.** Turns the features cannot tell from the winner, and the
   winner end over end, are refitted and offered after it
   (:func:`turned_best`): a part whose features repeat (two cross holes
   under half a turn) save for one small mark is left to change detection,
   which keeps the pose that contradicts the least.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from core.points.kdtree import KDTree
from core.points.sampling import random_subset
from core.registration.candidates import Candidate
from core.registration.evidence import SeenThrough
from core.registration.icp import PoseScore
from core.registration.search import DISTINCT_DEG, distinct
from core.registration.turn_evidence import (
    QuietTurns,
    least_contradicted_turns,
    most_overlapping_turn,
)

logger = logging.getLogger(__name__)

#: A point lies on the surface of revolution when its normal is within this
#: angle of perpendicular to the rotation's velocity there.
SURFACE_DEG = 15.0
#: Share of the target's points that must lie on it.
REVOLUTION_SHARE = 0.7
#: The best axis's residual against the next: a sphere or a plane has more
#: than one rotation that leaves it in place, and no single axis to turn about.
AXIS_GAP = 0.1
#: Features needed on each side for a turn to be judged at all.
MIN_FEATURES = 20
#: Points the fits and the scores use at most (subsampled at random).
MAX_POINTS = 50_000
MAX_FEATURES = 2_000
#: The coarse turn step and the fine one about the best.
STEP_DEG = 2.0
FINE_STEP_DEG = 0.25
#: A turn wins when its feature score, above the median turn's, is this
#: many times the current pose's...
TURN_GAIN = 1.5
#: ...and at least this many source features more lie on target features.
MIN_GAIN_POINTS = 10.0
#: Within a window about a pose the features turned to (the drift of a
#: refit or of the polish), half as many make a gain.
WINDOW_GAIN_POINTS = 0.5 * MIN_GAIN_POINTS
#: Feature pairs must face the same way this well (cosine).
FACING_COS = 0.7
#: A turned and refitted pose must fit what it overlaps about as closely as
#: the pose ICP found (residual at most this many times)...
KEEP_RMSE = 1.3
#: ...and overlap at least this share of what that pose did.
KEEP_FITNESS = 0.5
#: Poses that differ by a turn about an axis within this of the part's are
#: the same pose turned.
SAME_AXIS_DEG = 5.0
#: Another turn whose feature score (above the median turn's) is at least
#: this share of the best's is one the features cannot tell from it: the
#: margin a turn needs to win (:data:`TURN_GAIN`) read the other way. Four
#: bolt holes and two cross holes repeat under half a turn; only a drilled
#: hole of a few hundred points says which half, and the features score
#: both halves alike.
RIVAL_TURN_SHARE = 1.0 / TURN_GAIN
#: At most this many such turns are offered.
MAX_RIVAL_TURNS = 2
#: A turn the lines of sight offered (core.registration.turn_evidence) wins
#: outright (where the features are too few to judge a turn by, or scan to
#: scan over the features' turn) when it beats the pose it replaces
#: (QuietTurns.beats) by at least this many of up to 2 x 20,000 tested
#: points (an unchanged shaft's mismatched cross hole: 38 against 0); less
#: only makes it a rival.
OVERRULE_FEWER_POINTS = 10
#: With neither features nor lines of sight to tell, a turn that lays at
#: least this share more of the source within the inlier distance of the
#: target wins (the turn ICP left is chance; this one compares the most).
OVERLAP_GAIN = 0.02
#: A rival refitted by ICP must score at least this share of the winner's
#: (the registration's own test of an ambiguity, align.AMBIGUOUS_RATIO):
#: the features may tie where the surface does not (a flange at one end).
RIVAL_FIT_RATIO = 0.9


@dataclass(frozen=True)
class Axis:
    """A surface's axis of revolution.

    Attributes
    ----------
    direction : (3,) float64
        Unit direction.
    point : (3,) float64
        A point on it.
    share : float
        Share of the points whose normals are consistent with it.
    gap : float
        Its least-squares residual against the next best rotation's.
    """

    direction: np.ndarray
    point: np.ndarray
    share: float
    gap: float

    def off_surface(self, points: np.ndarray, normals: np.ndarray) -> np.ndarray:
        """``(n,) bool``: points whose normal is not perpendicular to the turn's velocity (features)."""
        velocity = np.cross(self.direction, points - self.point)
        speed = np.linalg.norm(velocity, axis=1)
        sine = np.abs(np.einsum("ij,ij->i", normals, velocity)) / np.maximum(speed, 1e-12)
        # Points on the axis itself have no velocity: no say either way.
        return (sine > np.sin(np.radians(SURFACE_DEG))) & (speed > 1e-9 * max(1.0, float(speed.max())))

    def turn(self, angle_deg: float) -> np.ndarray:
        """``(4, 4)``: the rotation by ``angle_deg`` about this axis."""
        k = self.direction
        theta = np.radians(angle_deg)
        cross = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
        rotation = np.eye(3) + np.sin(theta) * cross + (1.0 - np.cos(theta)) * cross @ cross
        out = np.eye(4)
        out[:3, :3] = rotation
        out[:3, 3] = self.point - rotation @ self.point
        return out


@dataclass(frozen=True)
class Spin:
    """What the search found.

    Attributes
    ----------
    transform : (4, 4) float64
        The pose, turned or as given.
    turned_deg : float
        The turn applied (0 when the pose stayed).
    axis : Axis
        The target's axis of revolution the turn is about.
    score_before, score_after : float
        Source features on target features (weighted count) before and after.
    rivals_deg : tuple of float
        Other turns of the given pose, best first, that put features on
        features nearly as well (:data:`RIVAL_TURN_SHARE`): the part
        repeats under them, as far as its features tell. Empty for a
        search within a window.
    background : float
        The median turn's score (noise meets features at any turn).
    """

    transform: np.ndarray
    turned_deg: float
    axis: Axis
    score_before: float
    score_after: float
    rivals_deg: tuple[float, ...] = ()
    background: float = 0.0

    @property
    def score(self) -> float:
        """Features on features at the pose returned."""
        return self.score_after if self.turned_deg else self.score_before


def axis_of_revolution(points: np.ndarray, normals: np.ndarray) -> Axis | None:
    """The axis about which ``points`` (``(n, 3)``, unit ``normals``) form a surface of revolution, or None.

    Normals may point either way: the fit and the test use them squared.
    """
    centre = points.mean(axis=0)
    local = points - centre
    rows = np.hstack([np.cross(local, normals), normals])
    moments = rows.T @ rows / len(points)
    a_a, a_b, b_b = moments[:3, :3], moments[:3, 3:], moments[3:, 3:]
    # ā minimises the residual for each a in closed form; what is left is a
    # 3 x 3 eigenproblem in a (|a| = 1). pinv: a plane's normals span one direction.
    b_inv = np.linalg.pinv(b_b)
    reduced = a_a - a_b @ b_inv @ a_b.T
    values, vectors = np.linalg.eigh(0.5 * (reduced + reduced.T))
    if not np.isfinite(values).all() or values[1] <= 0:
        return None
    direction = vectors[:, 0] / np.linalg.norm(vectors[:, 0])
    a_bar = -b_inv @ a_b.T @ direction
    # The velocity a × p + ā vanishes on the axis: a × c = -ā, so c = a × ā (|a| = 1).
    point = centre + np.cross(direction, a_bar)
    gap = float(max(values[0], 0.0) / values[1])
    axis = Axis(direction=direction, point=point, share=0.0, gap=gap)
    share = float(1.0 - axis.off_surface(points, normals).mean())
    return Axis(direction=direction, point=point, share=share, gap=gap)


def part_axis(target_points: np.ndarray, target_normals: np.ndarray | None, *,
              seed: int = 0) -> Axis | None:
    """The target's axis of revolution, or None when it is not a surface of revolution.

    Fitted (:func:`axis_of_revolution`) once per registration, on the subset
    of at most :data:`MAX_POINTS` target points that :func:`spin_about_axis`
    draws with the same ``seed``. It qualifies when :data:`REVOLUTION_SHARE`
    of those points lie on it and its :data:`AXIS_GAP` is met.

    Parameters
    ----------
    target_points : (m, 3) float
    target_normals : (m, 3) float or None
        Unit normals, either sign; None (no surface to fit): no axis.
    seed : int
        Seeds the subsampling.

    Returns
    -------
    Axis or None
    """
    if target_normals is None:
        return None
    tgt = random_subset(len(target_points), MAX_POINTS, np.random.default_rng(seed))
    axis = axis_of_revolution(target_points[tgt], target_normals[tgt])
    if axis is None or axis.share < REVOLUTION_SHARE or axis.gap > AXIS_GAP:
        return None
    return axis


def spin_about_axis(source_points: np.ndarray, source_normals: np.ndarray, target_points: np.ndarray,
                    target_normals: np.ndarray, transform: np.ndarray, *, axis: Axis,
                    distance: float, oriented: bool = True, seed: int = 0,
                    window_deg: float | None = None) -> Spin:
    """Turn ``transform`` (SOURCE to TARGET) about the target's axis to where the features agree.

    Parameters
    ----------
    source_points, source_normals : (n, 3) float
        The source, in its own frame; outward unit normals.
    target_points, target_normals : (m, 3) float
        The target likewise.
    transform : (4, 4) float
        The pose ICP found.
    axis : Axis
        The target's axis of revolution (:func:`part_axis`).
    distance : float
        Feature points pair within this distance (the inlier distance).
    oriented : bool
        Both clouds' normals point outwards; False: pairs may face either way.
    seed : int
        Seeds the subsampling (the same draws as :func:`part_axis`'s, then the source's).
    window_deg : float, optional
        Search only turns within this of the pose (default: all round).

    Returns
    -------
    Spin
    """
    transform = np.asarray(transform, dtype=np.float64)
    rng = np.random.default_rng(seed)
    tgt = random_subset(len(target_points), MAX_POINTS, rng)
    tgt_points, tgt_normals = target_points[tgt], target_normals[tgt]
    unchanged = Spin(transform, 0.0, axis, 0.0, 0.0)
    src = random_subset(len(source_points), MAX_POINTS, rng)
    moved = source_points[src] @ transform[:3, :3].T + transform[:3, 3]
    moved_normals = source_normals[src] @ transform[:3, :3].T
    src_feature = axis.off_surface(moved, moved_normals)
    tgt_feature = axis.off_surface(tgt_points, tgt_normals)
    if src_feature.sum() < MIN_FEATURES or tgt_feature.sum() < MIN_FEATURES:
        return unchanged
    pick = random_subset(int(src_feature.sum()), MAX_FEATURES, rng)
    features = _Features(moved[src_feature][pick], moved_normals[src_feature][pick],
                         tgt_points[tgt_feature], tgt_normals[tgt_feature], distance, oriented)
    coarse = np.arange(0.0, 360.0, STEP_DEG)
    if window_deg is not None:
        coarse = coarse[(coarse <= window_deg) | (coarse >= 360.0 - window_deg)]
    scores = features.scores([axis.turn(t) for t in coarse])
    background = float(np.median(scores)) if window_deg is None else 0.0
    best = float(coarse[int(np.argmax(scores))])
    fine = best + np.arange(-STEP_DEG, STEP_DEG + 1e-9, FINE_STEP_DEG)
    fine_scores = features.scores([axis.turn(t) for t in fine])
    angle = float(fine[int(np.argmax(fine_scores))])
    before, after = float(scores[0]), float(fine_scores.max())
    angle = (angle + 180.0) % 360.0 - 180.0
    # Noise makes features too, and they meet target features at every turn
    # alike: only what stands above the typical turn's score is a match.
    # About a refitted pose (a window) any clear gain is the turn ICP let drift.
    gain = TURN_GAIN if window_deg is None else 1.0
    least = MIN_GAIN_POINTS if window_deg is None else WINDOW_GAIN_POINTS
    if after - background < gain * max(before - background, 0.0) or after - before < least:
        logger.debug("spin: axis kept (features %.1f at the pose, %.1f at %.1f°)", before, after, angle)
        rivals = () if window_deg is not None else _rival_turns(coarse, scores, 0.0, background)
        return Spin(transform, 0.0, axis, before, before, rivals, background)
    logger.debug("spin: a turn of %.2f° about the part's axis puts features on features (%.1f -> %.1f)",
                 angle, before, after)
    rivals = () if window_deg is not None else _rival_turns(coarse, scores, angle, background)
    return Spin(axis.turn(angle) @ transform, angle, axis, before, after, rivals, background)


def _apart(a_deg: float, b_deg: float) -> float:
    """The angle between two turns about one axis, in [0, 180]."""
    return abs((a_deg - b_deg + 180.0) % 360.0 - 180.0)


def _rival_turns(turns_deg: np.ndarray, scores: np.ndarray, chosen_deg: float, background: float,
                 ) -> tuple[float, ...]:
    """Turns other than ``chosen_deg`` (in [-180, 180), best first) that are peaks of ``scores`` nearly as high as the best.

    ``turns_deg`` (t,) is the coarse, evenly spaced circle searched, from
    the pose as given; at most :data:`MAX_RIVAL_TURNS`. None where the
    features stand no clearer than :data:`MIN_GAIN_POINTS` above the
    median turn anywhere: nothing repeats that is not there.
    """
    top = float(scores.max()) - background
    if not top >= MIN_GAIN_POINTS:
        return ()
    peak = (scores >= np.roll(scores, 1)) & (scores >= np.roll(scores, -1))
    strong = peak & (scores - background >= RIVAL_TURN_SHARE * top)
    order = np.flatnonzero(strong)[np.argsort(-scores[strong], kind="stable")]
    out: list[float] = []
    for i in order:
        angle = (float(turns_deg[i]) + 180.0) % 360.0 - 180.0
        if _apart(angle, chosen_deg) > DISTINCT_DEG and all(_apart(angle, o) > DISTINCT_DEG for o in out):
            out.append(angle)
    return tuple(out[:MAX_RIVAL_TURNS])


def turned_best(final: list[tuple[Candidate, PoseScore]], axis: Axis | None,
                source: tuple[np.ndarray, np.ndarray | None], target: tuple[np.ndarray, np.ndarray | None],
                refit: Callable[[np.ndarray], tuple[Candidate, PoseScore]], *, inlier: float,
                oriented: bool, seed: int, keep_unturned: bool = False,
                free: Callable[[], tuple[SeenThrough | None, SeenThrough | None]] | None = None,
                ) -> list[tuple[Candidate, PoseScore]]:
    """The registration's winner turned about the part's axis where its features say (:func:`spin_about_axis`).

    ``axis`` is the target's (:func:`part_axis`); None (not a surface of
    revolution) changes nothing. ``source`` and ``target`` are the raw
    ``(points, normals)``; without normals on either nothing changes
    either. ``refit`` runs ICP from a pose and scores it as the winner was
    scored: the axis is known to a fraction of a degree and of a millimetre,
    so a large turn about it leaves the rest of the pose to be fitted again;
    then the turn is searched once more about the refitted pose, which ICP
    may have let drift back a little. The turned pose is kept only when
    what it overlaps fits about as closely (:data:`KEEP_RMSE`,
    :data:`KEEP_FITNESS`); the other poses that are it turned about the
    axis are dropped, the features having decided between them. Turns the
    features cannot tell from the winner (:data:`RIVAL_TURN_SHARE`: the
    part repeats under them as far as they see) are refitted and listed
    after it, so that the registration says it is ambiguous and change
    detection judges them by what each contradicts.

    With ``keep_unturned`` (one side is a model's sample), the winner as
    ICP left it is listed too when the features turn it, marked
    ``overruled``: against a model, change detection measures every point
    against exact surface and tells a wrong turn from the right one
    reliably. Scan to scan it does not: a turn 105° off, laying more of
    the scan where the other has no data, left 264 of distance past the
    level of detection against the features' pose's 2,163 (a stepped
    shaft 105 x Ø62), so there the features' decision stands.

    ``free`` gives the two clouds' seen-through space (either may be None)
    when asked: turns the lines of sight contradict clearly less than the
    winner (:func:`core.registration.turn_evidence.least_contradicted_turns`:
    a cross hole whose walls the features missed, its mouth seen) are
    refitted and offered as rivals too, marked ``sighted`` (a rival turn the
    features offered already is marked so). One wins outright when it beats
    the pose it would replace by :data:`OVERRULE_FEWER_POINTS`
    (:meth:`~core.registration.turn_evidence.QuietTurns.beats`): ICP's pose
    where the features are too weak to judge, or scan to scan, both scans'
    lines speaking, the features' own turn; that pose is then the
    ``overruled`` rival. With neither features nor lines of sight to tell,
    the turn that lays :data:`OVERLAP_GAIN` more of the source on the target
    wins (:func:`~core.registration.turn_evidence.most_overlapping_turn`).

    Returns
    -------
    list of (Candidate, PoseScore)
        ``final`` with its first pose turned, or as given, and its rival
        turns; the rest best first.
    """
    (src_points, src_normals), (tgt_points, tgt_normals) = source, target
    if axis is None or src_normals is None or tgt_normals is None:
        return final
    best, best_score = final[0]
    spin = spin_about_axis(src_points, src_normals, tgt_points, tgt_normals, best.transform, axis=axis,
                           distance=inlier, oriented=oriented, seed=seed)
    top = max(spin.score - spin.background, 0.0)
    # Features too few to judge a turn by (a few cross-hole walls seen at a
    # grazing angle): the half turn, the commonest repeat of a turned part
    # (pairs of holes or flats, a keyway's two ends), is offered anyway.
    weak = top < MIN_GAIN_POINTS
    starts = [(f"{best.name}-turned{t:+.0f}", axis.turn(t) @ best.transform)
              for t in _with_half_turn(spin.rivals_deg, weak)]
    # End over end: a part whose two ends look alike (plain faces, the same
    # chamfer) fits the surface as well either way up; its features decide,
    # turned as they best agree.
    flipped = _end_over_end(axis, tgt_points) @ best.transform
    flip = spin_about_axis(src_points, src_normals, tgt_points, tgt_normals, flipped, axis=axis,
                           distance=inlier, oriented=oriented, seed=seed)
    if weak or flip.score - spin.background >= RIVAL_TURN_SHARE * top:
        starts.append((f"{best.name}-end-over-end", flip.transform))
        # And its own rival turns (found from the flipped pose, applied after its best turn).
        starts += [(f"{best.name}-end-over-end-turned{t:+.0f}", axis.turn(t) @ flip.transform)
                   for t in _with_half_turn(tuple(r - flip.turned_deg for r in flip.rivals_deg), weak)]
    sighted: dict[str, float] = {}  # name: its turn
    quiet = QuietTurns()
    if free is not None:
        quiet = least_contradicted_turns(axis.turn, src_points, tgt_points, best.transform, free(), seed=seed)
        # A turn the features offered already is that rival, now sighted too.
        offered = dict(zip(_with_half_turn(spin.rivals_deg, weak), starts, strict=False))
        for t in quiet.turns_deg:
            if _apart(t, 0.0) <= DISTINCT_DEG or _apart(t, spin.turned_deg) <= DISTINCT_DEG:
                continue
            same = [start for o, start in offered.items() if _apart(t, o) <= DISTINCT_DEG]
            if same:
                sighted[same[0][0]] = t
                continue
            name = f"{best.name}-sighted{t:+.0f}"
            starts.append((name, axis.turn(t) @ best.transform))
            sighted[name] = t
            offered[t] = starts[-1]
    rivals = []
    for name, start in starts:
        rival, rival_score = refit(start)
        # A turn the lines of sight offered may overlap less (scan to scan,
        # ICP's pose lays the two scans' unseen undersides together): what it
        # overlaps must fit as closely, as for a turn the features make.
        fits = (rival_score.score >= RIVAL_FIT_RATIO * best_score.score
                or (name in sighted and rival_score.rmse <= KEEP_RMSE * best_score.rmse
                    and rival_score.fitness >= KEEP_FITNESS * best_score.fitness))
        if fits:
            rivals.append((Candidate(name, rival.transform, sighted=name in sighted), rival_score))
    if rivals:
        logger.info("spin: the features cannot tell %s from the winner", ", ".join(c.name for c, _ in rivals))
    if spin.turned_deg == 0.0:
        winner = None
        clear = _clearly_quieter(rivals, sighted, quiet, 0.0)
        # Features too few to say how the part is turned leave ICP's turn to
        # chance, or worse: scan to scan it lays the two scans' unseen
        # undersides together. Then a turn the lines of sight clearly prefer
        # wins, and ICP's pose is the overruled rival; scan to scan (both
        # sides speaking) it wins over the features' pose too.
        if clear and (weak or quiet.two_sided):
            winner = clear[0]
            logger.info("spin: %s puts %d tested points into seen-through space, the pose as fitted %d: "
                        "turned", winner[0].name, quiet.count(sighted[winner[0].name]), quiet.count(0.0))
        elif weak:
            # Nothing tells the turn: the one that leaves the least without
            # the other's data (turn_evidence.most_overlapping_turn).
            overlap = most_overlapping_turn(axis.turn, src_points, tgt_points, best.transform, inlier, seed=seed)
            if overlap.share - overlap.given >= OVERLAP_GAIN and abs(overlap.turn_deg) > DISTINCT_DEG:
                candidate, score = refit(axis.turn(overlap.turn_deg) @ best.transform)
                if score.rmse <= KEEP_RMSE * best_score.rmse:
                    winner = (Candidate(f"{best.name}-overlap{overlap.turn_deg:+.0f}", candidate.transform), score)
                    logger.info("spin: no features to turn by; a turn of %.0f° lays %.1f%% of the points on the "
                                "other's against %.1f%%", overlap.turn_deg, 100 * overlap.share,
                                100 * overlap.given)
        if winner is not None:
            return _overruling(winner, rivals, [(Candidate(f"{best.name}-unturned", best.transform,
                                                           overruled=True), best_score)], final[1:], axis)
        return _with_rivals(final[0], rivals, final[1:])
    candidate, score = refit(spin.transform)
    again = spin_about_axis(src_points, src_normals, tgt_points, tgt_normals, candidate.transform,
                            axis=axis, distance=inlier, oriented=oriented, seed=seed,
                            window_deg=2.0 * STEP_DEG)
    if again.turned_deg != 0.0:
        candidate, score = refit(again.transform)
    # Turned, the scan may lay less of itself on the target (surface the
    # target never saw comes into view: the share is no guide), but what
    # it lays there must fit as closely.
    if score.rmse > KEEP_RMSE * best_score.rmse or score.fitness < KEEP_FITNESS * best_score.fitness:
        logger.info("spin: the turn by %.1f° fits the surface worse (rmse %.4g against %.4g, overlap "
                    "%.0f%% against %.0f%%); kept", spin.turned_deg, score.rmse, best_score.rmse,
                    100 * score.fitness, 100 * best_score.fitness)
        return _with_rivals(final[0], rivals, final[1:])
    logger.info("spin: turned %.2f° about the part's axis (features on features %.1f -> %.1f; rmse %.4g "
                "against %.4g)", spin.turned_deg + again.turned_deg, spin.score_before,
                again.score_after if again.turned_deg else spin.score_after, score.rmse, best_score.rmse)
    # The other poses that differ from it by a turn about the axis are ICP's
    # drift, which the features have just decided against; others stay.
    others = [(c, s) for c, s in final[1:] if not _turn_about(axis, c.transform, candidate.transform)]
    # The pose as ICP left it stays as a rival: the features are a percent or
    # two of the points and can agree best at a wrong turn (a flanged shaft's
    # bolt holes, the true pose 0.24° off scoring 0.6 against 12 for a turn of
    # 166°). It fits the surface as well, so the registration says it is
    # ambiguous and change detection keeps it if it contradicts clearly less
    # (RIVAL_SHARE); only against a model (see the docstring).
    unturned = [(Candidate(f"{best.name}-unturned", best.transform, overruled=True), best_score)]
    # Scan to scan, where both scans' lines of sight put a turn's surfaces
    # clearly less in each other's seen-through space than the features'
    # turn does, the lines of sight win: grazing normals in a groove made
    # features agreeing 82° off on an unchanged shaft whose cross hole's
    # mouths the lines of sight put together.
    clear = _clearly_quieter(rivals, sighted, quiet, spin.turned_deg) if quiet.two_sided else []
    if clear:
        logger.info("spin: %s puts %d tested points into seen-through space, the features' turn %d: turned",
                    clear[0][0].name, quiet.count(sighted[clear[0][0].name]), quiet.count(spin.turned_deg))
        featured = (Candidate(f"{best.name}-featured", candidate.transform, overruled=True), score)
        return _overruling(clear[0], rivals, [featured, *(unturned if keep_unturned else [])], others, axis)
    if keep_unturned:
        rivals.extend(unturned)
    return _with_rivals((Candidate(best.name, candidate.transform), score), rivals, others)


def _clearly_quieter(rivals: list[tuple[Candidate, PoseScore]], sighted: dict[str, float], quiet: QuietTurns,
                     than_deg: float) -> list[tuple[Candidate, PoseScore]]:
    """The sighted rivals whose turns clearly beat the turn ``than_deg`` (:meth:`QuietTurns.beats`), least first."""
    clear = [(c, sc) for c, sc in rivals
             if c.name in sighted and quiet.beats(sighted[c.name], than_deg, OVERRULE_FEWER_POINTS)]
    return sorted(clear, key=lambda pair: quiet.count(sighted[pair[0].name]))


def _overruling(winner: tuple[Candidate, PoseScore], rivals: list[tuple[Candidate, PoseScore]],
                overruled: list[tuple[Candidate, PoseScore]], others: list[tuple[Candidate, PoseScore]],
                axis: Axis) -> list[tuple[Candidate, PoseScore]]:
    """``winner`` first; the other rivals and the ``overruled`` poses after it; other poses that are not it turned."""
    rest = [r for r in rivals if r[0] is not winner[0]] + overruled
    return _with_rivals(winner, rest, [(c, sc) for c, sc in others
                                       if not _turn_about(axis, c.transform, winner[0].transform)])


def _with_half_turn(turns_deg: tuple[float, ...], weak: bool) -> tuple[float, ...]:
    """``turns_deg``, and half a turn when the features were too ``weak`` to offer it."""
    if weak and all(_apart(t, 180.0) > DISTINCT_DEG for t in turns_deg):
        return (*turns_deg, 180.0)
    return turns_deg


def _end_over_end(axis: Axis, target_points: np.ndarray) -> np.ndarray:
    """``(4, 4)``: half a turn about a line across the axis, through the middle of the target's extent along it."""
    d = axis.direction
    along = (target_points - axis.point) @ d
    centre = axis.point + d * 0.5 * (float(along.min()) + float(along.max()))
    helper = np.array([1.0, 0.0, 0.0]) if abs(d[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    across = np.cross(d, helper)
    across /= np.linalg.norm(across)
    rotation = 2.0 * np.outer(across, across) - np.eye(3)
    out = np.eye(4)
    out[:3, :3] = rotation
    out[:3, 3] = centre - rotation @ centre
    return out


def _with_rivals(winner: tuple[Candidate, PoseScore], rivals: list[tuple[Candidate, PoseScore]],
                 others: list[tuple[Candidate, PoseScore]]) -> list[tuple[Candidate, PoseScore]]:
    """The winner first, then its rival turns and the other poses best first, none twice."""
    rest = sorted([*rivals, *others], key=lambda pair: -pair[1].score)
    return distinct([winner, *rest])


def settled(final: list[tuple[Candidate, PoseScore]], axis: Axis | None,
            source: tuple[np.ndarray, np.ndarray | None], target: tuple[np.ndarray, np.ndarray | None],
            *, inlier: float, oriented: bool, seed: int) -> list[tuple[Candidate, PoseScore]]:
    """The winner's turn about the axis searched once more near it, after the full-resolution polish.

    The polish is ICP too and lets a turned part drift a few degrees about
    its axis; a turn that small moves the surface by hundredths of a
    millimetre through any error of the axis, so it is applied without a
    refit (the scores stay the polish's). ``axis`` is the one
    :func:`turned_best` turned about (:func:`part_axis`); None changes nothing.
    """
    (src_points, src_normals), (tgt_points, tgt_normals) = source, target
    if axis is None or src_normals is None or tgt_normals is None:
        return final
    best, best_score = final[0]
    spin = spin_about_axis(src_points, src_normals, tgt_points, tgt_normals, best.transform, axis=axis,
                           distance=inlier, oriented=oriented, seed=seed, window_deg=2.0 * STEP_DEG)
    if spin.turned_deg == 0.0:
        return final
    logger.info("spin: the polished pose turned back %.2f° about the part's axis", spin.turned_deg)
    return [(dataclasses.replace(best, transform=spin.transform), best_score), *final[1:]]


def _turn_about(axis: Axis, pose: np.ndarray, other: np.ndarray) -> bool:
    """Whether ``pose`` is ``other`` turned about ``axis`` (the rotation between them is about it)."""
    relative = pose[:3, :3] @ other[:3, :3].T
    cosine = np.clip((np.trace(relative) - 1.0) / 2.0, -1.0, 1.0)
    if np.degrees(np.arccos(cosine)) < DISTINCT_DEG:
        return True
    # A rotation's axis is its eigenvector of eigenvalue 1 (at any angle, 180° included).
    values, vectors = np.linalg.eig(relative)
    direction = np.real(vectors[:, int(np.argmin(np.abs(values - 1.0)))])
    direction /= np.linalg.norm(direction)
    return abs(float(direction @ axis.direction)) > float(np.cos(np.radians(SAME_AXIS_DEG)))


class _Features:
    """Source feature points (already posed) against the target's, scored per turn."""

    def __init__(self, points: np.ndarray, normals: np.ndarray, target_points: np.ndarray,
                 target_normals: np.ndarray, distance: float, oriented: bool) -> None:
        self.points, self.normals = points, normals
        self.oriented = oriented
        self.target_normals = target_normals
        self.tree = KDTree(target_points)
        self.distance = float(distance)

    def scores(self, turns: list[np.ndarray]) -> np.ndarray:
        """``(t,)``: per turn, the source features within ``distance`` of a target feature facing the same way, Gaussian-weighted.

        All turns go to the tree in one query (it runs on every core).
        """
        rotations = np.stack([t[:3, :3] for t in turns])
        shifts = np.stack([t[:3, 3] for t in turns])
        points = np.einsum("tij,nj->tni", rotations, self.points) + shifts[:, None, :]
        normals = np.einsum("tij,nj->tni", rotations, self.normals)
        found, index = self.tree.query(points.reshape(-1, 3), distance_upper_bound=2.0 * self.distance)
        near = np.isfinite(found)
        cosine = np.zeros(len(found))
        cosine[near] = np.einsum("ij,ij->i", normals.reshape(-1, 3)[near], self.target_normals[index[near]])
        facing = near & ((cosine if self.oriented else np.abs(cosine)) > FACING_COS)
        weight = np.where(facing, np.exp(-0.5 * (np.where(near, found, 0.0) / self.distance) ** 2), 0.0)
        return weight.reshape(len(turns), -1).sum(axis=1)
