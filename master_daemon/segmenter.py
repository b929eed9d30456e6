"""Step segmentation: turns the knob's continuous travel into discrete step commands.

`uniform`: fixed steps of `step_mm` (the paper's experiments, 1–10 mm); a remainder smaller
than a step is sent once the knob has rested `rest_s`, so the slave always ends where the master
is. `varying`: the operator's own increments — whatever the knob travelled is sent when it comes
to rest (at least `min_step_mm`), capped at `max_step_mm` per step while it keeps moving; a
remainder below `min_step_mm` is sent once the knob has settled for `settle_s`.

Conservation: once the knob has settled, the sum of sent steps equals the knob's travel (outside
the clutch, which the motion source applies) to `resolution_mm` — set it to the encoder's count
size — for any motion (tests/test_segmenter.py checks it with hypothesis).

Nothing is ever dropped: motion that arrives while a step is outstanding stays *pending* (knob
travel minus what was sent) and is carried into the next step. Motion the slave refused
(`discard`) is deliberately given up so that it never turns into a late jump.

Speed limit: each step's velocity is measured from the sample timestamps over the motion that
made it. If the operator moves faster than `speed_limit_mm_s` (default 16 mm/s, the paper's
recommendation) the step is still sent whole but at the limit speed: the slave never moves
faster than the limit, falls behind for a moment, and the extra travel is carried as pending.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field


class SegmenterConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")
    mode: Literal["uniform", "varying"] = "uniform"
    step_mm: float = Field(default=5.0, ge=1.0, le=10.0)  # uniform step size (machine units)
    min_step_mm: float = Field(default=0.05, gt=0.0)  # varying mode: smallest step sent
    max_step_mm: float = Field(default=10.0, gt=0.0, le=50.0)
    rest_s: float = Field(default=0.15, gt=0.0)  # the knob is at rest after this long still
    resolution_mm: float = Field(default=0.001, gt=0.0)  # smaller motion is encoder noise
    speed_limit_mm_s: float = Field(default=16.0, gt=0.0)
    settle_s: float = Field(default=1.0, gt=0.0)  # varying: then send a sub-min_step remainder


class RotationSegmenterConfig(BaseModel):
    """The rotary collector's segmentation, in degrees (varying by default: a twist is sent as
    the operator made it)."""

    model_config = ConfigDict(extra="forbid")
    mode: Literal["uniform", "varying"] = "varying"
    step_deg: float = Field(default=5.0, gt=0.0, le=90.0)
    min_step_deg: float = Field(default=0.5, gt=0.0)
    max_step_deg: float = Field(default=45.0, gt=0.0, le=360.0)
    rest_s: float = Field(default=0.15, gt=0.0)
    resolution_deg: float = Field(default=0.01, gt=0.0)
    speed_limit_deg_s: float = Field(default=180.0, gt=0.0)
    settle_s: float = Field(default=1.0, gt=0.0)


@dataclass(frozen=True, slots=True)
class SegmentParams:
    """Either configuration in machine units (mm or degrees), as the Segmenter works in them."""

    mode: str
    step_mu: float
    min_step_mu: float
    max_step_mu: float
    rest_s: float
    resolution_mu: float
    speed_limit_mu_s: float
    settle_s: float

    @classmethod
    def of(cls, c: SegmenterConfig | RotationSegmenterConfig) -> SegmentParams:
        if isinstance(c, RotationSegmenterConfig):
            return cls(c.mode, c.step_deg, c.min_step_deg, c.max_step_deg, c.rest_s,
                       c.resolution_deg, c.speed_limit_deg_s, c.settle_s)
        return cls(c.mode, c.step_mm, c.min_step_mm, c.max_step_mm, c.rest_s, c.resolution_mm,
                   c.speed_limit_mm_s, c.settle_s)


@dataclass(frozen=True, slots=True)
class PlannedStep:
    delta_mu: float
    master_v_mu_s: float  # signed, capped at the speed limit
    master_mu: float  # knob position (effective) when the step was cut
    t_s: float  # when the step was cut
    measured_v_mu_s: float  # the operator's real speed (before the cap)


HISTORY_SAMPLES = 20_000


class Segmenter:
    """One axis. Feed samples with `update`, take a step with `next_step` when the link is ready,
    `commit` it once sent (or `discard` it if the slave refused it)."""

    def __init__(self, config: SegmenterConfig | RotationSegmenterConfig) -> None:
        self.config = config
        self.p = SegmentParams.of(config)
        self.origin_mu: float | None = None
        self.sent_mu = 0.0  # sum of committed steps
        self.discarded_mu = 0.0  # travel given up (refused by the slave, or re-based)
        self.position_mu = 0.0  # last effective knob position
        self._t = 0.0
        self._last_move_t = -math.inf
        # (time, position) of recent samples where the knob moved: a step's velocity is its
        # displacement over the time the knob took to cover it
        self._history: deque[tuple[float, float]] = deque(maxlen=HISTORY_SAMPLES)
        self.limited_steps = 0  # steps sent at the speed limit because the hand was faster

    @property
    def pending_mu(self) -> float:
        if self.origin_mu is None:
            return 0.0
        return self.position_mu - self.origin_mu - self.discarded_mu - self.sent_mu

    def travel_mu(self) -> float:
        return 0.0 if self.origin_mu is None else self.position_mu - self.origin_mu

    def update(self, t_s: float, position_mu: float) -> None:
        if self.origin_mu is None:
            self.origin_mu = position_mu
            self.position_mu = position_mu
            self._t = t_s
            return
        if abs(position_mu - self.position_mu) >= self.p.resolution_mu * 0.5:
            if not self._history or self._history[-1][0] != self._t:
                self._history.append((self._t, self.position_mu))  # where the motion started
            self._history.append((t_s, position_mu))
            self._last_move_t = t_s
        self.position_mu = position_mu
        self._t = t_s

    def at_rest(self, now_s: float) -> bool:
        """Rest must be *observed*: a sample taken `rest_s` after the last motion. A stalled
        sampler (a starved process) must not look like a hand at rest."""
        return min(now_s, self._t) - self._last_move_t >= self.p.rest_s

    def next_step(self, now_s: float) -> PlannedStep | None:
        cfg = self.p
        pending = self.pending_mu
        size = abs(pending)
        resting = self.at_rest(now_s)
        if cfg.mode == "uniform":
            if size >= cfg.step_mu - 1e-9:
                delta = math.copysign(cfg.step_mu, pending)
            elif resting and size >= cfg.resolution_mu:
                delta = pending
            else:
                return None
        else:
            if size >= cfg.max_step_mu:
                delta = math.copysign(cfg.max_step_mu, pending)
            elif (resting and size >= cfg.min_step_mu) or (
                size >= cfg.resolution_mu
                and min(now_s, self._t) - self._last_move_t >= cfg.settle_s  # observed, too
            ):
                delta = pending
            else:
                return None
        measured = self._speed_over(abs(delta))
        speed = min(measured, cfg.speed_limit_mu_s)
        if measured > cfg.speed_limit_mu_s:
            self.limited_steps += 1
        return PlannedStep(
            delta_mu=delta,
            master_v_mu_s=math.copysign(speed, delta),
            master_mu=self.position_mu,
            t_s=now_s,
            measured_v_mu_s=math.copysign(measured, delta),
        )

    def drained(self) -> bool:
        """Nothing left to send (less than the resolution pending)."""
        return abs(self.pending_mu) < self.p.resolution_mu

    def _speed_over(self, distance_mu: float) -> float:
        """Mean knob speed over the last `distance_mu` of travel (from the sample timestamps)."""
        if not self._history:
            return 0.0
        t_end, x_end = self._history[-1]
        t_start, x_start = t_end, x_end
        for t_start, x_start in reversed(self._history):  # noqa: B007 - last pair is used
            if abs(x_end - x_start) >= distance_mu:
                break
        dt = t_end - t_start
        return abs(x_end - x_start) / dt if dt > 0 else 0.0

    def commit(self, step: PlannedStep) -> None:
        self.sent_mu += step.delta_mu

    def discard(self, delta_mu: float) -> None:
        """The slave refused this displacement: give it up (it must never move later)."""
        self.discarded_mu += delta_mu

    def rebase(self) -> float:
        """Give up all pending travel (after a fault reset or a slave restart)."""
        pending = self.pending_mu
        self.discarded_mu += pending
        return pending
