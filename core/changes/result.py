"""What a change detection found: :class:`ChangeResult`, the content of ``changes.json``."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, TypedDict

import numpy as np

from core.changes.regions import Region
from core.registration.result import Registration


class NoiseFigures(TypedDict):
    """The scales a change detection measured with (data units).

    ``sigma_reference`` and ``sigma_scan``: each input's noise normal to its
    surface (0 for a model); ``registration_error``: what the alignment adds;
    ``radius``: the averaging scale; ``max_depth``: how far along a normal a
    surface is looked for; ``tolerance_given``: the threshold was the user's.
    """

    sigma_reference: float
    sigma_scan: float
    registration_error: float
    radius: float
    max_depth: float
    tolerance_given: bool


@dataclass(frozen=True)
class ChangeResult:
    """Everything :func:`core.changes.detect.detect_changes` found.

    Attributes
    ----------
    transform : (4, 4) float64
        SCAN to REFERENCE, refined on the stable part.
    rmse : float
        RMS of the distances over unchanged points with data.
    fitness : float
        Fraction of scan points the reference has data for.
    level_of_detection : float
        Median threshold a distance had to pass (the tolerance when given).
    units : str or None
    noise : NoiseFigures
    aligned_points, aligned_normals : (n, 3) float64
        Scan points in the reference frame, in input order.
    distance : (n,) float64
        Signed, NaN where the reference has no data.
    region : (n,) int64
        Region id, -1 for unchanged or no data.
    regions : tuple of Region
    registration : Registration or None
        The registration core's result for the initial alignment (None when
        a transform was given).
    seconds : float
    reference_kind : str
        ``"cloud"``, ``"mesh"`` or ``"brep"``.
    refinement : (n,) int64 or None
        Refinement id per scan point, -1 for none (None when the reference
        had no provenance).
    refinements : tuple of Region
        Differences from inferred surface, ids indexing this tuple.
    """

    transform: np.ndarray
    rmse: float
    fitness: float
    level_of_detection: float
    units: str | None
    noise: NoiseFigures
    aligned_points: np.ndarray
    aligned_normals: np.ndarray
    distance: np.ndarray
    region: np.ndarray
    regions: tuple[Region, ...]
    registration: Registration | None = None
    seconds: float = 0.0
    reference_kind: str = field(default="cloud")
    refinement: np.ndarray | None = None
    refinements: tuple[Region, ...] = ()

    @property
    def no_data(self) -> np.ndarray:
        """(n,) bool: scan points the reference has no data for."""
        return np.isnan(self.distance)

    def to_dict(self) -> dict[str, Any]:
        """The content of ``changes.json``."""
        reg = self.registration
        counts = {"scan": len(self.distance), "no_data": int(self.no_data.sum()),
                  "changed": int((self.region >= 0).sum())}
        return {
            "transform": np.asarray(self.transform).tolist(),
            "rmse": float(self.rmse),
            "fitness": float(self.fitness),
            "level_of_detection": float(self.level_of_detection),
            "units": self.units,
            "reference_kind": self.reference_kind,
            "noise": dict(self.noise),
            "points": counts,
            "regions": [r.to_dict() for r in self.regions],
            "refinements": [r.to_dict() for r in self.refinements],
            "registration": reg.to_dict() if reg is not None else None,
            "seconds": float(self.seconds),
        }
