"""The "sim_ls7366r" backend: the real scale code (`ls7366r.Ls7366rScale` over the master's
LS7366R driver) talking bytes to the simulated chip (`firmware_shims.encoder.sim.SimLs7366r`),
which counts the simulated world's carriage: the carriage side of the plant, lost motion of
the mechanism included (firmware_shims/world/plant/sensing.py). Needs a simulated drive."""

from __future__ import annotations

from functools import partial

from firmware_shims.daemon.clock import Clock
from firmware_shims.drive import Drive
from firmware_shims.drive.azd_kd.sim import SimLine
from firmware_shims.drive.sim import SimDrive
from firmware_shims.encoder.sim import PositionFn, SimLs7366r
from firmware_shims.encoder.spi import SpiBus
from firmware_shims.position_sensor import (
    PositionSensor,
    RotationScale,
    ScaleLines,
    SensorsFor,
    SimLs7366rScaleConfig,
    TranslationScale,
)
from firmware_shims.position_sensor.ls7366r import scales
from protocol.messages import Axis


def carriage_of(drive: Drive) -> PositionFn:
    """The simulated carriage behind `drive` (in-process, or a driver behind a simulated bus)."""
    if isinstance(drive, SimDrive):
        return drive.carriage_at
    line = getattr(getattr(drive, "bus", None), "line", None)
    if isinstance(line, SimLine):
        return partial(line.carriage_at, int(getattr(drive, "device_id")))  # noqa: B009
    raise ValueError(
        f"position_sensor: the simulated scale needs a simulated drive, not {type(drive).__name__}"
    )


def build_sim_ls7366r_sensors(
    config: SimLs7366rScaleConfig, drives: dict[Axis, Drive], clock: Clock
) -> dict[Axis, PositionSensor]:
    """The chips are reachable as each scale's `encoder.bus` (tests inject faults there)."""

    def chip(_config: ScaleLines, axis: Axis, scale: TranslationScale | RotationScale) -> SpiBus:
        sign = -1.0 if scale.reversed else 1.0
        where = carriage_of(drives[axis])
        return SimLs7366r(lambda t: sign * where(t), clock, scale.counts_per_mu())

    return scales(config, drives, chip, clock.now)


def from_config(config: SimLs7366rScaleConfig, clock: Clock) -> SensorsFor:
    """The registry's factory shape: the sensors, once the drives exist."""
    return lambda drives: build_sim_ls7366r_sensors(config, drives, clock)
