"""The master handle as a `MotionSource`: two quadrature encoders (translation along the 120 mm
handle, the 5000 CPR rotary collector), the clutch switch, and the PCF8591 (clamp lever,
battery; the force indicator on its DAC).

The same code runs on the Pi (LS7366R/gpiod, smbus2, gpiod) and in CI over the simulated chips.
What it guarantees to the master daemon:
- the clutch: while the remote switch is pressed, knob motion is absorbed, not reported;
  released, motion resumes from the new knob position with no jump (travel is unlimited);
- bad input is never motion: an encoder error burst, a dead counter, a chattering switch, a
  silent or out-of-range ADC, a critically low battery latch `fault` (with a reason) and freeze
  the reported position; the fault clears only once the cause is gone *and* the operator
  re-arms (press and release the remote switch), and even then the knob's motion during the
  fault is absorbed like clutch travel.
"""

from __future__ import annotations

import time
from collections import deque
from typing import Any

import structlog
from pydantic import BaseModel, ConfigDict, Field

from firmware_shims.adc.pcf8591 import AnalogConfig, AnalogMonitor
from firmware_shims.daemon.clock import Clock
from firmware_shims.encoder import Encoder, EncoderError
from firmware_shims.gpio import DebouncedSwitch, SwitchConfig
from firmware_shims.motion import KnobSample, MotionSource

log = structlog.get_logger("handle")


class HandleConfig(BaseModel):
    """Calibration and fault thresholds of the handle (see docs/master-hardware.md)."""

    model_config = ConfigDict(extra="forbid")
    # 5000 CPR × 4 on a 40 mm/rev belt pulley: 500 counts per mm (calibrate: docs)
    translation_counts_per_mm: float = Field(default=500.0, gt=0.0)
    rotation_counts_per_deg: float = Field(default=4 * 5000 / 360, gt=0.0)
    translation_sign: int = Field(default=1, ge=-1, le=1)
    rotation_sign: int = Field(default=1, ge=-1, le=1)
    error_window_s: float = Field(default=0.5, gt=0.0)
    error_burst_n: int = Field(default=5, ge=1)  # encoder errors in the window: fault
    max_knob_speed_mm_s: float = Field(default=1000.0, gt=0.0)  # faster is noise, not a hand
    max_rotation_speed_deg_s: float = Field(default=7200.0, gt=0.0)
    battery_rearm_margin_v: float = Field(default=0.2, ge=0.0)
    clutch: SwitchConfig = SwitchConfig()
    analog: AnalogConfig = AnalogConfig()

    def max_counts_per_s(self, axis: int) -> float:
        """Faster than a hand can move the axis (0 translation, 1 rotation): a count jump this
        large is noise."""
        if axis == 0:
            return self.max_knob_speed_mm_s * self.translation_counts_per_mm
        return self.max_rotation_speed_deg_s * self.rotation_counts_per_deg


class ClutchGate:
    """Effective position = raw − absorbed; a sample interval's motion is absorbed when the
    gate was held at either end of it, so the effective position never jumps."""

    def __init__(self) -> None:
        self.absorbed = 0.0
        self._prev: float | None = None
        self._prev_held = False

    def update(self, raw: float, held: bool) -> float:
        if self._prev is not None and (held or self._prev_held):
            self.absorbed += raw - self._prev
        self._prev, self._prev_held = raw, held
        return raw - self.absorbed


class Handle(MotionSource):
    def __init__(
        self,
        clock: Clock,
        config: HandleConfig,
        translation: Encoder,
        rotation: Encoder,
        clutch: DebouncedSwitch,
        analog: AnalogMonitor | None,
    ) -> None:
        self.clock = clock
        self.config = config
        self.translation = translation
        self.rotation = rotation
        self.clutch = clutch
        self.analog = analog
        self._gates = (ClutchGate(), ClutchGate())
        self._errors: deque[tuple[float, int, str]] = deque()
        self.encoder_errors_n = 0
        self.fault = ""  # latched reason ("" = armed)
        self.faults_n = 0
        self._rearm_press_seen = False
        self._open_problem = ""
        self._t_open: float | None = None
        self._clamp_closed = True
        self.samples_n = 0
        self.counts = (0, 0)  # raw 4× counts (translation, rotation): for calibration
        self.last = KnobSample(t_s=0.0, translation_mm=0.0)

    # -- lifecycle -----------------------------------------------------------------------------
    async def open(self) -> None:
        problems = []
        for enc in (self.translation, self.rotation):
            try:
                await enc.open()
            except EncoderError as exc:
                problems.append(str(exc))
                log.error("encoder_open_failed", encoder=enc.name, reason=exc.reason, hint=exc.hint)
        try:
            self.clutch.pin.open()
        except OSError as exc:
            problems.append(f"clutch switch: {exc}")
        if self.analog is not None:
            await self.analog.start()
        self._open_problem = "; ".join(problems)
        self._t_open = self.clock.now()

    async def close(self) -> None:
        elapsed = self.clock.now() - self._t_open if self._t_open is not None else 0.0
        log.info(
            "handle_closed",
            elapsed_s=round(elapsed, 3),
            sample_rate_hz=round(self.samples_n / elapsed, 1) if elapsed > 0 else None,
            **self.status(),
        )
        if self.analog is not None:
            await self.analog.stop()
        for enc in (self.translation, self.rotation):
            await enc.close()
        self.clutch.pin.close()

    def show_force(self, force_n: float) -> None:
        if self.analog is not None:
            self.analog.show_force(force_n)

    # -- sampling ------------------------------------------------------------------------------
    async def read(self) -> KnobSample:
        cfg = self.config
        now = self.clock.now()
        tr = self.translation.read()
        rr = self.rotation.read()
        for r in (tr, rr):
            if r.errors_n:
                self.encoder_errors_n += r.errors_n
                self._errors.append((now, r.errors_n, r.fatal or r.error))
        self.counts = (tr.count, rr.count)
        pressed = self.clutch.sample(now)  # debounced: presses and the re-arm gesture
        engaged = self.clutch.held  # at the first contact: the clutch gate
        fatal = tr.fatal or rr.fatal
        problem = self._open_problem or fatal or self._problem(now)
        if problem and not self.fault:
            self.fault = problem
            self.faults_n += 1
            self._rearm_press_seen = False
            log.error(
                "handle_fault",
                reason=problem,
                hint="fix the cause, then press and release the remote switch to re-arm",
            )
        elif self.fault:
            self._maybe_rearm_by_switch(pressed, now, fatal)
        held = engaged or bool(self.fault)
        x = self._gates[0].update(
            cfg.translation_sign * tr.count / cfg.translation_counts_per_mm, held
        )
        rot = self._gates[1].update(
            cfg.rotation_sign * rr.count / cfg.rotation_counts_per_deg, held
        )
        if self.analog is not None and self.analog.state.clamp_closed is not None:
            self._clamp_closed = self.analog.state.clamp_closed
        self.samples_n += 1
        self.last = KnobSample(
            t_s=now,
            translation_mm=x,
            rotation_deg=rot,
            clutch_engaged=engaged,
            clamp_closed=self._clamp_closed,
            fault=self.fault,
        )
        return self.last

    def _maybe_rearm_by_switch(self, pressed: bool, now: float, fatal: str) -> None:
        if pressed:
            self._rearm_press_seen = True
        elif self._rearm_press_seen:
            self._rearm_press_seen = False
            if not fatal and not self._problem(now, rearming=True):
                log.info("rearmed", was=self.fault, by="remote switch")
                self.fault = ""
                self._errors.clear()
            else:
                log.warning("rearm_refused", reason=fatal or self._problem(now, rearming=True))

    def _problem(self, now: float, rearming: bool = False) -> str:
        """Why the handle cannot be trusted right now ("" if it can)."""
        cfg = self.config
        if self._open_problem:
            return self._open_problem
        while self._errors and now - self._errors[0][0] > cfg.error_window_s:
            self._errors.popleft()
        burst = sum(n for _, n, _ in self._errors)
        if burst >= cfg.error_burst_n:
            return (
                f"encoder error burst: {burst} errors in {cfg.error_window_s} s "
                f"(last: {self._errors[-1][2]})"
            )
        if self.clutch.fault:
            return self.clutch.fault
        if self.analog is not None:
            stale = self.analog.stale_reason(time.monotonic())
            if stale:
                return stale
            st = self.analog.state
            if st.problem:
                return st.problem
            limit = cfg.analog.battery_critical_v + (
                cfg.battery_rearm_margin_v if rearming else 0.0
            )
            if st.battery_v <= limit:
                return (
                    f"battery critically low: {st.battery_v:.2f} V "
                    f"(limit {cfg.analog.battery_critical_v} V): motion refused"
                )
        return ""

    def status(self) -> dict[str, Any]:
        """For `rcs status` and the logs: counts, errors, inputs."""
        st = self.analog.state if self.analog is not None else None
        return {
            "fault": self.fault,
            "faults": self.faults_n,
            "encoder_errors": self.encoder_errors_n,
            "clutch_pressed": self.clutch.pressed,
            "clutch_presses": self.clutch.presses_n,
            "clamp_closed": self._clamp_closed,
            "battery_v": None if st is None else round(st.battery_v, 2),
            "battery": None if st is None else st.battery,
            "adc_reads": None if st is None else st.reads_n,
            "i2c_errors": None if st is None else st.errors_n,
            "samples": self.samples_n,
            "translation_counts": self.counts[0],
            "rotation_counts": self.counts[1],
        }
