"""Evidence that tells near-symmetric poses apart: lines of sight and facing normals.

A chamfered block scanned once standing on its bottom and once on its top
fits itself best upside down: the flat bottom of one scan lies neatly on
the flat top of the other, while the right pose overlaps only on the
sides. Distances alone cannot see what is wrong with that. The scanner
can: a range scanner's line of sight from the sensor to a point crossed
nothing solid (:mod:`core.points.freespace`), so every point the other scan
puts into space this scan *looked through* contradicts the pose. Upside
down, the first scan's flat bottom fills the pockets and bores the second
scan looked into, and the second's boss stands where the first looked
past the top face. In the right pose only a real change (material added
or removed between the scans) lies there.

The table speaks too (:mod:`core.points.table`): a station scan is in the
turntable frame, and while it was taken the space below z = 0 was the
table's. A pose that hangs the other scan's surface below that table (a
plate turned over and sunk half its thickness into it, where it overlaps
the other scan's sides and leaves its faces in space no line of sight
reached) is contradicted there.

Station scans carry each point's sensor position
(:data:`core.types.SENSOR_FIELDS`); files from other software usually do
not, and then this evidence is absent and only the normals speak
(:mod:`core.registration.pairs`).
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from core.points.freespace import LinesOfSight
from core.points.kdtree import KDTree
from core.points.table import table_height
from core.types import PointCloud

logger = logging.getLogger(__name__)

#: Free space is marked on a grid of this many cells across the cloud's
#: bounding diagonal: fine enough for a pocket or a bore of a few per cent
#: of the part, coarse enough to stay within a second or two.
GRID_DIVISIONS = 100
#: Lines of sight are used from this many cells short of their point: the
#: point's own noise and its surface's blur are not free space.
MARGIN_CELLS = 2.0
#: A point within this many cells of the cloud's own points is on its surface,
#: not in the space its lines of sight crossed: a line that grazes a face passes
#: within a cell of the face's other points (an L bracket's base seen at 30°
#: marked 12 % of the right pose's points). One cell, not the margin: a
#: counterbore's step a millimetre high is what tells a channel from itself
#: turned by half a turn.
SURFACE_CELLS = 1.0
#: Each line of sight is followed this many cells back from its point (from
#: :data:`MARGIN_CELLS` on): a wrong pose puts points into the pockets, bores
#: and the space just in front of the other scan's surfaces, a few
#: millimetres deep, not metres out towards the sensor; the cost of a line is
#: its length in cells.
REACH_CELLS = 12.0
#: Lines of sight used at most (a random subset). Every cell a line crosses
#: needs lines from two views, so thinning the lines thins the free space
#: found: a fifth of a 45k-point scan's lines found a quarter of it.
MAX_LINES = 30000
#: Points of each cloud tested against the other's free space at most (a random subset).
MAX_TESTED = 20000
#: A pose is contradicted when its seen-through share (:attr:`PoseEvidence.seen_through`)
#: is over this many times the least contradicted pose's plus :data:`CONTRADICTION_FLOOR`.
#: Measured on unchanged prismatic pairs (bench/generate/parts.py, 45k points, 0.1 mm):
#: 0.1-0.7 % in the right pose (cells at edges the grid cannot resolve), 2.4-23 %
#: turned over or round by 180°.
CONTRADICTION_FACTOR = 2.0
CONTRADICTION_FLOOR = 0.01


@dataclass(frozen=True)
class SeenThrough:
    """Space one cloud's lines of sight crossed, on a grid in that cloud's frame.

    Attributes
    ----------
    lower : (3,) float64
        Centre of the first cell.
    cell : float
        Cell edge (data units).
    free : (g_x, g_y, g_z) bool
        Cells crossed by lines from at least two views
        (:data:`core.points.freespace.MIN_VIEWS`).
    surface : KDTree
        Over the cloud's points.
    table : float or None
        Height of the table top the cloud's part stood on
        (:func:`core.points.table.table_height`), None when the cloud is not
        in a turntable frame: points more than :data:`MARGIN_CELLS` below it
        stand where the table was.
    """

    lower: np.ndarray
    cell: float
    free: np.ndarray
    surface: KDTree
    table: float | None = None

    def share_inside(self, points: np.ndarray) -> float:
        """Share of ``(n, 3)`` points (this cloud's frame) in crossed cells or below its table, off its surface.

        Points on the surface itself never count (:data:`SURFACE_CELLS`).
        """
        if len(points) == 0:
            return 0.0
        return float(self.inside(points).mean())

    def inside(self, points: np.ndarray) -> np.ndarray:
        """``(n,) bool``: which of ``(n, 3)`` points :meth:`share_inside` counts."""
        index = np.rint((points - self.lower) / self.cell).astype(np.int64)
        inside = np.all((index >= 0) & (index < np.array(self.free.shape)), axis=1)
        hit = np.zeros(len(points), dtype=bool)
        i = index[inside]
        hit[inside] = self.free[i[:, 0], i[:, 1], i[:, 2]]
        if self.table is not None:
            hit |= points[:, 2] < self.table - MARGIN_CELLS * self.cell
        if hit.any():
            gap, _ = self.surface.query(points[hit], k=1, distance_upper_bound=SURFACE_CELLS * self.cell)
            hit[np.flatnonzero(hit)[np.isfinite(gap)]] = False
        return hit


def lines_of(cloud: PointCloud, exclude: np.ndarray | None = None, *,
             seed: int = 0) -> LinesOfSight | None:
    """A cloud's lines of sight (its ``view`` field numbering the views), masked points left out.

    At most :data:`MAX_LINES` of them, a random subset picked with ``seed``
    before the lines are built (the whole scan's were built, then thinned).
    None when the cloud does not say where its sensor was.
    """
    sensors = cloud.sensor_positions()
    if sensors is None:
        return None
    points = np.asarray(cloud.points, dtype=np.float64)
    keep = np.ones(len(cloud), dtype=bool) if exclude is None else ~np.asarray(exclude, dtype=bool)
    keep &= np.isfinite(points).all(axis=1) & np.isfinite(sensors).all(axis=1)
    pick = np.flatnonzero(keep)
    if len(pick) > MAX_LINES:
        pick = np.sort(np.random.default_rng(seed).choice(pick, MAX_LINES, replace=False))
    views = cloud.fields.get("view")
    lines = LinesOfSight.of(points[pick], sensors[pick], None if views is None else np.asarray(views)[pick])
    return lines if lines is not None and len(lines.points) else None


def seen_through(lines: LinesOfSight, *, seed: int = 0) -> SeenThrough | None:
    """Where a scan's lines of sight crossed, on a grid over its points (None for a degenerate box).

    ``seed`` picks the subset of lines used (:data:`MAX_LINES`).
    """
    if len(lines.points) > MAX_LINES:
        pick = np.random.default_rng(seed).choice(len(lines.points), MAX_LINES, replace=False)
        lines = LinesOfSight(points=lines.points[pick], sensors=lines.sensors[pick],
                             views=lines.views[pick])
    lo, hi = lines.points.min(axis=0), lines.points.max(axis=0)
    cell = float(np.linalg.norm(hi - lo)) / GRID_DIVISIONS
    if not cell > 0:
        return None
    margin = MARGIN_CELLS * cell
    table = table_height(lines.points, lines.sensors, margin)
    # Each line ends REACH_CELLS back from its point: still free space, just less of it.
    offset = lines.sensors - lines.points
    length = np.linalg.norm(offset, axis=1, keepdims=True)
    shorter = np.minimum(length, REACH_CELLS * cell) / np.maximum(length, 1e-300)
    lines = LinesOfSight(points=lines.points, sensors=lines.points + offset * shorter, views=lines.views)
    # The grid reaches a margin past the points: the other cloud's points in
    # a wrong pose stick out of this one's box.
    axes = [np.arange(a - margin, b + margin + cell, cell) for a, b in zip(lo, hi, strict=True)]
    free = lines.crossed(axes, margin=margin)
    return SeenThrough(lower=np.array([a[0] for a in axes]), cell=cell, free=free,
                       surface=KDTree(lines.points), table=table)


@dataclass(frozen=True)
class PoseEvidence:
    """What the lines of sight say about one pose (source -> target).

    Attributes
    ----------
    source_seen_through : float
        Share of source points the pose puts into space the target's lines of sight crossed.
    target_seen_through : float
        Share of target points in space the source's lines of sight crossed.
    """

    source_seen_through: float
    target_seen_through: float

    @property
    def seen_through(self) -> float:
        """The larger of the two shares: a pose is as wrong as its worse side says.

        A wrong pose may show on one side only: a plate turned over lays its
        flat bottom into the pockets the other scan looked into, while that
        scan's points stay behind the flat face. A real change also speaks
        on one side (material added between the scans stands where the
        reference saw through), in the right pose as in the wrong ones;
        :func:`contradicted` compares the poses with each other, so a change
        smaller than the wrong poses' contradictions rules nothing out.
        """
        return max(self.source_seen_through, self.target_seen_through)


def contradicted(evidence: list[PoseEvidence]) -> list[bool]:
    """Which poses the lines of sight rule out, relative to the least contradicted one."""
    if not evidence:
        return []
    lowest = min(e.seen_through for e in evidence)
    limit = CONTRADICTION_FACTOR * lowest + CONTRADICTION_FLOOR
    return [e.seen_through > limit for e in evidence]


#: At most this many points (poses x tested points) go through a grid at
#: once (:func:`contradicted_sides`): one lookup, and one kd-tree query of
#: the hits, per batch rather than per pose.
BATCH_POINTS = 600_000


def contradicted_sides(transforms: Sequence[np.ndarray], source: np.ndarray, target: np.ndarray,
                       free: tuple[SeenThrough | None, SeenThrough | None]) -> np.ndarray:
    """Per pose, the points each cloud puts into the other's seen-through space, ``(k, 2)`` counts.

    Parameters
    ----------
    transforms : sequence of k (4, 4) float
        Poses, SOURCE to TARGET.
    source, target : (n, 3), (m, 3) float
        Points of each cloud (subsets will do) in their own frames.
    free : (SeenThrough or None, SeenThrough or None)
        The source's and the target's seen-through space, each in its own
        frame; a side without one counts 0.

    Returns
    -------
    counts : (k, 2) int64
        Source points in the target's seen-through space, and target
        points in the source's (:meth:`SeenThrough.inside`).
    """
    source_free, target_free = free
    counts = np.zeros((len(transforms), 2), dtype=np.int64)
    chunk = max(1, BATCH_POINTS // max(len(source), len(target), 1))
    for start in range(0, len(transforms), chunk):
        poses = transforms[start:start + chunk]
        if target_free is not None:
            moved = np.concatenate([source @ pose[:3, :3].T + pose[:3, 3] for pose in poses])
            counts[start:start + len(poses), 0] = target_free.inside(moved).reshape(len(poses), -1).sum(axis=1)
        if source_free is not None:
            moved = np.concatenate([(target - pose[:3, 3]) @ pose[:3, :3] for pose in poses])
            counts[start:start + len(poses), 1] = source_free.inside(moved).reshape(len(poses), -1).sum(axis=1)
    return counts


def pose_evidence(transform: np.ndarray, source: np.ndarray, target: np.ndarray,
                  source_free: SeenThrough, target_free: SeenThrough) -> PoseEvidence:
    """Both clouds' contradictions of ``transform`` (see :class:`PoseEvidence`).

    Parameters
    ----------
    transform : (4, 4) float
    source, target : (n, 3), (m, 3) float
        Points of each cloud (subsets will do) in their own frames.
    source_free, target_free : SeenThrough
    """
    (in_target, in_source), = contradicted_sides([transform], source, target, (source_free, target_free))
    return PoseEvidence(source_seen_through=float(in_target) / len(source) if len(source) else 0.0,
                        target_seen_through=float(in_source) / len(target) if len(target) else 0.0)


@dataclass(frozen=True)
class Weighed:
    """Refined poses after the lines of sight had their say (:func:`weigh`).

    Attributes
    ----------
    evidence : dict of str to PoseEvidence
        By candidate name.
    ruled_out : list of str
        Candidates the evidence contradicted.
    scores : dict of str to float
        The scores the poses had when they were weighed.
    """

    evidence: dict[str, PoseEvidence]
    ruled_out: list[str]
    scores: dict[str, float]


def weigh(poses: list[tuple[str, np.ndarray, float]], source: np.ndarray, target: np.ndarray,
          source_lines: LinesOfSight, target_lines: LinesOfSight, *, seed: int = 0,
          free: tuple[SeenThrough | None, SeenThrough | None] | None = None) -> Weighed:
    """Each named pose's :class:`PoseEvidence`, and which of them it rules out.

    Parameters
    ----------
    poses : list of (name, (4, 4) transform, score)
    source, target : (n, 3), (m, 3) float
        Points of each cloud (random subsets of at most :data:`MAX_TESTED` are used).
    source_lines, target_lines : LinesOfSight
    free : (SeenThrough or None, SeenThrough or None), optional
        The two lines' :func:`seen_through` grids with this ``seed``, if made already.
    """
    source_free, target_free = free if free is not None else (seen_through(source_lines, seed=seed),
                                                              seen_through(target_lines, seed=seed))
    scores = {name: score for name, _, score in poses}
    if source_free is None or target_free is None:
        return Weighed({}, [], scores)
    rng = np.random.default_rng(seed)
    source, target = (p if len(p) <= MAX_TESTED else p[rng.choice(len(p), MAX_TESTED, replace=False)]
                      for p in (source, target))
    found = {name: pose_evidence(pose, source, target, source_free, target_free) for name, pose, _ in poses}
    out = contradicted(list(found.values()))
    ruled_out = [name for name, bad in zip(found, out, strict=True) if bad]
    logger.debug("lines of sight: %s; ruled out %s",
                 {n: round(e.seen_through, 4) for n, e in found.items()}, ruled_out)
    return Weighed(found, ruled_out, scores)


#: A pose is slid (:func:`slid_by_sight`) by a pattern search: steps of
#: these many grid cells along each axis of the target's frame, the coarser
#: first, the search moving to the best neighbour while it contradicts less...
SLIDE_STEPS_CELLS = (1.0, 0.5)
#: ...at most this far from where it started (cells) and this many moves...
SLIDE_MAX_CELLS = 4.0
SLIDE_MAX_MOVES = 24
#: ...on at most this many points of each cloud...
SLIDE_TESTED = 2500
#: ...and the slide is kept when it puts at most this share of the pose's
#: contradicted points into seen-through space, and at least
#: :data:`SLIDE_MIN_SHARE` of the tested points fewer.
SLIDE_KEEP_SHARE = 0.5
SLIDE_MIN_SHARE = 0.005


def slid_by_sight(transform: np.ndarray, source: np.ndarray, target: np.ndarray,
                  source_free: SeenThrough, target_free: SeenThrough, *, seed: int = 0) -> np.ndarray | None:
    """The pose moved by the translation the lines of sight contradict least, if clearly less.

    A part turned over between two scans shares only its sides with
    itself, and the right pose's ICP may settle millimetres off along a
    direction those sides hardly fix (a filleted block 85 x 34 x 26 turned
    over: 2.3 mm off vertically, where the two scans' tops and bottoms
    never meet), fitting worse than the flips that lay one top on the
    other and ruled out by nothing. The lines of sight fix it: 2.3 mm off,
    the pose put 5,300 points into space the other scan looked through,
    at the truth 500 (a glued handle's). So each axis of the target's
    frame is searched in steps of a cell, then half a cell, moving to the
    neighbour that contradicts least while one does (a local search over
    the translation only; ICP sets the rotation), counting both sides.

    Parameters
    ----------
    transform : (4, 4) float
    source, target : (n, 3), (m, 3) float
        Points of each cloud in its own frame (subsets will do).
    source_free, target_free : SeenThrough

    Returns
    -------
    (4, 4) float or None
        The slid pose; None when no slide clearly beats the pose
        (:data:`SLIDE_KEEP_SHARE`, :data:`SLIDE_MIN_SHARE`).
    """
    rng = np.random.default_rng(seed)
    source, target = (p if len(p) <= SLIDE_TESTED else p[rng.choice(len(p), SLIDE_TESTED, replace=False)]
                      for p in (np.asarray(source, dtype=np.float64), np.asarray(target, dtype=np.float64)))
    free = (source_free, target_free)

    def posed(shift: np.ndarray) -> np.ndarray:
        pose = np.array(transform, dtype=np.float64, copy=True)
        pose[:3, 3] = shift
        return pose

    cell = max(source_free.cell, target_free.cell)
    start = np.asarray(transform[:3, 3], dtype=np.float64)
    shift = start.copy()
    given = best = int(contradicted_sides([posed(shift)], source, target, free).sum())
    moves = 0
    # A local search, not a global one: the right pose's basin is the one the
    # pose sits beside (the other side's ridges of a block are minima too).
    for step_cells in SLIDE_STEPS_CELLS:
        while moves < SLIDE_MAX_MOVES:
            trials = [shift + sign * step_cells * cell * np.eye(3)[axis] for axis in range(3) for sign in (-1.0, 1.0)]
            trials = [t for t in trials if np.linalg.norm(t - start) <= SLIDE_MAX_CELLS * cell]
            if not trials:
                break
            counts = contradicted_sides([posed(t) for t in trials], source, target, free).sum(axis=1)
            if int(counts.min()) >= best:
                break
            best, shift = int(counts.min()), trials[int(np.argmin(counts))]
            moves += 1
    tested = len(source) + len(target)
    if best > SLIDE_KEEP_SHARE * given or given - best < SLIDE_MIN_SHARE * tested:
        return None
    logger.debug("lines of sight: slid the pose by %s (%d contradicted points of %d, was %d)",
                 np.round(shift - transform[:3, 3], 3).tolist(), best, tested, given)
    return posed(shift)
