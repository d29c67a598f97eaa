"""The Horus firmware's planner block: one table move from rest to rest, along its trapezoid."""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass
class Move:
    """One planner block from rest to rest, in steps (X only: the table)."""

    start_steps: int
    target_steps: int
    steps_per_deg: float
    speed_deg_s: float
    accel_deg_s2: float
    started_s: float | None = None    # None while queued or held
    held: bool = False

    @property
    def distance_deg(self) -> float:
        return abs(self.target_steps - self.start_steps) / self.steps_per_deg

    @property
    def duration_s(self) -> float:
        d, v, a = self.distance_deg, self.speed_deg_s, self.accel_deg_s2
        return d / v + v / a if d >= v * v / a else 2.0 * math.sqrt(d / a)

    def steps_at(self, now_s: float) -> int:
        """Steps the stepper has made by ``now_s`` along the trapezoid (or triangle)."""
        if self.started_s is None:
            return self.start_steps
        t = min(max(now_s - self.started_s, 0.0), self.duration_s)
        d, a = self.distance_deg, self.accel_deg_s2
        v = min(self.speed_deg_s, math.sqrt(a * d))
        ramp_s = v / a
        total = self.duration_s
        if t <= ramp_s:
            done = 0.5 * a * t * t
        elif t <= total - ramp_s:
            done = 0.5 * v * ramp_s + v * (t - ramp_s)
        else:
            left = total - t
            done = d - 0.5 * a * left * left
        sign = 1 if self.target_steps >= self.start_steps else -1
        return self.start_steps + sign * int(done * self.steps_per_deg)
