"""Which turns of a turned part about its axis the lines of sight contradict least.

The spin search (:mod:`core.registration.spin`) turns a turned part to
where its features (points whose normals break the symmetry) agree. A
cross hole whose walls the scanner saw at a grazing angle, or not at all,
leaves too few features to decide by: an unchanged shaft 109 x Ø49 with one
cross hole gave 0 features on features at any turn, and ICP left it 9° off
against its model (a false "added" region of 79 mm³ where the scan's skin
lay over the model's hole) and 82° off against its earlier scan.

The hole's *mouth* still tells. A scanner looked into it, and a pose that
lays the other cloud's skin over that mouth puts surface where a line of
sight passed (:mod:`core.registration.evidence`); the right turn puts the
two mouths together and nothing there. So every turn about the axis is
scored by the points it puts into space the other cloud's scanner looked
through.

A real change contradicts too, and a turn that lays it on surface the
other scan never saw hides it: scan to scan, a pawn's pocket (146
contradicted points in the true pose, 10 at a turn of 28°) and a glued blob
were turned away that way. A change contradicts on one side only
(material added stands where the old scan looked through; material removed
leaves the old surface where the new scan looked through), a feature out
of place on both: each scan's skin lies over the other's hole. So between
two scans a turn beats another only when it clears both sides, not only
the sum (:meth:`QuietTurns.beats`). Against a model's sample (no lines of
sight of its own) the scan's side speaks alone, and change detection,
measuring every point against exact surface, judges what is offered.
Only turns that clearly beat the pose given are returned
(:func:`core.registration.spin.turned_best` offers them as rivals).
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage

from core.points.sampling import random_subset
from core.registration.evidence import SeenThrough, contradicted_sides
from core.registration.search import DISTINCT_DEG

logger = logging.getLogger(__name__)

#: Turns are scored every this many degrees (the refit finds the rest).
STEP_DEG = 2.0
#: Points of each cloud tested at most (a random subset).
MAX_TESTED = 20_000
#: A turn is offered when it puts at most this share of the given pose's
#: contradicted points into seen-through space...
QUIET_SHARE = 0.5
#: ...and at least this many fewer of the tested points (noise at cells the
#: grid cannot resolve, the rim of a hole, is a few points at any turn).
MIN_FEWER_POINTS = 6
#: Between two scans, the side that clears less must clear at least this
#: share of what the other clears: a feature out of place lays each scan's
#: skin over the other's hole about alike (drops balanced 0.6-0.98 on a
#: shaft's blind cross hole, tests/test_turn_evidence.py), a change hidden
#: on surface the other scan never saw clears its own side (a ball carve on
#: a plain shaft: 38 points on one side, 7 of noise on the other, 0.18).
BALANCE_SHARE = 1.0 / 3.0
#: At most this many turns are offered.
MAX_TURNS = 2
#: Source points tested for overlap at most (a random subset), and the
#: most cells of the grid the target is binned on.
OVERLAP_TESTED = 10_000
OVERLAP_MAX_CELLS = 16_000_000


def contradicted_by_turn(turn: Callable[[float], np.ndarray], turns_deg: np.ndarray, source: np.ndarray,
                         target: np.ndarray, transform: np.ndarray,
                         free: tuple[SeenThrough | None, SeenThrough | None]) -> np.ndarray:
    """Points each turn puts into the other cloud's seen-through space, ``(t, 2)`` counts.

    Parameters
    ----------
    turn : callable
        ``turn(angle_deg)`` gives the ``(4, 4)`` rotation about the part's
        axis in the target's frame (:meth:`core.registration.spin.Axis.turn`).
    turns_deg : (t,) float
    source, target : (n, 3), (m, 3) float
        Points of each cloud in its own frame (subsets will do).
    transform : (4, 4) float
        The pose (SOURCE to TARGET) the turns are applied after.
    free : (SeenThrough or None, SeenThrough or None)
        The source's and the target's seen-through space, each in its own
        frame; a side without one counts 0.

    Returns
    -------
    counts : (t, 2) int64
        Per turn: source points in the target's seen-through space, and
        target points in the source's.
    """
    return contradicted_sides([turn(float(angle)) @ transform for angle in turns_deg], source, target, free)


@dataclass(frozen=True)
class QuietTurns:
    """What the lines of sight said of the turns about a part's axis.

    Attributes
    ----------
    profile : (t, 2) int64
        Every :data:`STEP_DEG` from the given pose: the two sides' counts
        (:func:`contradicted_by_turn`). Empty when no side could speak.
    turns_deg : tuple of float
        Turns (degrees in [-180, 180)) that clearly beat the given pose
        (:meth:`beats`), least contradicted first.
    two_sided : bool
        Both clouds had seen-through space.
    """

    profile: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), dtype=np.int64))
    turns_deg: tuple[float, ...] = ()
    two_sided: bool = False

    def sides(self, angle_deg: float) -> np.ndarray:
        """``(2,)``: the two sides' counts at the step nearest ``angle_deg``."""
        return self.profile[round((angle_deg % 360.0) / STEP_DEG) % len(self.profile)]

    def count(self, angle_deg: float) -> int:
        """Both sides' counts together at the step nearest ``angle_deg`` (0 with no profile)."""
        return int(self.sides(angle_deg).sum()) if len(self.profile) else 0

    def beats(self, angle_deg: float, than_deg: float, fewer: int) -> bool:
        """Whether the turn ``angle_deg`` is clearly less contradicted than ``than_deg``.

        Both sides together at most :data:`QUIET_SHARE` of the other turn's
        and ``fewer`` under it; where both sides speak, each side so by
        half of ``fewer`` and by at least :data:`BALANCE_SHARE` of the
        other side's drop: a feature put right clears both sides about
        alike, a change hidden on surface the other scan never saw only its
        own (a pawn's pocket: 142 points on one side, 4 on the other, in the
        pose it was turned from).
        """
        if not len(self.profile):
            return False
        a, b = self.sides(angle_deg), self.sides(than_deg)
        if self.two_sided:
            drop = b - a
            return bool(np.all(a <= QUIET_SHARE * b) and np.all(drop >= 0.5 * fewer)
                        and drop.min() >= BALANCE_SHARE * drop.max())
        total_a, total_b = int(a.sum()), int(b.sum())
        return total_a <= QUIET_SHARE * total_b and total_b - total_a >= fewer


def least_contradicted_turns(turn: Callable[[float], np.ndarray], source: np.ndarray, target: np.ndarray,
                             transform: np.ndarray, free: tuple[SeenThrough | None, SeenThrough | None], *,
                             seed: int = 0) -> QuietTurns:
    """The turns about the axis that the lines of sight contradict clearly less than ``transform`` itself.

    See :func:`contradicted_by_turn` for the arguments; at most
    :data:`MAX_TESTED` points of each cloud are tested. The turns that
    beat the given pose (:meth:`QuietTurns.beats` by
    :data:`MIN_FEWER_POINTS`) form runs round the circle; each run offers
    its least contradicted turn (the middle of a tie: a hole's mouth
    matches over a few steps), at least ``DISTINCT_DEG`` from the pose, at
    most :data:`MAX_TURNS` of them. Nothing when neither side has
    seen-through space.
    """
    if free[0] is None and free[1] is None:
        return QuietTurns()
    rng = np.random.default_rng(seed)
    source = np.asarray(source, dtype=np.float64)[random_subset(len(source), MAX_TESTED, rng)]
    target = np.asarray(target, dtype=np.float64)[random_subset(len(target), MAX_TESTED, rng)]
    turns = np.arange(0.0, 360.0, STEP_DEG)
    profile = contradicted_by_turn(turn, turns, source, target, transform, free)
    judged = QuietTurns(profile=profile, two_sided=free[0] is not None and free[1] is not None)
    counts = profile.sum(axis=1)
    quiet = np.array([judged.beats(float(t), 0.0, MIN_FEWER_POINTS) for t in turns])
    found: list[tuple[int, float]] = []
    for run in _runs(quiet):
        least = run[counts[run] == counts[run].min()]
        angle = (float(turns[least[len(least) // 2]]) + 180.0) % 360.0 - 180.0
        if abs(angle) > DISTINCT_DEG:
            found.append((int(counts[run].min()), angle))
    found.sort()
    found = found[:MAX_TURNS]
    for _, angle in found:
        logger.debug("lines of sight: a turn of %.0f° contradicts %s points against the pose's %s",
                     angle, judged.sides(angle).tolist(), profile[0].tolist())
    return dataclasses.replace(judged, turns_deg=tuple(a for _, a in found))


@dataclass(frozen=True)
class Overlap:
    """How much of the source a turn lays on the target.

    Attributes
    ----------
    given : float
        Share of the tested source points within the distance of a target
        point in the pose as given.
    turn_deg : float
        The turn (degrees in [-180, 180)) that lays the most there.
    share : float
        Its share.
    """

    given: float
    turn_deg: float
    share: float


def most_overlapping_turn(turn: Callable[[float], np.ndarray], source: np.ndarray, target: np.ndarray,
                          transform: np.ndarray, distance: float, *, seed: int = 0) -> Overlap:
    """The turn about the axis that lays the most source points near target points.

    Where nothing tells how a part is turned (no features, no lines of
    sight against any turn), the turn that leaves the least of either scan
    without the other's data lets change detection compare the most: an
    unchanged vase is the same at every turn, but a glued blob turned onto
    surface the other scan never saw is not found at all. Near is within
    ``distance`` (to a cell of that size: the target's points are binned,
    and a point counts when its cell or a neighbouring one holds one).

    Parameters
    ----------
    turn, source, target, transform
        As for :func:`contradicted_by_turn`; at most :data:`OVERLAP_TESTED`
        source points are tested.
    distance : float
        The registration's inlier distance.
    seed : int
        Seeds the subset.
    """
    rng = np.random.default_rng(seed)
    source = np.asarray(source, dtype=np.float64)[random_subset(len(source), OVERLAP_TESTED, rng)]
    target = np.asarray(target, dtype=np.float64)
    lo, hi = target.min(axis=0), target.max(axis=0)
    cell = max(float(distance), float(np.prod(hi - lo)) ** (1.0 / 3.0) / OVERLAP_MAX_CELLS ** (1.0 / 3.0))
    lower = lo - 2.0 * cell
    shape = np.floor((hi - lower) / cell).astype(np.int64) + 3
    occupied = np.zeros(tuple(shape), dtype=bool)
    index = np.floor((target - lower) / cell).astype(np.int64)
    occupied[index[:, 0], index[:, 1], index[:, 2]] = True
    occupied = ndimage.binary_dilation(occupied, structure=np.ones((3, 3, 3), dtype=bool))
    turns = np.arange(0.0, 360.0, STEP_DEG)
    shares = np.zeros(len(turns))
    for i, angle in enumerate(turns):
        pose = turn(float(angle)) @ transform
        at = np.floor((source @ pose[:3, :3].T + pose[:3, 3] - lower) / cell).astype(np.int64)
        inside = np.all((at >= 0) & (at < shape), axis=1)
        hit = np.zeros(len(at), dtype=bool)
        hit[inside] = occupied[at[inside, 0], at[inside, 1], at[inside, 2]]
        shares[i] = hit.mean()
    best = np.flatnonzero(shares == shares.max())
    # A plateau (the same share over several steps): its middle, unless it wraps round.
    pick = int(best[len(best) // 2]) if best[-1] - best[0] == len(best) - 1 else int(best[0])
    angle = (float(turns[pick]) + 180.0) % 360.0 - 180.0
    return Overlap(given=float(shares[0]), turn_deg=angle, share=float(shares[pick]))


def _runs(mask: np.ndarray) -> list[np.ndarray]:
    """Index arrays of the runs of True in a circular ``(t,)`` mask (a run may wrap round)."""
    n = len(mask)
    if mask.all():
        return [np.arange(n)]
    start = int(np.flatnonzero(~mask)[0])  # begin just after a False, so no run is cut at the seam
    order = (np.arange(n) + start) % n
    runs: list[np.ndarray] = []
    current: list[int] = []
    for i in order:
        if mask[i]:
            current.append(int(i))
        elif current:
            runs.append(np.array(current))
            current = []
    if current:
        runs.append(np.array(current))
    return runs

