"""A simulated operator hand on the master handle, for loopback runs and the analysis.

Behaviour from the paper (§3.1): the operator moves the knob from the start to a target (30,
45, 70, 100, 120 mm); a novice moves faster over short distances than long ones; the hand moves
in sub-movements (minimum-jerk strokes) with pauses between them and occasional small
reversals; a hand that steers turns the rotary collector during a sub-movement
(rotate-on-advance, rotate-on-retract: `steer_prob`), as when a wire is steered into a side
branch. When the knob would run off the 120 mm handle the operator presses the remote switch
(clutch), returns the knob and releases it — travel is unlimited.

`build_script` turns parameters and a seed into an `OperatorScript`: the *physical* knob
position as a `MotionProfile` (what the encoders see, clutch returns included), the rotary
collector's angle, the clutch and clamp-lever schedules. The same script drives the simulated
encoders, switch and ADC (`sim_hardware`) or, without any hardware model, `OperatorMotionSource`.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass, field

import numpy as np

from firmware_shims.daemon.clock import Clock
from firmware_shims.motion.config import OperatorParams
from firmware_shims.world.profiles import MotionProfile, PiecewiseProfile


class Timeline:
    """Time since the run started (the source's `open()`); 0 before. Maps clock times to script
    times for every simulated device of one run."""

    def __init__(self, clock: Clock) -> None:
        self.clock = clock
        self.t0: float | None = None

    def start(self) -> None:
        if self.t0 is None:
            self.t0 = self.clock.now()

    def elapsed(self, t_clock: float | None = None) -> float:
        if self.t0 is None:
            return 0.0
        return max(0.0, (self.clock.now() if t_clock is None else t_clock) - self.t0)

    def now(self) -> float:
        """Script time now (so a `Timeline` can stand in for a clock in the simulations)."""
        return self.elapsed()


@dataclass
class OperatorScript:
    knob: PiecewiseProfile  # physical knob position on the handle, mm, vs script time
    rotation: PiecewiseProfile  # rotary collector, degrees
    clutch: list[tuple[float, bool]] = field(default_factory=list)  # (t, pressed)
    clamp: list[tuple[float, bool]] = field(default_factory=list)  # (t, closed)
    trials: list[tuple[float, float, float]] = field(default_factory=list)  # (t0, t1, target)
    effective_travel_mm: float = 0.0  # net travel outside the clutch (what the slave must do)
    duration_s: float = 0.0

    @staticmethod
    def _state_at(events: list[tuple[float, bool]], t_s: float, default: bool) -> bool:
        i = bisect.bisect_right([t for t, _ in events], t_s) - 1
        return default if i < 0 else events[i][1]

    def clutch_at(self, t_s: float) -> bool:
        return self._state_at(self.clutch, t_s, False)

    def clamp_at(self, t_s: float) -> bool:
        return self._state_at(self.clamp, t_s, True)


def min_jerk(t: np.ndarray) -> np.ndarray:
    """Normalised minimum-jerk position for normalised time in [0, 1] (peak speed 1.875×)."""
    return 10 * t**3 - 15 * t**4 + 6 * t**5


class _Planner:
    def __init__(self, p: OperatorParams) -> None:
        self.p = p
        self.rng = np.random.default_rng(p.seed)
        self.t = p.start_delay_s
        self.knob = p.knob_start_mm
        self.angle = 0.0
        self.times = [0.0, self.t]
        self.xs = [self.knob, self.knob]
        self.rot_t = [0.0]
        self.rot = [0.0]
        self.clutch: list[tuple[float, bool]] = []
        self.effective = 0.0

    def speed_for(self, distance_mm: float) -> float:
        p = self.p
        frac = min(1.0, max(0.0, (abs(distance_mm) - 30.0) / 90.0))
        v = p.v_short_mm_s + (p.v_long_mm_s - p.v_short_mm_s) * frac
        return v * float(self.rng.lognormal(0.0, p.velocity_jitter)) if p.velocity_jitter else v

    def stroke(self, delta: float, speed: float, sent: bool = True) -> None:
        """One minimum-jerk knob movement of `delta` at mean `speed`."""
        if abs(delta) < 1e-12:
            return
        dur = abs(delta) / speed
        n = max(2, math.ceil(dur / self.p.knot_dt_s))
        tau = np.linspace(0.0, 1.0, n + 1)[1:]
        self.times.extend((self.t + tau * dur).tolist())
        self.xs.extend((self.knob + delta * min_jerk(tau)).tolist())
        if sent and self.p.steer_prob and self.rng.random() < self.p.steer_prob:
            self.steer(tau, dur)
        self.t += dur
        self.knob += delta
        self.xs[-1] = self.knob
        if sent:
            self.effective += delta

    def steer(self, tau: np.ndarray, dur: float) -> None:
        """Turn the collector during the stroke starting now (rotate-on-advance or -retract),
        along the same minimum-jerk course as the knob."""
        p = self.p
        turn = float(self.rng.uniform(*p.steer_deg)) * float(self.rng.choice([-1.0, 1.0]))
        self.rot_t += [self.t, *(self.t + tau * dur).tolist()]
        self.rot += [self.angle, *(self.angle + turn * min_jerk(tau)).tolist()]
        self.angle += turn

    def hold(self, seconds: float) -> None:
        if seconds > 0:
            self.t += seconds
            self.times.append(self.t)
            self.xs.append(self.knob)

    def move(self, delta: float, speed: float) -> None:
        """Effective travel `delta`, with clutch returns whenever the handle runs out."""
        p = self.p
        lo, hi = p.margin_mm, p.stroke_mm - p.margin_mm
        remaining = delta
        while abs(remaining) > 1e-9:
            room = (hi - self.knob) if remaining > 0 else (self.knob - lo)
            part = math.copysign(min(abs(remaining), room), remaining)
            self.stroke(part, speed)
            remaining -= part
            if abs(remaining) > 1e-9:  # out of handle: clutch, return the knob, release
                self.hold(0.15)
                self.clutch.append((self.t, True))
                self.hold(0.1)
                back = (lo - self.knob) if remaining > 0 else (hi - self.knob)
                self.stroke(back, p.return_speed_mm_s, sent=False)
                self.hold(0.1)
                self.clutch.append((self.t, False))
                self.hold(0.15)

    def pause(self) -> None:
        p = self.p
        dur = float(self.rng.uniform(*p.pause_s))
        if p.twist_prob and self.rng.random() < p.twist_prob:
            twist = float(self.rng.uniform(*p.twist_deg)) * float(self.rng.choice([-1.0, 1.0]))
            self.rot_t += [self.t, self.t + dur]
            self.rot += [self.angle, self.angle + twist]
            self.angle += twist
        self.hold(dur)

    def reach(self, distance: float) -> None:
        """Travel `distance` (signed) in sub-movements, pauses and small reversals."""
        p = self.p
        speed = self.speed_for(distance)
        done = 0.0
        sign = math.copysign(1.0, distance)
        while abs(distance) - abs(done) > 1e-9:
            left = abs(distance) - abs(done)
            size = min(left, float(self.rng.uniform(*p.submove_mm)))
            if left - size < p.submove_mm[0] * 0.5:
                size = left  # no sliver of a last sub-movement
            self.move(sign * size, speed)
            done += sign * size
            if abs(distance) - abs(done) > 1e-9:
                if self.rng.random() < p.reversal_prob:
                    back = float(self.rng.uniform(*p.reversal_mm))
                    self.move(-sign * back, speed * 0.5)
                    self.hold(0.05)
                    self.move(sign * back, speed * 0.5)
                self.pause()


def build_script(p: OperatorParams) -> OperatorScript:
    plan = _Planner(p)
    trials = []
    for _ in range(p.repeats_n):
        for target in p.targets_mm:
            t0 = plan.t
            plan.reach(target)
            trials.append((t0, plan.t, target))
            plan.hold(p.rest_between_s)
            if p.retract:
                plan.reach(-target)
                plan.hold(p.rest_between_s)
    plan.hold(0.5)
    duration = plan.t
    plan.rot_t.append(max(duration, plan.rot_t[-1]))
    plan.rot.append(plan.angle)
    clamp: list[tuple[float, bool]] = []
    for a, b in p.clamp_open_s:
        clamp += [(a, False), (b, True)]
    clamp.sort()
    return OperatorScript(
        knob=PiecewiseProfile(plan.times, plan.xs),
        rotation=PiecewiseProfile(plan.rot_t, plan.rot),
        clutch=plan.clutch,
        clamp=clamp,
        trials=trials,
        effective_travel_mm=plan.effective,
        duration_s=max(duration, *(b for _, b in p.clamp_open_s), 0.0),
    )


def profile_position(profile: MotionProfile, timeline: Timeline):
    """The profile as a function of the *clock's* time (what the simulated devices take)."""
    return lambda t_clock: float(profile.position_at(timeline.elapsed(t_clock)))
