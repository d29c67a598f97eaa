"""core.registration.result.with_rival: another registration's pose offered to change detection."""

from __future__ import annotations

import numpy as np
from conftest import run_seed
from scipy.spatial.transform import Rotation

from core.registration.result import Alternative, Registration, with_rival


def _registration(transform: np.ndarray, candidate: str, score: float) -> Registration:
    alternative = Alternative(candidate=candidate, transform=transform, score=score, fitness=0.9, rmse=0.05,
                              rotation_deg=0.0, seen_through=None, contradicted=False)
    return Registration(transform=transform, rmse=0.05, fitness=0.9, candidate=candidate, ambiguous=False,
                        ambiguity=None, alternatives=(alternative,), inlier_distance=0.5)


def _pose(rng: np.random.Generator, turn_deg: float = 0.0, base: np.ndarray | None = None) -> np.ndarray:
    pose = np.eye(4) if base is None else base.copy()
    if base is None:
        pose[:3, :3] = Rotation.random(random_state=rng).as_matrix()
        pose[:3, 3] = rng.uniform(-20, 20, 3)
    else:
        axis = rng.normal(size=3)
        turn = Rotation.from_rotvec(np.radians(turn_deg) * axis / np.linalg.norm(axis)).as_matrix()
        pose[:3, :3] = turn @ pose[:3, :3]
    return pose


def test_a_distinct_rival_goes_in_second_and_the_winner_stays() -> None:
    rng = np.random.default_rng([run_seed(), 31])
    mine = _pose(rng)
    other = _pose(rng, float(rng.uniform(20, 180)), mine)
    got = with_rival(_registration(mine, "pca+x+y+z", 0.7), _registration(other, "fpfh-ransac", 0.6), "whole model")
    assert np.array_equal(got.transform, mine) and got.candidate == "pca+x+y+z"
    assert not got.ambiguous  # nothing here says the part is symmetric
    assert [a["candidate"] for a in got.alternatives] == ["pca+x+y+z", "whole model:fpfh-ransac"]
    assert np.array_equal(got.alternatives[1]["transform"], other)
    assert got.alternatives[1].get("rival") and not got.alternatives[0].get("rival", False)
    assert got.alternatives[1]["rotation_deg"] > 19.0
    assert got.to_dict()["alternatives"][1]["candidate"] == "whole model:fpfh-ransac"


def test_a_rival_in_the_same_pose_adds_nothing() -> None:
    rng = np.random.default_rng([run_seed(), 32])
    mine = _pose(rng)
    near = _pose(rng, float(rng.uniform(0.0, 2.0)), mine)
    near[:3, 3] += rng.uniform(-0.1, 0.1, 3)  # within the inlier distance (0.5)
    base = _registration(mine, "pca+x+y+z", 0.7)
    assert with_rival(base, _registration(near, "pca-x-y+z", 0.7), "whole model") is base
