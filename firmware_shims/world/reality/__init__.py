"""World-only physics: what a real drive train does that the analysis library cannot name.

A plant file's `world` section (a list of entries, each with a `kind`) is read here and
nowhere else: the analysis (tools/analysis) never imports this module, and the plant module
passes the section through unread. `WorldSimulator` wraps the library's `PlantSimulator` with
the same interface, so both simulated drives (`SimDrive`, the register-level AZD-KD simulator)
run it through `PlantSpec.simulator` — one implementation.

Per step, in this order (machine units: mm, mm/s, s; `u` the step the drive executes, `v` its
signed speed, `T = |u|/|v|` its duration):

    speed_limit      the drive caps its speed at `max_mm_s`; a step has `T + dwell_s` to
                     finish, so it covers min(|u|, max_mm_s·(T + dwell_s)) and the rest lands
                     in the next step
    direction_lead   the lead differs by direction: u·(1 + forward_ratio) forward,
                     u·(1 + backward_ratio) back
    warmup_drift     a screw warming up, then settling: u·(1 + ratio·(1 − exp(−s/length_m))),
                     `s` the distance travelled in the session (m)
    accel_slip       the step loses loss_mm_per_mm_s2·max(0, |a| − knee_mm_s2) (at most |u|),
                     a = (|v| − |v_prev|)/T the acceleration from the previous step's speed
                     (from rest at a run's start)
    missed_steps     with probability `probability` a step loses `loss_mm` (the motor slipped
                     a few steps; random, so part of the noise an oracle cannot know)

then the library's effects on the result, then

    dahl_hysteresis  smooth hysteresis on the output (Dahl): the carriage lags the drive
                     train by h, which approaches ±width_mm with each mm moved, exponentially
                     over length_mm: h ← s·W + (h − s·W)·exp(−|d|/L), d ← d − Δh
"""

from __future__ import annotations

import math
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, TypeAdapter, ValidationError

from firmware_shims.world.plant import PlantSimulator, PlantSpec


class _World(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)


class SpeedLimit(_World):
    kind: Literal["speed_limit"] = "speed_limit"
    max_mm_s: float = Field(gt=0.0, le=1000.0)
    dwell_s: float = Field(ge=0.0, le=10.0)


class DirectionLead(_World):
    kind: Literal["direction_lead"] = "direction_lead"
    forward_ratio: float = Field(ge=-0.5, le=0.5)
    backward_ratio: float = Field(ge=-0.5, le=0.5)


class WarmupDrift(_World):
    kind: Literal["warmup_drift"] = "warmup_drift"
    ratio: float = Field(ge=-0.5, le=0.5)
    length_m: float = Field(gt=0.0, le=1000.0)


class AccelSlip(_World):
    kind: Literal["accel_slip"] = "accel_slip"
    knee_mm_s2: float = Field(ge=0.0, le=1e5)
    loss_mm_per_mm_s2: float = Field(ge=0.0, le=1.0)


class MissedSteps(_World):
    kind: Literal["missed_steps"] = "missed_steps"
    probability: float = Field(ge=0.0, le=0.5)
    loss_mm: float = Field(ge=0.0, le=5.0)


class DahlHysteresis(_World):
    kind: Literal["dahl_hysteresis"] = "dahl_hysteresis"
    width_mm: float = Field(ge=0.0, le=5.0)
    length_mm: float = Field(gt=0.0, le=100.0)


WorldEffect = Annotated[
    SpeedLimit | DirectionLead | WarmupDrift | AccelSlip | MissedSteps | DahlHysteresis,
    Field(discriminator="kind"),
]
KINDS = (
    "speed_limit",
    "direction_lead",
    "warmup_drift",
    "accel_slip",
    "missed_steps",
    "dahl_hysteresis",
)
#: kinds whose outcome is random (noise to any predictor)
RANDOM_KINDS = ("missed_steps",)
_ADAPTER: TypeAdapter[list[WorldEffect]] = TypeAdapter(list[WorldEffect])


def parse(section: list[dict[str, Any]]) -> list[Any]:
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


class WorldSimulator:
    """`PlantSimulator`'s interface (`reset`, `anchor`, `step`, `preview`, `position_mm`,
    `command_mm`, `travel_mm`) with the world-only physics around the library's."""

    def __init__(self, spec: PlantSpec, seed: int | None = None, *, noise: bool = True) -> None:
        self.spec = spec
        self.inner = PlantSimulator(spec.model_copy(update={"world": []}), seed, noise=noise)
        self.noise = noise
        self.rng = np.random.default_rng(None if seed is None else seed + 7919)
        by = {e.kind: e for e in parse(spec.world)}
        self._limit: SpeedLimit | None = by.get("speed_limit")
        self._lead: DirectionLead | None = by.get("direction_lead")
        self._warm: WarmupDrift | None = by.get("warmup_drift")
        self._slip: AccelSlip | None = by.get("accel_slip")
        self._missed: MissedSteps | None = by.get("missed_steps")
        self._dahl: DahlHysteresis | None = by.get("dahl_hysteresis")
        self.travel_mm = 0.0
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
        a = np.abs(u)
        speed = np.maximum(np.abs(v), 1e-9)
        t = a / speed
        late = np.zeros_like(u)
        lim = self._limit
        if lim is not None:
            covered = np.minimum(a, lim.max_mm_s * (t + lim.dwell_s))
            late = np.sign(u) * (a - covered)
            u = u - late
        u = u + self._late
        if self._lead is not None:
            ratio = np.where(u >= 0, self._lead.forward_ratio, self._lead.backward_ratio)
            u = u * (1.0 + ratio)
        if self._warm is not None:
            w = self._warm
            u = u * (1.0 + w.ratio * (1.0 - math.exp(-self.travel_mm * 1e-3 / w.length_m)))
        if self._slip is not None:
            s = self._slip
            acc = np.abs(np.abs(v) - self._v_prev) / np.maximum(t, 1e-9)
            loss = np.minimum(s.loss_mm_per_mm_s2 * np.maximum(0.0, acc - s.knee_mm_s2), np.abs(u))
            u = u - np.sign(u) * loss
        return u, late

    def _dahl_lag(self, d: np.ndarray) -> np.ndarray:
        """The lag after a move `d` of the drive train (Dahl's exponential approach)."""
        dh = self._dahl
        assert dh is not None
        target = np.sign(d) * dh.width_mm
        return target + (self._h - target) * np.exp(-np.abs(d) / dh.length_mm)

    def preview(self, u_mm: np.ndarray, v_mm_s: float) -> np.ndarray:
        """Noise-free displacement of each candidate step (nothing changes)."""
        self._absorb_rewrite()
        u = np.asarray(u_mm, dtype=float)
        v = np.copysign(abs(v_mm_s), u)
        eff, _ = self._pre(u, v)
        d = self.inner.preview(eff, abs(v_mm_s))
        if self._dahl is not None:
            d = d - (self._dahl_lag(d) - self._h)
        return np.where(u != 0, d, 0.0)

    def step(self, u_mm: float, v_mm_s: float) -> float:
        self._absorb_rewrite()
        if not u_mm:
            self.inner.step(0.0, 0.0)
            return 0.0
        eff_a, late_a = self._pre(np.array([u_mm]), np.array([v_mm_s]))
        eff, self._late = float(eff_a[0]), float(late_a[0])
        if self.noise and self._missed is not None and self.rng.random() < self._missed.probability:
            eff -= math.copysign(min(self._missed.loss_mm, abs(eff)), eff)
        inner_before = self.inner.position_mm
        self.inner.step(eff, v_mm_s)
        d = self.inner.position_mm - inner_before
        if self._dahl is not None:
            h1 = float(self._dahl_lag(np.array([d]))[0])
            d -= h1 - self._h
            self._h = h1
        self._v_prev = abs(v_mm_s)
        self.command_mm += u_mm
        self._seen_command = self.command_mm
        self.travel_mm += abs(u_mm)
        self.position_mm += d
        return d
