"""Machine units (mm, or degrees for rotation) ↔ driver units (steps, Hz, Hz/s, 0.1 %).

The drive takes absolute targets, so each target is rounded on its own and the error never
exceeds half a step; `StepCounter` does the same for callers that think in increments by
carrying the rounding residue, so 10,000 sub-step moves land where their sum says.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from pydantic import BaseModel, ConfigDict, Field


class AxisUnits(BaseModel):
    """One axis' mechanics. Translation: `lead_mu` is the ball screw lead in mm per screw turn.
    Rotation: degrees of the tool per output turn (360 for a 1:1 belt)."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    lead_mu: float = Field(default=6.0, gt=0.0)
    steps_per_rev: int = Field(default=1000, gt=0)  # AZ default resolution: 1000 steps/turn
    gear: float = Field(default=1.0, gt=0.0)  # motor turns per screw (output) turn

    @property
    def steps_per_mu(self) -> float:
        return self.steps_per_rev * self.gear / self.lead_mu

    @property
    def mu_per_step(self) -> float:
        return 1.0 / self.steps_per_mu

    def to_steps(self, position_mu: float) -> int:
        """Absolute position → nearest step (error ≤ half a step, independent of history)."""
        return round(position_mu * self.steps_per_mu)

    def to_mu(self, steps: int) -> float:
        return steps / self.steps_per_mu

    def speed_hz(self, speed_mu_s: float) -> int:
        """mm/s → Hz (steps/s); at least 1 Hz, since the driver refuses 0."""
        return max(1, round(abs(speed_mu_s) * self.steps_per_mu))

    def rate_hz_s(self, accel_mu_s2: float) -> int:
        """mm/s² → the driver's rate unit (1 = 0.001 kHz/s = 1 Hz/s)."""
        return max(1, round(abs(accel_mu_s2) * self.steps_per_mu))


def current_permille(percent: float) -> int:
    """Operating current in % → the driver's 0.1 % unit."""
    return round(percent * 10.0)


class StepCounter:
    """Incremental moves in machine units → step increments, carrying the rounding residue."""

    def __init__(self, units: AxisUnits, start_mu: float = 0.0) -> None:
        self.units = units
        self.position_mu = start_mu  # exact sum of the increments
        self.steps = units.to_steps(start_mu)

    @property
    def residue_mu(self) -> float:
        """Exact position minus the position the steps stand for (|residue| ≤ half a step)."""
        return self.position_mu - self.units.to_mu(self.steps)

    def advance(self, delta_mu: float) -> int:
        """Add an increment; return the whole steps to move now."""
        self.position_mu += delta_mu
        target = self.units.to_steps(self.position_mu)
        delta_steps = target - self.steps
        self.steps = target
        return delta_steps


class _Profile:
    """A monotonic motion profile: `distance` (signed), `duration`, `travelled(t)`."""

    distance: float

    @property
    def duration(self) -> float:
        raise NotImplementedError

    def travelled(self, t: float) -> float:
        raise NotImplementedError

    def time_at(self, covered: float) -> float:
        """When the move has covered `covered` (same sign as `distance`): the inverse of
        `travelled`, by bisection (the profile is monotonic)."""
        lo, hi = 0.0, self.duration
        target = min(abs(covered), abs(self.distance))
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            if abs(self.travelled(mid)) < target:
                lo = mid
            else:
                hi = mid
        return hi


@dataclass(frozen=True, slots=True)
class Deceleration(_Profile):
    """From `speed` (signed) to rest at `decel`: what STOP does to a running move."""

    speed: float
    decel: float

    @property
    def distance(self) -> float:  # type: ignore[override]
        return math.copysign(self.speed * self.speed / (2.0 * self.decel), self.speed)

    @property
    def duration(self) -> float:
        return abs(self.speed) / self.decel

    def travelled(self, t: float) -> float:
        t = min(max(t, 0.0), self.duration)
        return math.copysign(abs(self.speed) * t - 0.5 * self.decel * t * t, self.speed)

    def speed_at(self, t: float) -> float:
        if not 0.0 < t < self.duration:
            return 0.0
        return math.copysign(abs(self.speed) - self.decel * t, self.speed)


@dataclass(frozen=True, slots=True)
class Trapezoid(_Profile):
    """Rest-to-rest move: accelerate at `accel`, cruise at `speed`, decelerate at `decel`
    (triangular when the distance is too short to reach `speed`). Any consistent units."""

    distance: float
    speed: float
    accel: float
    decel: float

    @property
    def peak(self) -> float:
        d = abs(self.distance)
        v_tri = math.sqrt(2.0 * d * self.accel * self.decel / (self.accel + self.decel))
        return min(self.speed, v_tri)

    @property
    def duration(self) -> float:
        d = abs(self.distance)
        if d == 0.0:
            return 0.0
        v = self.peak
        ramps = v / (2.0 * self.accel) + v / (2.0 * self.decel)
        return (d - v * ramps) / v + 2.0 * ramps if v > 0 else 0.0

    def travelled(self, t: float) -> float:
        """Signed distance covered `t` after the start."""
        d = abs(self.distance)
        if t <= 0.0 or d == 0.0:
            return 0.0
        total = self.duration
        if t >= total:
            return self.distance
        v = self.peak
        ta, td = v / self.accel, v / self.decel
        if t < ta:
            s = 0.5 * self.accel * t * t
        elif t <= total - td:
            s = 0.5 * v * ta + v * (t - ta)
        else:
            r = total - t
            s = d - 0.5 * self.decel * r * r
        return math.copysign(min(s, d), self.distance)

    def speed_at(self, t: float) -> float:
        """Signed speed `t` after the start."""
        total = self.duration
        if t <= 0.0 or t >= total:
            return 0.0
        v = self.peak
        s = min(v, self.accel * t, self.decel * (total - t))
        return math.copysign(s, self.distance)
