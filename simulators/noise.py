"""How a triangulation range scanner's measurements differ from the truth.

A :class:`NoiseModel` acts on the exact ray-cast ranges of one view:

- range noise, Gaussian along the ray, with standard deviation
  ``range_sigma_mm * (1 + grazing_sigma_gain * (1 / cos(incidence) - 1))``.
  With a gain of 1 the noise measured perpendicular to the surface stays
  ``range_sigma_mm`` at every incidence; above 1 it grows at grazing angles;
- dropouts: no return beyond ``grazing_dropout_deg`` incidence, a return
  that gets likelier to drop over the ``dropout_ramp_deg`` before it, and a
  ``dropout_fraction`` lost anywhere (dark or shiny spots);
- outliers: a ``outlier_fraction`` of returns moved along the ray by up to
  ``outlier_range_mm`` (multipath, speckle);
- quantisation: ranges rounded to ``quantisation_mm`` steps when set.

Profiles (vendor accuracy figures are marketing numbers; these are tuning
values of that class): ``nextengine-macro`` σ 0.1 mm, ``nextengine-wide``
σ 0.3 mm, ``digitizer`` σ 0.5 mm, ``ideal`` no noise at all.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class NoiseModel:
    """Named, seeded measurement errors of one scanner (see the module docstring)."""

    range_sigma_mm: float = 0.1
    grazing_sigma_gain: float = 1.5
    grazing_dropout_deg: float = 78.0
    dropout_ramp_deg: float = 10.0
    dropout_fraction: float = 0.0
    outlier_fraction: float = 0.0
    outlier_range_mm: float = 0.0
    quantisation_mm: float = 0.0

    def __post_init__(self) -> None:
        for name in ("range_sigma_mm", "grazing_sigma_gain", "dropout_ramp_deg",
                     "outlier_range_mm", "quantisation_mm"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        for name in ("dropout_fraction", "outlier_fraction"):
            if not 0 <= getattr(self, name) < 1:
                raise ValueError(f"{name} must be in [0, 1), got {getattr(self, name)}")
        if not 0 < self.grazing_dropout_deg <= 90:
            raise ValueError(f"grazing_dropout_deg must be in (0, 90], got {self.grazing_dropout_deg}")

    def sigma_mm(self, incidence_deg: np.ndarray) -> np.ndarray:
        """Range noise σ along the ray, ``(n,)`` mm, for ``(n,)`` incidence angles."""
        cos = np.clip(np.cos(np.radians(incidence_deg)), 0.02, 1.0)
        return self.range_sigma_mm * (1.0 + self.grazing_sigma_gain * (1.0 / cos - 1.0))

    def apply(self, range_mm: np.ndarray, incidence_deg: np.ndarray,
              rng: np.random.Generator) -> np.ndarray:
        """Measured ranges for exact ones; NaN where the scanner gets no return.

        Parameters
        ----------
        range_mm : (n,) float64
            Exact distances along each ray (finite).
        incidence_deg : (n,) float64
            Angle between the ray and the surface normal, 0 = head on.
        rng : numpy.random.Generator

        Returns
        -------
        (n,) float64
        """
        range_mm = np.asarray(range_mm, dtype=np.float64)
        incidence_deg = np.asarray(incidence_deg, dtype=np.float64)
        n = len(range_mm)
        measured = range_mm + rng.standard_normal(n) * self.sigma_mm(incidence_deg)
        # Drop probability 0 before the ramp, rising linearly to 1 at the limit.
        ramp_start = self.grazing_dropout_deg - self.dropout_ramp_deg
        if self.dropout_ramp_deg > 0:
            p_drop = np.clip((incidence_deg - ramp_start) / self.dropout_ramp_deg, 0.0, 1.0)
        else:
            p_drop = (incidence_deg >= self.grazing_dropout_deg).astype(np.float64)
        p_drop = np.maximum(p_drop, (incidence_deg >= self.grazing_dropout_deg).astype(np.float64))
        p_drop = 1.0 - (1.0 - p_drop) * (1.0 - self.dropout_fraction)
        dropped = rng.random(n) < p_drop
        if self.outlier_fraction > 0:
            outlier = rng.random(n) < self.outlier_fraction
            measured[outlier] = range_mm[outlier] + rng.uniform(
                -self.outlier_range_mm, self.outlier_range_mm, int(outlier.sum()))
        if self.quantisation_mm > 0:
            measured = np.round(measured / self.quantisation_mm) * self.quantisation_mm
        measured[dropped] = np.nan
        return measured


NOISE_PROFILES: dict[str, NoiseModel] = {
    "nextengine-macro": NoiseModel(range_sigma_mm=0.1, grazing_sigma_gain=1.5, grazing_dropout_deg=78.0,
                                   dropout_ramp_deg=10.0, dropout_fraction=0.002,
                                   outlier_fraction=0.001, outlier_range_mm=2.0),
    "nextengine-wide": NoiseModel(range_sigma_mm=0.3, grazing_sigma_gain=1.5, grazing_dropout_deg=75.0,
                                  dropout_ramp_deg=12.0, dropout_fraction=0.003,
                                  outlier_fraction=0.002, outlier_range_mm=5.0),
    "digitizer": NoiseModel(range_sigma_mm=0.5, grazing_sigma_gain=2.0, grazing_dropout_deg=72.0,
                            dropout_ramp_deg=12.0, dropout_fraction=0.005,
                            outlier_fraction=0.003, outlier_range_mm=8.0, quantisation_mm=0.05),
    "ideal": NoiseModel(range_sigma_mm=0.0, grazing_sigma_gain=0.0, grazing_dropout_deg=90.0,
                        dropout_ramp_deg=0.0),
}


def noise_model(profile: str | NoiseModel) -> NoiseModel:
    """A profile by name (see :data:`NOISE_PROFILES`), or the model itself."""
    if isinstance(profile, NoiseModel):
        return profile
    try:
        return NOISE_PROFILES[profile]
    except KeyError:
        raise ValueError(f"unknown noise profile {profile!r} (one of: {', '.join(NOISE_PROFILES)})") from None
