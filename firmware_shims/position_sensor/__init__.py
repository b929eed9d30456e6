"""The slave's position measurement: where each axis is said to be after a move (the position
in every StepAck, the compensator's observation, the following-error check).

Backends (`[position_sensor] backend`):
- "drive" (the default): the drive's own feedback (the AZD-KD's register 0x00CC, read from the
  ABZO sensor on the motor shaft, as in the seed paper). It sees what happens before the
  motor's sensor only: the mechanism's lost motion (play, lead error, friction) is invisible;
- "ls7366r": an external quadrature scale on the carriage (translation) or the pulley
  (rotation), counted by an LS7366R on the slave's SPI (`ls7366r.py`, the master's driver);
- "sim_ls7366r": the same driver over the simulated chip, counting the simulated world's
  carriage (`sim_ls7366r.py`; needs a simulated drive).

`build_position_sensors(config, drives, clock)` returns one `PositionSensor` per axis; an axis
without a scale keeps its drive's feedback. A scale counts from zero when it opens, so it is
aligned to the drive's frame then and after every reference (`rebase`): it measures motion,
the drive defines where zero is.
"""

from __future__ import annotations

import abc
from collections.abc import Callable
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from firmware_shims.daemon.clock import Clock
from firmware_shims.drive import Drive
from protocol.messages import Axis


class PositionSensor(abc.ABC):
    async def open(self) -> None:  # noqa: B027 - optional hook
        """Acquire the device (after the drive is open: a scale is aligned to its frame)."""

    async def close(self) -> None:  # noqa: B027 - optional hook
        """Release it."""

    @abc.abstractmethod
    def measure_mu(self, drive_mu: float) -> float:
        """Where the axis is, given what its drive's feedback has just said. Raises
        DriveFault when the sensor cannot be read (the position is then unknown)."""

    def rebase(self, drive_mu: float) -> None:  # noqa: B027 - optional hook
        """The drive's frame was (re)defined (start-up, a home, a zero): this sensor reads
        `drive_mu` now."""

    @abc.abstractmethod
    def status(self) -> dict[str, Any]: ...


class DriveFeedback(PositionSensor):
    """The drive's own feedback register is the measurement."""

    def measure_mu(self, drive_mu: float) -> float:
        return drive_mu

    def status(self) -> dict[str, Any]:
        return {"backend": "drive"}


class DriveFeedbackConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")
    backend: Literal["drive"] = "drive"


class _Scale(BaseModel):
    model_config = ConfigDict(extra="forbid")
    reversed: bool = False  # the scale counts down when the axis moves forward


class TranslationScale(_Scale):
    """A linear scale on the carriage."""

    spi_device: int = Field(default=0, ge=0, le=15)  # chip select: /dev/spidevBUS.DEVICE
    #: 4× counts per mm of carriage travel (1000: 1 µm resolution, e.g. a 250 lines/mm scale)
    counts_per_mm: float = Field(default=1000.0, gt=0.0, le=1e6, allow_inf_nan=False)
    #: faster than this between two reads is a glitch, not motion (the EAS4 tops at ~0.1 m/s)
    max_speed_mm_s: float = Field(default=500.0, gt=0.0, le=1e4)

    def counts_per_mu(self) -> float:
        return self.counts_per_mm

    def max_speed_mu_s(self) -> float:
        return self.max_speed_mm_s


class RotationScale(_Scale):
    """A rotary encoder on the tool's pulley."""

    spi_device: int = Field(default=1, ge=0, le=15)
    #: 4× counts per degree of the pulley (5000 CPR × 4 / 360° ≈ 55.6)
    counts_per_deg: float = Field(default=20000 / 360, gt=0.0, le=1e6, allow_inf_nan=False)
    max_speed_deg_s: float = Field(default=3600.0, gt=0.0, le=1e5)

    def counts_per_mu(self) -> float:
        return self.counts_per_deg

    def max_speed_mu_s(self) -> float:
        return self.max_speed_deg_s


class ScaleLines(BaseModel):
    """External scales counted by LS7366R chips on the slave Pi's SPI."""

    model_config = ConfigDict(extra="forbid")
    spi_bus: int = Field(default=0, ge=0, le=7)
    spi_speed_hz: int = Field(default=1_000_000, ge=10_000, le=20_000_000)
    #: None: that axis keeps its drive's feedback
    translation: TranslationScale | None = Field(default_factory=TranslationScale)
    rotation: RotationScale | None = None

    def scale(self, axis: Axis) -> TranslationScale | RotationScale | None:
        return self.translation if axis is Axis.TRANSLATION else self.rotation


class Ls7366rScaleConfig(ScaleLines):
    backend: Literal["ls7366r"]


class SimLs7366rScaleConfig(ScaleLines):
    """The same scales over simulated LS7366R chips counting the simulated carriage."""

    backend: Literal["sim_ls7366r"]


#: what a backend's factory returns: the sensors for the drives the slave built (a scale
#: reads its axis's drive: its simulated carriage, its frame at start-up)
SensorsFor = Callable[[dict[Axis, Drive]], dict[Axis, PositionSensor]]


def drive_feedback(
    config: DriveFeedbackConfig, drives: dict[Axis, Drive], clock: Clock
) -> dict[Axis, PositionSensor]:
    """The "drive" backend: every axis measured by its drive's feedback."""
    return {axis: DriveFeedback() for axis in drives}


def drive_feedback_from_config(config: DriveFeedbackConfig, clock: Clock) -> SensorsFor:
    return lambda drives: drive_feedback(config, drives, clock)


def build_position_sensors(
    config: Any, drives: dict[Axis, Drive], clock: Clock
) -> dict[Axis, PositionSensor]:
    """One sensor per axis of `drives` from the configured backend (imported only now)."""
    from firmware_shims.registry import POSITION_SENSOR

    return dict(POSITION_SENSOR.build(config, clock)(drives))
