"""Simulated motion sources: scripted knob profiles and the operator model played against a
`Clock` (no hardware model at all)."""

from __future__ import annotations

from firmware_shims.daemon.clock import Clock
from firmware_shims.motion import KnobSample, MotionSource
from firmware_shims.motion.config import OperatorMotionConfig, ProfileMotionConfig
from firmware_shims.world.operator_model import OperatorScript, Timeline, build_script
from firmware_shims.world.profiles import (
    MotionProfile,
    RotateOnAdvance,
    UniformProfile,
    VaryingProfile,
)


class ProfileMotionSource(MotionSource):
    """Plays a profile against the clock; `finished` once it has been played to its end.

    The scripted hand waits at each turning point of its script (`knots_s`: the end of an
    increment, the end of its pause) until a sample has seen it there. A sampler starved for
    longer than a pause (a loaded machine) therefore slows the script down instead of skipping
    its rests, and the segmenter receives the asked increments whatever the load; at the
    sampling rate nothing changes."""

    def __init__(
        self,
        profile: MotionProfile,
        clock: Clock,
        start_delay_s: float = 0.0,
        rotation: RotateOnAdvance | None = None,
    ) -> None:
        self.profile = profile
        self.rotation = rotation  # the collector turned as the knob travels (None: still)
        self.clock = clock
        self.start_delay_s = start_delay_s
        self._t0: float | None = None
        self._finished = False
        self._knots = profile.knots_s
        self._next_knot = 0
        self.waited_s = 0.0  # script time the hand spent waiting for a sample

    async def read(self) -> KnobSample:
        now = self.clock.now()
        if self._t0 is None:  # the profile starts at the first sample
            self._t0 = now + self.start_delay_s
        t = now - self._t0 - self.waited_s
        while self._next_knot < len(self._knots) and self._knots[self._next_knot] <= t:
            knot = self._knots[self._next_knot]
            self._next_knot += 1
            if knot < t:  # this sample would skip the turning point: report it instead
                self.waited_s += t - knot
                t = knot
                break
        if t >= self.profile.duration_s:
            self._finished = True
        x = float(self.profile.position_at(t))
        r = self.rotation.rotation_at(x) if self.rotation is not None else 0.0
        return KnobSample(t_s=now, translation_mm=x, rotation_deg=r)

    @property
    def finished(self) -> bool:
        return self._finished


class OperatorMotionSource(MotionSource):
    """The operator model played directly, no hardware model: the clutch applied as the handle
    applies it."""

    def __init__(self, script: OperatorScript, clock: Clock) -> None:
        from firmware_shims.motion.handle import ClutchGate

        self.script = script
        self.clock = clock
        self.timeline = Timeline(clock)
        self._gates = (ClutchGate(), ClutchGate())

    async def open(self) -> None:
        self.timeline.start()

    async def read(self) -> KnobSample:
        self.timeline.start()
        now = self.clock.now()
        t = self.timeline.elapsed(now)
        held = self.script.clutch_at(t)
        x = self._gates[0].update(float(self.script.knob.position_at(t)), held)
        r = self._gates[1].update(float(self.script.rotation.position_at(t)), held)
        return KnobSample(
            t_s=now,
            translation_mm=x,
            rotation_deg=r,
            clutch_engaged=held,
            clamp_closed=self.script.clamp_at(t),
        )

    @property
    def finished(self) -> bool:
        return self.timeline.t0 is not None and self.timeline.elapsed() >= self.script.duration_s


def build_profile_source(config: ProfileMotionConfig, clock: Clock) -> ProfileMotionSource:
    """The "profile" backend: a scripted knob (uniform or varying increments; rotate_advance:
    uniform, the collector turning as it goes)."""
    profile: MotionProfile
    if config.profile in ("uniform", "rotate_advance"):
        profile = UniformProfile(config.distance_mm, config.velocity_mm_s)
    else:
        profile = VaryingProfile(
            config.distance_mm, config.steps_mm, config.velocity_mm_s, config.pause_s, config.seed
        )
    rotation = None
    if config.profile == "rotate_advance":
        rotation = RotateOnAdvance(config.turn_deg, config.turn_every_mm)
    return ProfileMotionSource(profile, clock, rotation=rotation)


def build_operator_source(config: OperatorMotionConfig, clock: Clock) -> OperatorMotionSource:
    """The "operator" backend: the operator model with no hardware model."""
    return OperatorMotionSource(build_script(config), clock)
