"""The configuration of the master's motion-source backends (the `[motion]` section, the union
of these classes as registered in `firmware_shims.registry.MOTION`):

    profile       scripted knob profiles (uniform / varying), no hardware model   (sim.py)
    operator      the operator model (world/operator_model.py), no hardware model (sim.py)
    sim_hardware  the real handle code over the simulated LS7366R (or gpiod edge stream),
                  PCF8591 and clutch switch, all driven by the operator model     (sim_hardware.py)
    hardware      the Pi: spidev (LS7366R) or gpiod edges, smbus2 (PCF8591), gpiod (clutch)
                                                                                  (hardware.py)
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from firmware_shims.motion.handle import HandleConfig


class OperatorParams(BaseModel):
    """The operator's task and habits. Velocities are mean speeds of a sub-movement."""

    model_config = ConfigDict(extra="forbid")
    seed: int = 0
    targets_mm: list[float] = Field(default_factory=lambda: [30.0, 45.0, 70.0, 100.0, 120.0])
    repeats_n: int = Field(default=1, ge=1, le=50)  # the paper ran each distance five times
    retract: bool = True  # pull back to the start after each target (else keep advancing)
    stroke_mm: float = Field(default=120.0, gt=10.0)  # the handle
    knob_start_mm: float = Field(default=5.0, ge=0.0)
    margin_mm: float = Field(default=3.0, ge=0.0)  # the hand re-grips this far from the ends
    v_short_mm_s: float = Field(default=22.0, gt=0.0)  # mean speed over a 30 mm target
    v_long_mm_s: float = Field(default=11.0, gt=0.0)  # mean speed over a 120 mm target
    velocity_jitter: float = Field(default=0.15, ge=0.0, le=1.0)  # lognormal sigma
    submove_mm: tuple[float, float] = (8.0, 30.0)
    pause_s: tuple[float, float] = (0.1, 0.6)
    reversal_prob: float = Field(default=0.15, ge=0.0, le=1.0)
    reversal_mm: tuple[float, float] = (0.3, 1.5)
    twist_prob: float = Field(default=0.0, ge=0.0, le=1.0)  # a rotary twist in a pause
    twist_deg: tuple[float, float] = (5.0, 30.0)
    #: a sub-movement steered: the collector turned while the knob travels (rotate-on-advance
    #: or -retract), by an angle from `steer_deg` either way, over the whole stroke
    steer_prob: float = Field(default=0.0, ge=0.0, le=1.0)
    steer_deg: tuple[float, float] = (5.0, 30.0)
    return_speed_mm_s: float = Field(default=60.0, gt=0.0)  # clutch returns (not sent)
    start_delay_s: float = Field(default=0.5, ge=0.0)
    rest_between_s: float = Field(default=1.0, ge=0.0)
    clamp_open_s: list[tuple[float, float]] = Field(default_factory=list)  # lever open spans
    knot_dt_s: float = Field(default=0.01, gt=0.0, le=0.1)

    @model_validator(mode="after")
    def _check(self) -> OperatorParams:
        for name in ("submove_mm", "pause_s", "reversal_mm", "twist_deg", "steer_deg"):
            lo, hi = getattr(self, name)
            if not 0 <= lo <= hi:
                raise ValueError(f"{name} must satisfy 0 <= lo <= hi")
        if not self.margin_mm <= self.knob_start_mm <= self.stroke_mm - self.margin_mm:
            raise ValueError("knob_start_mm must lie on the handle, inside the margins")
        return self


class ProfileMotionConfig(BaseModel):
    """The scripted (simulated) operator of loopback mode."""

    model_config = ConfigDict(extra="forbid")
    backend: Literal["profile"] = "profile"
    #: rotate_advance: uniform, the collector turned `turn_deg` over each `turn_every_mm` of
    #: travel, one way then back (rotate-on-advance; on a retract, rotate-on-retract)
    profile: Literal["uniform", "varying", "rotate_advance"] = "uniform"
    distance_mm: float = Field(default=120.0, ge=-1000.0, le=1000.0)
    velocity_mm_s: float = Field(default=10.0, gt=0.0, le=200.0)
    steps_mm: tuple[float, float] = (3.0, 5.0)  # varying profile increments
    pause_s: float = Field(default=0.4, ge=0.0)
    seed: int = 0
    turn_deg: float = Field(default=30.0, ge=-360.0, le=360.0)
    turn_every_mm: float = Field(default=10.0, gt=0.0)


class OperatorMotionConfig(OperatorParams):
    backend: Literal["operator"]


class SimFaults(BaseModel):
    """What the simulated devices get wrong (all off by default)."""

    model_config = ConfigDict(extra="forbid")
    edge_lose_prob: float = Field(default=0.0, ge=0.0, le=1.0)  # gpiod: edges lost silently
    edge_wrong_type_prob: float = Field(default=0.0, ge=0.0, le=1.0)
    i2c_error_prob: float = Field(default=0.0, ge=0.0, le=1.0)
    adc_noise_lsb: float = Field(default=0.5, ge=0.0)
    switch_bounce_s: float = Field(default=0.003, ge=0.0)
    battery_v: float = 12.0
    lever_closed_v: float = 2.8
    lever_open_v: float = 0.5


class SimHardwareMotionConfig(OperatorParams):
    backend: Literal["sim_hardware"]
    encoder: Literal["ls7366r", "gpiod"] = "ls7366r"
    handle: HandleConfig = HandleConfig()
    faults: SimFaults = SimFaults()


class HardwareMotionConfig(BaseModel):
    """The Pi. LS7366R on SPI0 (CE0 translation, CE1 rotation), or A/B lines on gpiod."""

    model_config = ConfigDict(extra="forbid")
    backend: Literal["hardware"]
    encoder: Literal["ls7366r", "gpiod"] = "ls7366r"
    spi_bus: int = 0
    translation_cs: int = 0
    rotation_cs: int = 1
    spi_speed_hz: int = Field(default=1_000_000, ge=10_000, le=20_000_000)
    gpio_chip: str = "/dev/gpiochip0"
    translation_lines: tuple[int, int] = (5, 6)  # BCM A, B (gpiod backend only)
    rotation_lines: tuple[int, int] = (13, 19)
    event_buffer_size: int = Field(default=4096, ge=16)
    handle: HandleConfig = HandleConfig()
