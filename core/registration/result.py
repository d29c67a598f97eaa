"""What :func:`core.registration.align.register` returns: the pose and how far to trust it."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, NotRequired, TypedDict

import numpy as np


class Alternative(TypedDict):
    """One refined pose (:attr:`Registration.alternatives`); rotation relative to the winner.

    ``seen_through`` is the share of points the pose puts into space the other
    cloud's lines of sight crossed (the larger of the two directions,
    :class:`core.registration.evidence.PoseEvidence`); None when it was not
    measured (a cloud without sensor positions, or a single pose).
    ``contradicted`` is True when that share ruled the pose out.
    """

    candidate: str
    transform: np.ndarray  # (4, 4) float64
    score: float
    fitness: float
    rmse: float
    rotation_deg: float
    seen_through: float | None
    contradicted: bool
    rival: NotRequired[bool]  # True: from another registration (:func:`with_rival`)
    overruled: NotRequired[bool]  # True: the features turned away from it (core.registration.spin)
    sighted: NotRequired[bool]  # True: offered by the lines of sight (core.registration.turn_evidence)


class Ambiguity(TypedDict):
    """The runner-up of an ambiguous registration (:attr:`Registration.ambiguity`)."""

    candidate: str
    score_ratio: float
    rotation_deg: float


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
    ambiguity : Ambiguity or None
        The runner-up when ambiguous.
    alternatives : tuple of Alternative
        Refined poses, best first.
    inlier_distance : float
        Distance (data units) within which a point counts as matched.
    voxel_size : float
        Fine voxel the final alignment ran on.
    polished : bool
        True when the full-resolution refinement (:mod:`core.registration.polish`) was taken.
    seconds : float
        Wall time of :func:`register`.
    timings : dict of str to float
        Seconds spent in each step (grids, feature matching, ICP levels).
    normals_used : bool
        True when both clouds' normals faced outward and every pair (ICP,
        polish, scores) had to face the same way (:mod:`core.registration.pairs`).
    decided_by : str
        Why this pose won: ``"score"`` (the best fit, nothing against it),
        ``"lines of sight"`` (a better-fitting pose put points where the other
        scan saw through empty space, :mod:`core.registration.evidence`) or
        ``"changes"`` (change detection took another of the poses because it
        left fewer points changed, :func:`core.changes.detect.detect_changes`).
    reason : str
        The same in words, with the numbers.
    """

    transform: np.ndarray
    rmse: float
    fitness: float
    candidate: str
    ambiguous: bool
    ambiguity: Ambiguity | None
    alternatives: tuple[Alternative, ...] = field(default=())
    inlier_distance: float = 0.0
    voxel_size: float = 0.0
    polished: bool = False
    seconds: float = 0.0
    timings: dict[str, float] = field(default_factory=dict)
    normals_used: bool = False
    decided_by: str = "score"
    reason: str = ""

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
            "polished": bool(self.polished),
            "timings": {k: float(v) for k, v in self.timings.items()},
            "normals_used": bool(self.normals_used),
            "decided_by": self.decided_by,
            "reason": self.reason,
            "alternatives": [
                {**alt, "transform": np.asarray(alt["transform"]).tolist()} for alt in self.alternatives],
        }


def with_rival(registration: Registration, rival: Registration, label: str, *,
               same_deg: float = 5.0) -> Registration:
    """``registration`` with another registration's pose among its alternatives.

    Two registrations of one scan onto different parts of one reference (a
    reconstruction's measured faces alone, and the whole model with its
    guessed underside) can disagree; neither fit says which is right, since
    each was scored on its own target. The rival's pose goes in second,
    named ``"{label}:{candidate}"``, for change detection to judge by what
    each pose contradicts. A rival within ``same_deg`` and one inlier
    distance of the winner is the same pose: nothing is added.

    The result is not marked ambiguous: that word is for a part whose
    poses fit equally well, which the user may be asked about.
    """
    best, other = np.asarray(registration.transform), np.asarray(rival.transform)
    from core.registration.icp import rotation_angle_deg

    turn_deg = rotation_angle_deg(best, other)
    shift = float(np.linalg.norm(best[:3, 3] - other[:3, 3]))
    if turn_deg <= same_deg and shift <= max(registration.inlier_distance, rival.inlier_distance):
        return registration
    entry = Alternative(candidate=f"{label}:{rival.candidate}", transform=other, score=0.0,
                        fitness=float(rival.fitness), rmse=float(rival.rmse), rotation_deg=turn_deg,
                        seen_through=None, contradicted=False, rival=True)
    if rival.alternatives:
        entry["score"] = float(rival.alternatives[0]["score"])
    alternatives = registration.alternatives
    head = alternatives[:1] if alternatives else (Alternative(
        candidate=registration.candidate, transform=best, score=0.0, fitness=float(registration.fitness),
        rmse=float(registration.rmse), rotation_deg=0.0, seen_through=None, contradicted=False),)
    return dataclasses.replace(registration, alternatives=(*head, entry, *alternatives[1:]))
