"""Simulated operator motion: scripted knob profiles played against a `Clock`.

`UniformProfile` moves the knob steadily over the distance (the segmenter cuts it into fixed
steps); `VaryingProfile` moves it in the operator's own increments (drawn from a range, seeded)
with a pause after each, as a hand does. Both are pure functions of time, so the encoder
simulations can be driven by the same profiles. `RotateOnAdvance` is the rotary collector turned
while the knob travels (rotate-on-advance and, on the way back, rotate-on-retract: how a wire is
steered into a side branch), as a function of the knob's position.
"""

from __future__ import annotations

import abc
import bisect
import itertools

import numpy as np


class MotionProfile(abc.ABC):
    duration_s: float

    @abc.abstractmethod
    def position_at(self, t_s: float) -> float:
        """Knob position (mm) at time `t_s` from the start of the profile."""

    @property
    def knots_s(self) -> list[float]:
        """The script's turning points (where its velocity changes), in time order: a sampled
        source must not skip one, or a rest of the script could go unseen."""
        return [0.0, self.duration_s]


class UniformProfile(MotionProfile):
    """Constant velocity from 0 to `distance_mm` (negative distance retracts)."""

    def __init__(self, distance_mm: float, velocity_mm_s: float = 10.0) -> None:
        if velocity_mm_s <= 0:
            raise ValueError("velocity_mm_s must be > 0")
        self.distance_mm = distance_mm
        self.velocity_mm_s = velocity_mm_s
        self.duration_s = abs(distance_mm) / velocity_mm_s

    def position_at(self, t_s: float) -> float:
        t = min(max(t_s, 0.0), self.duration_s)
        return np.sign(self.distance_mm) * self.velocity_mm_s * t


class PiecewiseProfile(MotionProfile):
    """Linear interpolation through (time, position) knots."""

    def __init__(self, times_s: list[float], positions_mm: list[float]) -> None:
        if len(times_s) != len(positions_mm) or len(times_s) < 2:
            raise ValueError("need at least two knots of (time, position)")
        if any(b < a for a, b in itertools.pairwise(times_s)):
            raise ValueError("knot times must not decrease")
        self.times_s = list(times_s)
        self.positions_mm = list(positions_mm)
        self.duration_s = self.times_s[-1]

    @property
    def knots_s(self) -> list[float]:
        return list(self.times_s)

    def position_at(self, t_s: float) -> float:
        ts, xs = self.times_s, self.positions_mm
        if t_s <= ts[0]:
            return xs[0]
        if t_s >= ts[-1]:
            return xs[-1]
        i = bisect.bisect_right(ts, t_s) - 1
        span = ts[i + 1] - ts[i]
        if span <= 0:
            return xs[i + 1]
        return xs[i] + (xs[i + 1] - xs[i]) * (t_s - ts[i]) / span


class VaryingProfile(PiecewiseProfile):
    """Increments drawn uniformly from `steps_mm = (lo, hi)`, each moved at `velocity_mm_s`
    and followed by `pause_s` at rest, until `distance_mm` is reached exactly."""

    def __init__(
        self,
        distance_mm: float,
        steps_mm: tuple[float, float] = (3.0, 5.0),
        velocity_mm_s: float = 10.0,
        pause_s: float = 0.4,
        seed: int = 0,
    ) -> None:
        lo, hi = steps_mm
        if not 0 < lo <= hi:
            raise ValueError("steps_mm must satisfy 0 < lo <= hi")
        rng = np.random.default_rng(seed)
        sign = 1.0 if distance_mm >= 0 else -1.0
        total = abs(distance_mm)
        t, x = 0.0, 0.0
        times, xs = [0.0], [0.0]
        while x < total - 1e-9:
            inc = min(float(rng.uniform(lo, hi)), total - x)
            t += inc / velocity_mm_s
            x += inc
            times.append(t)
            xs.append(sign * x)
            t += pause_s
            times.append(t)
            xs.append(sign * x)
        super().__init__(times, xs)
        self.increments_mm = np.diff(np.asarray(xs[::2])).tolist()


class RotateOnAdvance:
    """The rotation a hand makes while it advances: it turns the collector by `turn_deg` over
    each `every_mm` of travel, one way then back (a triangle wave of the knob's position, from
    0), so the rotation moves exactly when the translation does, at the speed the knob sets."""

    def __init__(self, turn_deg: float = 30.0, every_mm: float = 10.0) -> None:
        if every_mm <= 0:
            raise ValueError("every_mm must be > 0")
        self.turn_deg = turn_deg
        self.every_mm = every_mm

    def rotation_at(self, translation_mm: float) -> float:
        """The collector's angle (degrees) with the knob at `translation_mm` from its start."""
        phase = (abs(translation_mm) / self.every_mm) % 2.0
        return self.turn_deg * (phase if phase <= 1.0 else 2.0 - phase)
