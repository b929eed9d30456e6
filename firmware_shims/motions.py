"""Motion-source backends of the master, chosen by configuration (the `[motion]` section): the
one place that turns it into a `MotionSource`, as `drives.py` does for the slave.

    profile       scripted knob profiles (uniform / varying), no hardware model
    operator      the operator model (operator.py), no hardware model
    sim_hardware  the real handle code over the simulated LS7366R (or gpiod edge stream),
                  PCF8591 and clutch switch, all driven by the operator model
    hardware      the Pi: spidev (LS7366R) or gpiod edges, smbus2 (PCF8591), gpiod (clutch)
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Discriminator, Field, Tag

from firmware_shims.clock import Clock
from firmware_shims.encoder import Encoder
from firmware_shims.encoder.gpiod_backend import GpiodEncoder, gpiod_encoder
from firmware_shims.encoder.ls7366r import Ls7366r
from firmware_shims.encoder.sim import SimEdgeRequest, SimEdgeType, SimLs7366r, SimValue
from firmware_shims.encoder.spi import SpidevBus
from firmware_shims.gpio import DebouncedSwitch, GpiodInputPin, SimSwitch
from firmware_shims.handle import Handle, HandleConfig
from firmware_shims.i2c import SimI2cBus, SimPcf8591, SMBusI2c
from firmware_shims.motion import MotionSource
from firmware_shims.operator import (
    OperatorMotionSource,
    OperatorParams,
    OperatorScript,
    Timeline,
    build_script,
    profile_position,
)
from firmware_shims.pcf8591 import AnalogMonitor, Pcf8591
from firmware_shims.sim_motion import ProfileMotionSource, UniformProfile, VaryingProfile


class ProfileMotionConfig(BaseModel):
    """The scripted (simulated) operator of loopback mode."""

    model_config = ConfigDict(extra="forbid")
    backend: Literal["profile"] = "profile"
    profile: Literal["uniform", "varying"] = "uniform"
    distance_mm: float = Field(default=120.0, ge=-1000.0, le=1000.0)
    velocity_mm_s: float = Field(default=10.0, gt=0.0, le=200.0)
    steps_mm: tuple[float, float] = (3.0, 5.0)  # varying profile increments
    pause_s: float = Field(default=0.4, ge=0.0)
    seed: int = 0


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


def _backend(value: Any) -> str:
    """The section's backend; a section without one is the scripted profile (the default)."""
    if isinstance(value, dict):
        return str(value.get("backend", "profile"))
    return str(getattr(value, "backend", "profile"))


MotionConfig = Annotated[
    Annotated[ProfileMotionConfig, Tag("profile")]
    | Annotated[OperatorMotionConfig, Tag("operator")]
    | Annotated[SimHardwareMotionConfig, Tag("sim_hardware")]
    | Annotated[HardwareMotionConfig, Tag("hardware")],
    Discriminator(_backend),
]


@dataclass
class SimDevices:
    """The simulated chips behind a `sim_hardware` handle (tests inject faults through them)."""

    script: OperatorScript
    timeline: Timeline
    translation: Any  # SimLs7366r | SimEdgeRequest
    rotation: Any
    switch: SimSwitch
    bus: SimI2cBus
    adc: SimPcf8591


def build_motion_source(config: Any, clock: Clock) -> MotionSource:
    if isinstance(config, ProfileMotionConfig):
        if config.profile == "uniform":
            profile = UniformProfile(config.distance_mm, config.velocity_mm_s)
        else:
            profile = VaryingProfile(config.distance_mm, config.steps_mm, config.velocity_mm_s,
                                     config.pause_s, config.seed)
        return ProfileMotionSource(profile, clock)
    if isinstance(config, OperatorMotionConfig):
        return OperatorMotionSource(build_script(config), clock)
    if isinstance(config, SimHardwareMotionConfig):
        return build_sim_handle(config, clock)[0]
    if isinstance(config, HardwareMotionConfig):
        return build_hardware_handle(config, clock)
    raise ValueError(f"unknown motion backend {config!r}")


def _max_counts_per_s(h: HandleConfig, axis: int) -> float:
    """Faster than a hand can move the axis: a count jump this large is noise."""
    if axis == 0:
        return h.max_knob_speed_mm_s * h.translation_counts_per_mm
    return h.max_rotation_speed_deg_s * h.rotation_counts_per_deg


def build_sim_handle(config: SimHardwareMotionConfig, clock: Clock) -> tuple[Handle, SimDevices]:
    """The real `Handle` over simulated chips, all following one operator script."""
    h, f = config.handle, config.faults
    script = build_script(config)
    timeline = Timeline(clock)
    x_at = profile_position(script.knob, timeline)
    r_at = profile_position(script.rotation, timeline)
    per_unit = (h.translation_counts_per_mm, h.rotation_counts_per_deg)
    encoders: list[Encoder] = []
    sims: list[Any] = []
    for i, (name, pos) in enumerate((("translation", x_at), ("rotation", r_at))):
        if config.encoder == "ls7366r":
            chip = SimLs7366r(pos, clock, per_unit[i])
            encoders.append(Ls7366r(chip, name, max_counts_per_s=_max_counts_per_s(h, i),
                                    now=clock.now))
            sims.append(chip)
        else:
            req = SimEdgeRequest(pos, clock, per_unit[i], offsets=(2 * i + 5, 2 * i + 6),
                                 lose_prob=f.edge_lose_prob,
                                 wrong_type_prob=f.edge_wrong_type_prob,
                                 seed=config.seed + 7 + i)

            def open_request(req: SimEdgeRequest = req) -> SimEdgeRequest:
                req.start()
                return req

            encoders.append(GpiodEncoder(open_request, req.offsets, rising=SimEdgeType.RISING_EDGE,
                                         active=SimValue.ACTIVE, name=name))
            sims.append(req)
    switch = SimSwitch(timeline.now, script.clutch, bounce_s=f.switch_bounce_s,
                       seed=config.seed + 11)
    a = h.analog
    bus = SimI2cBus(seed=config.seed + 13)
    bus.error_prob = f.i2c_error_prob
    adc = SimPcf8591(a.vref_v, noise_lsb=f.adc_noise_lsb, seed=config.seed + 17)
    bus.attach(a.address, adc)
    adc.set_input_v(a.clamp_channel, lambda: f.lever_closed_v
                    if script.clamp_at(timeline.elapsed()) else f.lever_open_v)
    adc.set_input_v(a.battery_channel, f.battery_v / a.battery_divider)
    handle = Handle(clock, h, encoders[0], encoders[1], DebouncedSwitch(switch, h.clutch),
                    AnalogMonitor(Pcf8591(bus, a.address), a), duration_s=script.duration_s,
                    on_open=timeline.start)
    return handle, SimDevices(script, timeline, sims[0], sims[1], switch, bus, adc)


def build_hardware_handle(config: HardwareMotionConfig, clock: Clock) -> Handle:
    h = config.handle
    encoders: list[Encoder] = []
    for i, name in enumerate(("translation", "rotation")):
        if config.encoder == "ls7366r":
            cs = config.translation_cs if i == 0 else config.rotation_cs
            bus = SpidevBus(config.spi_bus, cs, config.spi_speed_hz)
            encoders.append(Ls7366r(bus, name, max_counts_per_s=_max_counts_per_s(h, i)))
        else:
            lines = config.translation_lines if i == 0 else config.rotation_lines
            encoders.append(gpiod_encoder(config.gpio_chip, lines, name=name,
                                          event_buffer_size=config.event_buffer_size))
    a = h.analog
    pin = GpiodInputPin(h.clutch.chip, h.clutch.offset, name="clutch")
    return Handle(clock, h, encoders[0], encoders[1], DebouncedSwitch(pin, h.clutch),
                  AnalogMonitor(Pcf8591(SMBusI2c(a.i2c_bus), a.address), a))
