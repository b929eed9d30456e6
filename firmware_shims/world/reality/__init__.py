"""World-only physics: what a real drive train does that the analysis library cannot name.

A plant file's `world` section (a list of entries, each with a `kind`) is read here and
nowhere else: the analysis (tools/analysis) never imports this module, and the plant module
passes the section through unread. `WorldSimulator` wraps the library's `PlantSimulator` with
the same interface, so both simulated drives (`SimDrive`, the register-level AZD-KD simulator)
run it through `PlantSpec.simulator` — one implementation.

Each kind is one class in the library's shape (`PhysicalEffect`: definition, bounded
parameters, its place in the order, its simulation) but without fit hints: nothing fits it.
Per step, in `KINDS` order (machine units: mm, mm/s, s; `u` the step the drive executes, `v`
its signed speed, `T = |u|/|v|` its duration): the timing stage, the per-step stage, the
random stage, then the library's effects on the result, then the output stage.

One kind reads the other axis: `Motions` is the world both simulated axes of a robot share
(when each axis's drive train moves, in the clock's seconds); each drive records its moves in
it and attaches its simulator to it (`Motions.attach`).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Hashable
from dataclasses import dataclass
from enum import IntEnum
from typing import TYPE_CHECKING, Annotated, Any, ClassVar, Literal, Union

import numpy as np
from pydantic import Field, TypeAdapter, ValidationError

from firmware_shims.world.plant import PlantSimulator, PlantSpec
from firmware_shims.world.plant.effects import PhysicalEffect


class WorldStage(IntEnum):
    """Where a world-only effect acts, around the library's physics."""

    TIMING = 0  # what of the step the drive gets done in its time (the rest lands next)
    STEP = 1  # on the step the drive executes, before the library's effects
    RANDOM = 2  # random losses (noise to any predictor)
    OUTPUT = 3  # on the carriage's motion, after the library's effects


@dataclass(frozen=True)
class WorldStep:
    """What a per-step world effect reads: the signed speed, the step's duration (s), the
    session's travel before it (mm), the previous step's speed (mm/s, 0 from rest) and whether
    the other axis is moving as the step starts (`Motions`)."""

    v_mm_s: np.ndarray
    t_s: np.ndarray
    travel_mm: float
    v_prev_mm_s: float
    other_moving: bool = False


class WorldEffect(PhysicalEffect):
    """A world-only effect: `kind` is its plant-file discriminator."""

    kind: str
    stage: ClassVar[WorldStage]
    #: its outcome is random (noise to any predictor; a noise floor keeps it)
    random: ClassVar[bool] = False

    def apply(self, u_mm: np.ndarray, st: WorldStep) -> np.ndarray:
        """A per-step world effect on the step the drive executes."""
        raise NotImplementedError(f"{self.kind} acts at stage {self.stage.name}, not per step")


class SpeedLimit(WorldEffect):
    """The drive caps its speed at `max_mm_s`; a step has `T + dwell_s` to finish, so it
    covers min(|u|, max_mm_s·(T + dwell_s)) and the rest lands in the next step."""

    after_motor_sensor: ClassVar[bool] = False  # the drive sees it (plant/sensing.py)

    kind: Literal["speed_limit"] = "speed_limit"
    max_mm_s: float = Field(gt=0.0, le=1000.0)
    dwell_s: float = Field(ge=0.0, le=10.0)
    stage: ClassVar[WorldStage] = WorldStage.TIMING

    def late_mm(self, u_mm: np.ndarray, t_s: np.ndarray) -> np.ndarray:
        """What of each step lands in the next one."""
        a = np.abs(u_mm)
        return np.sign(u_mm) * (a - np.minimum(a, self.max_mm_s * (t_s + self.dwell_s)))


class DirectionLead(WorldEffect):
    """The lead differs by direction: u·(1 + forward_ratio) forward, u·(1 + backward_ratio)
    back."""

    kind: Literal["direction_lead"] = "direction_lead"
    forward_ratio: float = Field(ge=-0.5, le=0.5)
    backward_ratio: float = Field(ge=-0.5, le=0.5)
    stage: ClassVar[WorldStage] = WorldStage.STEP
    rank: ClassVar[int] = 0

    def apply(self, u_mm: np.ndarray, st: WorldStep) -> np.ndarray:
        return u_mm * (1.0 + np.where(u_mm >= 0, self.forward_ratio, self.backward_ratio))


class WarmupDrift(WorldEffect):
    """A screw warming up, then settling: u·(1 + ratio·(1 − exp(−s/length_m))), `s` the
    distance travelled in the session (m)."""

    kind: Literal["warmup_drift"] = "warmup_drift"
    ratio: float = Field(ge=-0.5, le=0.5)
    length_m: float = Field(gt=0.0, le=1000.0)
    stage: ClassVar[WorldStage] = WorldStage.STEP
    rank: ClassVar[int] = 1

    def apply(self, u_mm: np.ndarray, st: WorldStep) -> np.ndarray:
        return u_mm * (1.0 + self.ratio * (1.0 - math.exp(-st.travel_mm * 1e-3 / self.length_m)))


class AccelSlip(WorldEffect):
    """The step loses loss_mm_per_mm_s2·max(0, |a| − knee_mm_s2) (at most |u|),
    a = (|v| − |v_prev|)/T the acceleration from the previous step's speed (from rest at a
    run's start)."""

    kind: Literal["accel_slip"] = "accel_slip"
    knee_mm_s2: float = Field(ge=0.0, le=1e5)
    loss_mm_per_mm_s2: float = Field(ge=0.0, le=1.0)
    stage: ClassVar[WorldStage] = WorldStage.STEP
    rank: ClassVar[int] = 2

    def apply(self, u_mm: np.ndarray, st: WorldStep) -> np.ndarray:
        acc = np.abs(np.abs(st.v_mm_s) - st.v_prev_mm_s) / np.maximum(st.t_s, 1e-9)
        excess = self.loss_mm_per_mm_s2 * np.maximum(0.0, acc - self.knee_mm_s2)
        return u_mm - np.sign(u_mm) * np.minimum(excess, np.abs(u_mm))


class CrossAxisLoss(WorldEffect):
    """Friction from the other axis: a step that starts while the other axis is moving loses
    `loss_mm` (at most |u|): the catheter's twist held back in the introducer while it
    advances. A combined step starts the translation first, then the rotation (the executor's
    order), so it is the rotation's: its section's `world`, `loss_deg`."""

    kind: Literal["cross_axis_loss"] = "cross_axis_loss"
    loss_mm: float = Field(ge=0.0, le=5.0)
    stage: ClassVar[WorldStage] = WorldStage.STEP
    rank: ClassVar[int] = 3

    def apply(self, u_mm: np.ndarray, st: WorldStep) -> np.ndarray:
        if not st.other_moving:
            return u_mm
        return u_mm - np.sign(u_mm) * np.minimum(self.loss_mm, np.abs(u_mm))


class MissedSteps(WorldEffect):
    """With probability `probability` a step loses `loss_mm` (the motor slipped a few steps;
    random, so part of the noise an oracle cannot know)."""

    after_motor_sensor: ClassVar[bool] = False  # the drive sees it (plant/sensing.py)

    kind: Literal["missed_steps"] = "missed_steps"
    probability: float = Field(ge=0.0, le=0.5)
    loss_mm: float = Field(ge=0.0, le=5.0)
    stage: ClassVar[WorldStage] = WorldStage.RANDOM
    random: ClassVar[bool] = True

    def draw_mm(self, u_mm: float, rng: np.random.Generator) -> float:
        """The step after a possible slip (one random draw)."""
        if rng.random() < self.probability:
            return u_mm - math.copysign(min(self.loss_mm, abs(u_mm)), u_mm)
        return u_mm


class DahlHysteresis(WorldEffect):
    """Smooth hysteresis on the output (Dahl): the carriage lags the drive train by h, which
    approaches ±width_mm with each mm moved, exponentially over length_mm:
    h ← s·W + (h − s·W)·exp(−|d|/L), d ← d − Δh."""

    kind: Literal["dahl_hysteresis"] = "dahl_hysteresis"
    width_mm: float = Field(ge=0.0, le=5.0)
    length_mm: float = Field(gt=0.0, le=100.0)
    stage: ClassVar[WorldStage] = WorldStage.OUTPUT

    def lag_mm(self, h_mm: float, d_mm: np.ndarray) -> np.ndarray:
        """The lag after a move `d_mm` of the drive train from lag `h_mm`."""
        target = np.sign(d_mm) * self.width_mm
        return target + (h_mm - target) * np.exp(-np.abs(d_mm) / self.length_mm)


_CLASSES: tuple[type[WorldEffect], ...] = (
    SpeedLimit,
    DirectionLead,
    WarmupDrift,
    AccelSlip,
    CrossAxisLoss,
    MissedSteps,
    DahlHysteresis,
)
WORLD_TYPES: dict[str, type[WorldEffect]] = {
    c.model_fields["kind"].default: c
    for c in sorted(_CLASSES, key=lambda c: (int(c.stage), c.rank))
}
#: the order the kinds act in
KINDS = tuple(WORLD_TYPES)
#: kinds whose outcome is random (noise to any predictor)
RANDOM_KINDS = tuple(k for k, c in WORLD_TYPES.items() if c.random)
if TYPE_CHECKING:
    AnyWorldEffect = WorldEffect
else:
    AnyWorldEffect = Annotated[Union[_CLASSES], Field(discriminator="kind")]  # noqa: UP007
_ADAPTER: TypeAdapter[list[WorldEffect]] = TypeAdapter(list[AnyWorldEffect])


def parse(section: list[dict[str, Any]]) -> list[WorldEffect]:
    """The `world` section, typed; one `ValueError` line for a bad entry."""
    try:
        effects = _ADAPTER.validate_python(section)
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(x) for x in first["loc"])
        raise ValueError(f"world.{where}: {first['msg']}") from None
    kinds = [e.kind for e in effects]
    if len(set(kinds)) != len(kinds):
        raise ValueError(f"world: each kind may appear once, got {kinds}")
    return sorted(effects, key=lambda e: KINDS.index(e.kind))


def noise_only(section: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The section's random kinds alone (the noise a floor keeps)."""
    return [w for w in section if w.get("kind") in RANDOM_KINDS]


class Motions:
    """The world one robot's simulated axes share: each axis's latest move (its drive's key:
    the axis, or the AZD-KD's device id) as a span of the clock's seconds, so that one axis's
    physics can read whether another is moving."""

    def __init__(self) -> None:
        self._spans: dict[Hashable, tuple[float, float]] = {}

    def begin(self, key: Hashable, t0_s: float, t1_s: float) -> None:
        """Axis `key` starts a move at `t0_s`, planned to end at `t1_s`."""
        self._spans[key] = (t0_s, t1_s)

    def end(self, key: Hashable, t_s: float) -> None:
        """Axis `key` is at rest from `t_s` (its move completed or stopped)."""
        t0, t1 = self._spans.get(key, (t_s, t_s))
        self._spans[key] = (t0, min(t1, max(t0, t_s)))

    def other_moving(self, key: Hashable) -> bool:
        """Whether another axis is moving as `key`'s latest move starts."""
        if key not in self._spans:
            return False
        t = self._spans[key][0]
        return any(t0 <= t < t1 for k, (t0, t1) in self._spans.items() if k != key)

    def attach(self, sim: object, key: Hashable) -> None:
        """A drive's simulator reads this world as axis `key` (a library simulator, with no
        world-only physics, has nothing to read)."""
        if isinstance(sim, WorldSimulator):
            sim.other_moving = lambda: self.other_moving(key)


class WorldSimulator:
    """`PlantSimulator`'s interface (`reset`, `anchor`, `step`, `preview`, `position_mm`,
    `command_mm`, `travel_mm`) with the world-only physics around the library's."""

    def __init__(self, spec: PlantSpec, seed: int | None = None, *, noise: bool = True) -> None:
        self.spec = spec
        self.inner = PlantSimulator(spec.model_copy(update={"world": []}), seed, noise=noise)
        self.noise = noise
        self.rng = np.random.default_rng(None if seed is None else seed + 7919)
        effects = parse(spec.world)

        def slot(stage: WorldStage) -> Any:
            return next((e for e in effects if e.stage is stage), None)

        self._limit: SpeedLimit | None = slot(WorldStage.TIMING)
        self._steps = [e for e in effects if e.stage is WorldStage.STEP]
        self._missed: MissedSteps | None = slot(WorldStage.RANDOM)
        self._dahl: DahlHysteresis | None = slot(WorldStage.OUTPUT)
        self.travel_mm = 0.0
        #: whether the other axis is moving as this step starts (a drive attaches `Motions`)
        self.other_moving: Callable[[], bool] = lambda: False
        self.reset(0.0)

    def reset(self, start_mm: float) -> None:
        self.anchor(start_mm, start_mm)

    def anchor(self, command_mm: float, position_mm: float) -> None:
        self.inner.anchor(command_mm, position_mm)
        self.command_mm = float(command_mm)
        self._seen_command = self.command_mm
        self.position_mm = float(position_mm)
        self._h = 0.0  # Dahl lag
        self._late = 0.0  # what the speed limit left to land in the next step
        self._v_prev = 0.0  # the previous step's speed (from rest)

    def _absorb_rewrite(self) -> None:
        if self.command_mm != self._seen_command:
            self.inner.command_mm += self.command_mm - self._seen_command
            self._seen_command = self.command_mm

    def _pre(self, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The step the library's physics sees, and what lands in the next step."""
        t = np.abs(u) / np.maximum(np.abs(v), 1e-9)
        late = np.zeros_like(u)
        if self._limit is not None:
            late = self._limit.late_mm(u, t)
            u = u - late
        u = u + self._late
        st = WorldStep(v, t, self.travel_mm, self._v_prev, self.other_moving())
        for e in self._steps:
            u = e.apply(u, st)
        return u, late

    def preview(self, u_mm: np.ndarray, v_mm_s: float) -> np.ndarray:
        """Noise-free displacement of each candidate step (nothing changes)."""
        self._absorb_rewrite()
        u = np.asarray(u_mm, dtype=float)
        v = np.copysign(abs(v_mm_s), u)
        eff, _ = self._pre(u, v)
        d = self.inner.preview(eff, abs(v_mm_s))
        if self._dahl is not None:
            d = d - (self._dahl.lag_mm(self._h, d) - self._h)
        return np.where(u != 0, d, 0.0)

    def step(self, u_mm: float, v_mm_s: float) -> float:
        self._absorb_rewrite()
        if not u_mm:
            self.inner.step(0.0, 0.0)
            return 0.0
        eff_a, late_a = self._pre(np.array([u_mm]), np.array([v_mm_s]))
        eff, self._late = float(eff_a[0]), float(late_a[0])
        if self.noise and self._missed is not None:
            eff = self._missed.draw_mm(eff, self.rng)
        inner_before = self.inner.position_mm
        self.inner.step(eff, v_mm_s)
        d = self.inner.position_mm - inner_before
        if self._dahl is not None:
            h1 = float(self._dahl.lag_mm(self._h, np.array([d]))[0])
            d -= h1 - self._h
            self._h = h1
        self._v_prev = abs(v_mm_s)
        self.command_mm += u_mm
        self._seen_command = self.command_mm
        self.travel_mm += abs(u_mm)
        self.position_mm += d
        return d
