"""The AZD-KD backends' configuration: the bus, both axes on it, and the register-level
simulation's extras. Light (pydantic only): validating a `[drive]` section imports neither
pymodbus nor the simulation.

- "azd_kd": the real AZD-KD drivers on an RS485 port (8E1 by default), translation and
  rotation as two device ids on one bus.
- "azd_kd_sim": the same client code, talking real Modbus RTU bytes over a pty pair to the
  register-level simulated driver started in-process (parity N: a pty refuses even parity).
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from firmware_shims.drive.azd_kd.registers import BitTable
from firmware_shims.drive.azd_kd.units import AxisUnits
from firmware_shims.drive.config import PlantChoice


class AzdKdAxisConfig(AxisUnits):
    """One axis on the bus: its device id, mechanics (lead, steps, gear), rates and limits."""

    device_id: int = Field(default=1, ge=1, le=247)
    accel_mu_s2: float = Field(default=200.0, gt=0.0, le=1e6)
    decel_mu_s2: float = Field(default=200.0, gt=0.0, le=1e6)
    current_pct: float = Field(default=100.0, gt=0.0, le=100.0)
    # per-step disagreement that faults: catches lost steps and slips, not the plant error that
    # compensation is for (the default robot's sigma is 0.05 mm, tests run up to 0.5 mm)
    tolerance_mu: float = Field(default=5.0, gt=0.0)
    timeout_factor: float = Field(default=2.0, ge=1.0)  # move timeout = expected × factor
    timeout_margin_s: float = Field(default=0.25, ge=0.0)  # ... + margin
    poll_interval_s: float = Field(default=0.002, ge=0.0, le=1.0)


def _translation() -> AzdKdAxisConfig:
    return AzdKdAxisConfig(device_id=1)


def _rotation() -> AzdKdAxisConfig:
    # degrees of the tool per output turn; the belt is taken as 1:1 (set `gear` otherwise)
    return AzdKdAxisConfig(
        device_id=2, lead_mu=360.0, accel_mu_s2=3600.0, decel_mu_s2=3600.0, tolerance_mu=10.0
    )


class AzdKdBusConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")
    baudrate: int = Field(default=115200, ge=1200, le=921600)  # the driver's BAUD switch
    stopbits: Literal[1, 2] = 1
    timeout_s: float = Field(default=0.1, gt=0.0, le=5.0)  # per request
    read_retries: int = Field(default=2, ge=0, le=10)  # writes of a move are never resent
    # None: the spec's t3.5 (1.75 ms above 19200 baud); lower only for a measured driver
    frame_gap_s: float | None = Field(default=None, ge=0.0, le=0.1)
    # quiet after a broadcast (the drivers process it unanswered; the AZ's time is unknown)
    broadcast_gap_s: float = Field(default=5e-3, ge=0.0, le=0.1)
    bits: BitTable = BitTable()
    translation: AzdKdAxisConfig = Field(default_factory=_translation)
    rotation: AzdKdAxisConfig = Field(default_factory=_rotation)

    @model_validator(mode="before")
    @classmethod
    def _axes_over_their_defaults(cls, data: Any) -> Any:
        """A partial `[drive.rotation]` (say only `device_id = 2`) keeps the rotation axis'
        own defaults (360° a turn), not the generic axis' (a 6 mm lead)."""
        from firmware_shims.daemon.config import with_axis_defaults

        axes = {"translation": _translation, "rotation": _rotation}
        return with_axis_defaults(data, AzdKdAxisConfig, axes)  # type: ignore[arg-type]


class AzdKdConfig(AzdKdBusConfig):
    """Real AZD-KD drivers on an RS485 port."""

    backend: Literal["azd_kd"] = "azd_kd"
    port: str = "/dev/ttyAMA0"
    parity: Literal["N", "E", "O"] = "E"  # the drivers' default framing is 8E1


class AzdKdSimConfig(AzdKdBusConfig, PlantChoice):
    """The real client against the register-level simulated driver on a pty pair."""

    backend: Literal["azd_kd_sim"] = "azd_kd_sim"
    parity: Literal["N"] = "N"  # a pty refuses even/odd parity
    byte_timing: bool = False  # emulate 115200 8E1 character times on the line
    pty: Literal["relay", "socat"] = "relay"
    link: str | None = None  # also name the client end (symlink), e.g. for mbpoll
    # the drivers' transmission waiting time: every reply waits this long more (the AZ's
    # parameter; Oriental's node manual's example uses 3 ms)
    reply_delay_s: float = Field(default=0.0, ge=0.0, le=0.1)
