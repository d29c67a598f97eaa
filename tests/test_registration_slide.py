"""A part turned over between two scans, its right pose a few millimetres off: the lines of sight slide it back.

Turned over, a part shares only its sides with its earlier scan, and ICP
may settle the right rotation millimetres off along a direction those
sides hardly fix; the flips that lay one scan's top on the other's then
fit better (changes benchmark case 768488831, a filleted block 85 x 34 x 26
left 2.3 mm off vertically). :func:`core.registration.evidence.slid_by_sight`
finds the translation the two scans' lines of sight contradict least. The
block, its pocket and bore, the poses and the offset are drawn from the
run's seed (:func:`conftest.run_seed`) and scanned by the simulator's ray
caster.
"""

from __future__ import annotations

import numpy as np
import trimesh
from conftest import run_seed

from bench.generate import solids as s
from bench.generate.scans import scan
from core.registration.evidence import lines_of, seen_through, slid_by_sight
from simulators.physics import resting_pose

POINTS = 30_000
PROFILE = "nextengine-macro"  # 0.1 mm
#: The lines of sight cannot tell apart poses within about a cell of the
#: truth (a point within a cell of the other cloud's surface is on it: the
#: count is 0 over a plateau that wide, and the search stops at its edge);
#: the fine ICP takes the pose from there.
TOLERANCE_CELLS = 1.5


def _rz(angle_rad: float) -> np.ndarray:
    c, si = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[c, -si, 0.0], [si, c, 0.0], [0.0, 0.0, 1.0]])


def _block(rng: np.random.Generator) -> trimesh.Trimesh:
    """A chamfered block with a pocket in its top and a blind bore in one side."""
    w, d, h = float(rng.uniform(50.0, 90.0)), float(rng.uniform(25.0, 45.0)), float(rng.uniform(18.0, 30.0))
    body = s.chamfered_box(np.array([w, d, h]), float(rng.uniform(0.8, 3.0)))
    pw, pd = float(rng.uniform(0.2, 0.35) * w), float(rng.uniform(0.3, 0.5) * d)
    body -= s.box(np.array([pw, pd, h]), np.array([float(rng.uniform(0.1, 0.5)) * w, 0.25 * d, 0.6 * h]))
    body -= s.cylinder_along(np.array([w + 1.0, 0.5 * d, 0.5 * h]), np.array([-1.0, 0.0, 0.0]),
                             float(rng.uniform(0.15, 0.3) * h), float(rng.uniform(0.15, 0.3) * w))
    return s.mesh_of(s.checked(body, "block"))


def _scans(rng: np.random.Generator):
    block = _block(rng)
    over = np.diag([1.0, -1.0, -1.0])  # on its top: the second scan sees its bottom
    target_pose = resting_pose(block, _rz(rng.uniform(0, 2 * np.pi)))
    source_pose = resting_pose(block, _rz(rng.uniform(0, 2 * np.pi)) @ over)
    target = scan(block, target_pose, profile=PROFILE, seed=int(rng.integers(1 << 30)), points=POINTS)
    source = scan(block, source_pose, profile=PROFILE, seed=int(rng.integers(1 << 30)), points=POINTS)
    source_lines, target_lines = lines_of(source), lines_of(target)
    assert source_lines is not None and target_lines is not None
    source_free, target_free = seen_through(source_lines), seen_through(target_lines)
    assert source_free is not None and target_free is not None
    return (np.asarray(source.points), np.asarray(target.points), source_free, target_free,
            target_pose @ np.linalg.inv(source_pose))


def test_the_right_rotation_millimetres_off_is_slid_back() -> None:
    rng = np.random.default_rng([run_seed(), 181])
    source, target, source_free, target_free, truth = _scans(rng)
    cell = max(source_free.cell, target_free.cell)
    direction = rng.normal(size=3)
    direction /= np.linalg.norm(direction)
    off = truth.copy()
    off[:3, 3] += direction * float(rng.uniform(1.5, 2.5)) * cell
    slid = slid_by_sight(off, source, target, source_free, target_free, seed=run_seed() % 1000)
    assert slid is not None
    np.testing.assert_array_equal(slid[:3, :3], off[:3, :3])  # the rotation is ICP's to set
    error = float(np.linalg.norm(slid[:3, 3] - truth[:3, 3]))
    assert error < TOLERANCE_CELLS * cell, (error / cell, direction)


def test_the_right_pose_is_not_slid() -> None:
    rng = np.random.default_rng([run_seed(), 182])
    source, target, source_free, target_free, truth = _scans(rng)
    assert slid_by_sight(truth, source, target, source_free, target_free, seed=run_seed() % 1000) is None


def _rotation_z(angle_deg: float) -> np.ndarray:
    pose = np.eye(4)
    pose[:3, :3] = _rz(np.radians(angle_deg))
    return pose


def test_a_near_tie_goes_to_the_pose_the_lines_of_sight_contradict_clearly_less() -> None:
    """The rule of core.registration.align._sighted_tie on drawn shares (the bench's: 2.5 % + 3.8 % against 1.4 % + 2.1 %)."""
    from core.registration.align import AMBIGUOUS_RATIO, TIE_MIN_SHARE, TIE_SHARE, _sighted_tie
    from core.registration.candidates import Candidate
    from core.registration.evidence import CONTRADICTION_FLOOR, PoseEvidence, Weighed
    from core.registration.icp import PoseScore
    from core.registration.turn_evidence import BALANCE_SHARE

    rng = np.random.default_rng([run_seed(), 183])
    for _ in range(50):
        best_score = float(rng.uniform(0.3, 0.9))
        tie_score = best_score * float(rng.uniform(AMBIGUOUS_RATIO, 1.0))
        winner = (float(rng.uniform(0.003, 0.05)), float(rng.uniform(0.003, 0.05)))
        share = float(rng.uniform(0.1, 0.9))
        quieter = (winner[0] * share, winner[1] * share)
        final = [(Candidate("fits best", _rotation_z(0.0)), PoseScore(best_score, 0.8, 0.1)),
                 (Candidate("half turn", _rotation_z(float(rng.uniform(20.0, 180.0)))), PoseScore(tie_score, 0.8, 0.1))]

        scores = {"fits best": best_score, "half turn": tie_score}

        def weighed(sides: tuple[float, float], winner: tuple[float, float] = winner,
                    scores: dict[str, float] = scores) -> Weighed:
            return Weighed({"fits best": PoseEvidence(*winner), "half turn": PoseEvidence(*sides)}, [], scores)

        turned = _sighted_tie(final, weighed(quieter))
        clear = (share <= TIE_SHARE and sum(winner) * (1.0 - share) >= TIE_MIN_SHARE
                 and min(winner) >= BALANCE_SHARE * max(winner) and max(winner) > CONTRADICTION_FLOOR)
        assert [c.name for c, _ in turned] == (["half turn", "fits best"] if clear else ["fits best", "half turn"])
        if clear:
            assert turned[1][0].overruled and turned[0][0].won_by_sight == "fits best"
        # A pose contradicted more on either side never wins the tie (a change hidden on one side, say).
        one_sided = (quieter[0], winner[1] * float(rng.uniform(1.01, 2.0)))
        assert [c.name for c, _ in _sighted_tie(final, weighed(one_sided))] == ["fits best", "half turn"]
        # Nor one that clears one side alone (a glued block hidden: 2.3 % -> 0.9 %, 0.2 % -> 0.1 %).
        hiding = (winner[0] * 0.3, winner[1] * (1.0 - 0.2 * BALANCE_SHARE * 0.7 * winner[0] / winner[1]))
        assert [c.name for c, _ in _sighted_tie(final, weighed(hiding))] == ["fits best", "half turn"]
        # Nor does a pose that does not fit about as well.
        final[1] = (final[1][0], PoseScore(best_score * AMBIGUOUS_RATIO * 0.9, 0.8, 0.1))
        assert _sighted_tie(final, weighed(quieter))[0][0].name == "fits best"
