"""Step segmentation: turns the knob's continuous travel into discrete step commands.

`uniform`: fixed steps of `step_mu` (the paper's experiments, 1–10 mm); a remainder smaller
than a step is sent once the knob has rested `rest_s`, so the slave always ends where the master
is. `varying`: the operator's own increments — whatever the knob travelled is sent when it comes
to rest (at least `min_step_mu`), capped at `max_step_mu` per step while it keeps moving; a
remainder below `min_step_mu` is sent once the knob has settled for `settle_s`. Each observed rest
is marked, so increments the operator made while a step was outstanding are still sent one by
one, each at its own speed — a slow link or a loaded machine never merges them.

Conservation: once the knob has settled, the sum of sent steps equals the knob's travel (outside
the clutch, which the motion source applies) to `resolution_mu` — set it to the encoder's count
size — for any motion (tests/test_segmenter.py checks it with hypothesis).

Nothing is ever dropped: motion that arrives while a step is outstanding stays *pending* (knob
travel minus what was sent) and is carried into the next step. The bookkeeping of sent, given
up and pending travel belongs to the axis's `AxisFrame` (axis_frame.py): motion the slave
refused is given up there so that it never turns into a late jump.

Speed limit: each step's velocity is measured from the sample timestamps over the motion that
made it. If the operator moves faster than `speed_limit_mu_s` (default 16 mm/s, the paper's
recommendation) the step is still sent whole but at the limit speed: the slave never moves
faster than the limit, falls behind for a moment, and the extra travel is carried as pending.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from firmware_shims.daemon.config import machine_units
from master_daemon.axis_frame import AxisFrame


class SegmenterConfig(BaseModel):
    """One axis' segmentation, in machine units (mm for translation, degrees for rotation; keys
    may say `_mm`/`_deg`). The defaults are the translation's; `rotation_segmenter()` gives the
    rotary collector's."""

    model_config = ConfigDict(extra="forbid", populate_by_name=True)
    mode: Literal["uniform", "varying"] = "uniform"
    #: uniform step size (the paper's steps: 1–10 mm)
    step_mu: float = Field(default=5.0, gt=0.0, le=360.0, validation_alias=machine_units("step"))
    #: varying mode: the smallest step sent
    min_step_mu: float = Field(default=0.05, gt=0.0, validation_alias=machine_units("min_step"))
    max_step_mu: float = Field(
        default=10.0, gt=0.0, le=360.0, validation_alias=machine_units("max_step")
    )
    rest_s: float = Field(default=0.15, gt=0.0)  # the knob is at rest after this long still
    #: smaller motion is encoder noise
    resolution_mu: float = Field(
        default=0.001, gt=0.0, validation_alias=machine_units("resolution")
    )
    speed_limit_mu_s: float = Field(
        default=16.0, gt=0.0, validation_alias=machine_units("speed_limit", "_s")
    )
    settle_s: float = Field(default=1.0, gt=0.0)  # varying: then send a sub-min_step remainder


def translation_segmenter() -> SegmenterConfig:
    return SegmenterConfig()


def rotation_segmenter() -> SegmenterConfig:
    """Varying by default: a twist is sent as the operator made it."""
    return SegmenterConfig(
        mode="varying",
        step_mu=5.0,
        min_step_mu=0.5,
        max_step_mu=45.0,
        resolution_mu=0.01,
        speed_limit_mu_s=180.0,
    )


@dataclass(frozen=True, slots=True)
class PlannedStep:
    delta_mu: float
    master_v_mu_s: float  # signed, capped at the speed limit
    master_mu: float  # knob position (effective) when the step was cut
    t_s: float  # when the step was cut
    measured_v_mu_s: float  # the operator's real speed (before the cap)


HISTORY_SAMPLES = 20_000
MAX_REST_MARKS = 1_000


@dataclass(frozen=True, slots=True)
class RestMark:
    """The knob came to rest: its travel then, when its motion ended, and the frame's epoch."""

    travel_mu: float
    t_s: float
    epoch: int


class Segmenter:
    """One axis. Feed samples with `update`, take a step with `next_step` when the link is ready;
    the axis's `frame` records it once acknowledged (`frame.commit`) or refused
    (`frame.give_up`)."""

    def __init__(self, config: SegmenterConfig, frame: AxisFrame | None = None) -> None:
        self.config = config
        self.p = config
        self.frame = frame if frame is not None else AxisFrame()
        self.origin_mu: float | None = None
        self.position_mu = 0.0  # last effective knob position
        self._t = 0.0
        self._last_move_t = -math.inf
        self._rest_marked = True  # the rest since the last motion has been marked
        self._rests: deque[RestMark] = deque(maxlen=MAX_REST_MARKS)  # varying mode
        # (time, position) of recent samples where the knob moved: a step's velocity is its
        # displacement over the time the knob took to cover it
        self._history: deque[tuple[float, float]] = deque(maxlen=HISTORY_SAMPLES)
        self.limited_steps = 0  # steps sent at the speed limit because the hand was faster

    @property
    def pending_mu(self) -> float:
        return self.frame.pending(self.travel_mu())

    def travel_mu(self) -> float:
        return 0.0 if self.origin_mu is None else self.position_mu - self.origin_mu

    def hand_mu(self) -> float:
        """Where the knob is, in the slave's frame."""
        return self.frame.master_mu(self.travel_mu())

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
            self._rest_marked = False
        elif not self._rest_marked and t_s - self._last_move_t >= self.p.rest_s:
            self._rest_marked = True
            if self.p.mode == "varying":
                self._rests.append(
                    RestMark(position_mu - self.origin_mu, self._last_move_t, self.frame.epoch)
                )
        self.position_mu = position_mu
        self._t = t_s

    def at_rest(self, now_s: float) -> bool:
        """Rest must be *observed*: a sample taken `rest_s` after the last motion. A stalled
        sampler (a starved process) must not look like a hand at rest."""
        return min(now_s, self._t) - self._last_move_t >= self.p.rest_s

    def next_step(self, now_s: float) -> PlannedStep | None:
        cfg = self.p
        if cfg.mode == "varying" and (backlog := self._backlog_step(now_s)) is not None:
            return backlog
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
        return self._planned(delta, now_s, self._speed_over(abs(delta)))

    def companion_step(self, now_s: float, until_s: float | None = None) -> PlannedStep | None:
        """This axis's motion as a step to go with the other axis's step (a combined step).
        `until_s`: when the hand reached the end of that step; this one is what the hand had
        done on this axis by then, so that the two stay coupled as the hand made them even when
        the link lags behind the hand. Varying mode: at least `min_step_mu`, at most
        `max_step_mu`, at the speed the hand made it; uniform mode: its own next step if one
        is ready (a uniform step is never cut short)."""
        cfg = self.p
        if cfg.mode != "varying":
            return self.next_step(now_s)
        if until_s is None or until_s >= self._t:
            pending, end_t = self.pending_mu, math.inf
        else:
            pending, end_t = self.frame.pending(self.travel_at(until_s)), until_s
        if abs(pending) < max(cfg.min_step_mu, cfg.resolution_mu):
            return None
        delta = (
            pending if abs(pending) < cfg.max_step_mu else math.copysign(cfg.max_step_mu, pending)
        )
        return self._planned(delta, now_s, self._speed_over(abs(delta), end_t))

    def travel_at(self, t_s: float) -> float:
        """The knob's travel from its origin at time `t_s` (the last sample then), from the
        recent samples where it moved."""
        if self.origin_mu is None:
            return 0.0
        position = self.position_mu
        for t, x in reversed(self._history):
            position = x
            if t <= t_s:
                break
        return position - self.origin_mu

    def _backlog_step(self, now_s: float) -> PlannedStep | None:
        """Varying mode: an increment that came to rest before the knob moved on (the link was
        busy meanwhile) goes alone, at the speed it was made. A rest that is still the current
        one is left to the ordinary rules."""
        cfg = self.p
        while self._rests:
            mark = self._rests[0]
            remaining = self.frame.pending(mark.travel_mu)
            if mark.epoch != self.frame.epoch or abs(remaining) < cfg.resolution_mu:
                self._rests.popleft()  # re-based away, or sent
                continue
            if mark.t_s >= self._last_move_t:
                return None  # the knob is still resting there
            if abs(remaining) < cfg.min_step_mu:
                self._rests.popleft()  # a twitch: it goes with the next increment
                continue
            delta = (
                remaining
                if abs(remaining) < cfg.max_step_mu
                else math.copysign(cfg.max_step_mu, remaining)
            )
            return self._planned(delta, now_s, self._speed_over(abs(delta), mark.t_s))
        return None

    def _planned(self, delta: float, now_s: float, measured: float) -> PlannedStep:
        cfg = self.p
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

    def _speed_over(self, distance_mu: float, end_t_s: float = math.inf) -> float:
        """Mean knob speed over the last `distance_mu` of travel up to `end_t_s` (from the sample
        timestamps)."""
        samples = (p for p in reversed(self._history) if p[0] <= end_t_s)
        end = next(samples, None)
        if end is None:
            return 0.0
        t_end, x_end = end
        t_start, x_start = t_end, x_end
        for t_start, x_start in samples:  # noqa: B007 - last pair is used
            if abs(x_end - x_start) >= distance_mu:
                break
        dt = t_end - t_start
        return abs(x_end - x_start) / dt if dt > 0 else 0.0

    def rebase(self, why: str) -> float:
        """Give up all pending travel (after a fault, a slave restart, a source fault)."""
        return self.frame.rebase(self.travel_mu(), why)
