"""External scales counted by LS7366R chips: the master's LS7366R driver (`firmware_shims.
encoder.ls7366r`), here reading a linear scale on the slave's carriage or an encoder on the
tool's pulley instead of the handle's knob.

The count is relative (the chip clears it when configured, and loses it on a power cut), so
the scale takes the drive's frame when it opens and after every reference (`rebase`); from
then on it reports the carriage's own motion, lost motion of the mechanism included.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from firmware_shims.daemon.clock import Clock
from firmware_shims.drive import Drive, DriveFault, FaultReason
from firmware_shims.encoder import Encoder
from firmware_shims.encoder.ls7366r import Ls7366r
from firmware_shims.encoder.spi import SpiBus, SpidevBus
from firmware_shims.position_sensor import (
    DriveFeedback,
    Ls7366rScaleConfig,
    PositionSensor,
    RotationScale,
    ScaleLines,
    SensorsFor,
    TranslationScale,
)
from protocol.messages import Axis

#: the SPI bus of one axis' scale, from the section and the axis
BusFactory = Callable[[ScaleLines, Axis, TranslationScale | RotationScale], SpiBus]

HINT = "check the scale's cable, the LS7366R's 3.3 V supply and SPI wiring (dtparam=spi=on)"


class Ls7366rScale(PositionSensor):
    def __init__(self, encoder: Encoder, counts_per_mu: float, *, reversed: bool = False) -> None:
        self.encoder = encoder
        self.mu_per_count = (-1.0 if reversed else 1.0) / counts_per_mu
        self.offset_mu: float | None = None  # the drive's frame minus the scale's reading
        self.errors_n = 0

    async def open(self) -> None:
        await self.encoder.open()

    async def close(self) -> None:
        await self.encoder.close()

    def _scale_mu(self) -> float:
        reading = self.encoder.read()
        if reading.fatal:
            raise DriveFault(
                FaultReason.POSITION_MISMATCH,
                f"position sensor {self.encoder.name}: {reading.fatal}",
                hint=HINT,
            )
        self.errors_n += reading.errors_n  # a glitch: the count stays where it was
        return reading.count * self.mu_per_count

    def rebase(self, drive_mu: float) -> None:
        self.offset_mu = drive_mu - self._scale_mu()

    def measure_mu(self, drive_mu: float) -> float:
        if self.offset_mu is None:
            self.rebase(drive_mu)
        assert self.offset_mu is not None
        return self.offset_mu + self._scale_mu()

    def status(self) -> dict[str, Any]:
        return {
            "backend": "ls7366r",
            "scale": self.encoder.name,
            "offset_mu": self.offset_mu,
            "errors_n": self.errors_n,
        }


def scales(
    config: ScaleLines,
    drives: dict[Axis, Drive],
    bus_of: BusFactory,
    now: Callable[[], float],
) -> dict[Axis, PositionSensor]:
    """A scale on each axis that has one configured, the drive's feedback on the others."""
    out: dict[Axis, PositionSensor] = {}
    for axis in drives:
        scale = config.scale(axis)
        if scale is None:
            out[axis] = DriveFeedback()
            continue
        encoder = Ls7366r(
            bus_of(config, axis, scale),
            f"{axis.name.lower()}_scale",
            max_counts_per_s=scale.max_speed_mu_s() * scale.counts_per_mu(),
            now=now,
        )
        out[axis] = Ls7366rScale(encoder, scale.counts_per_mu(), reversed=scale.reversed)
    return out


def _spidev(config: ScaleLines, _axis: Axis, scale: TranslationScale | RotationScale) -> SpiBus:
    return SpidevBus(config.spi_bus, scale.spi_device, config.spi_speed_hz)


def build_ls7366r_sensors(
    config: Ls7366rScaleConfig, drives: dict[Axis, Drive], clock: Clock
) -> dict[Axis, PositionSensor]:
    """The "ls7366r" backend: spidev, one chip select per scale."""
    return scales(config, drives, _spidev, clock.now)


def from_config(config: Ls7366rScaleConfig, clock: Clock) -> SensorsFor:
    """The registry's factory shape: the sensors, once the drives exist."""
    return lambda drives: build_ls7366r_sensors(config, drives, clock)
