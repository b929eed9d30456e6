"""The tool clamp on the slave's sliding plate: opened and closed on the master's `Clamp`
command. While it is open the slave refuses translation (the tool would slip).

Backends (`[clamp] backend`, registered in `firmware_shims.registry.CLAMP`):
- "gpio": the real clamp (`gpio.py`): a two-position actuator (a solenoid through a driver
  transistor, or a hobby servo behind a two-position controller) on one output line, confirmed
  by a position switch on an input line;
- "sim_gpio": the same clamp code over simulated lines (`sim_gpio.py`);
- "sim": a simulated clamp with no line-level model (`sim.py`);
- "none": this robot has no clamp; translation is never interlocked. Only ever chosen
  explicitly (the slave refuses a simulated clamp beside real drives).
"""

from __future__ import annotations

import abc
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from firmware_shims.daemon.clock import Clock


class ClampFault(Exception):
    """The clamp did not reach the commanded position, or its lines failed: what happened and
    what to check."""

    def __init__(self, detail: str, hint: str) -> None:
        self.detail = detail
        self.hint = hint
        super().__init__(f"{detail} (hint: {hint})")


class ClampActuator(abc.ABC):
    @property
    @abc.abstractmethod
    def closed(self) -> bool:
        """True only while the clamp is known to hold the tool (translation is allowed)."""

    @abc.abstractmethod
    async def set_closed(self, closed: bool) -> None:
        """Open or close and wait until the clamp reports the new position (raises ClampFault
        when it does not)."""

    async def open(self) -> None:  # noqa: B027 - optional hook
        """Acquire the hardware."""

    async def close(self) -> None:  # noqa: B027 - optional hook
        """Release the hardware."""

    def status(self) -> dict[str, Any]:
        return {"closed": self.closed}


class NoClamp(ClampActuator):
    """A robot without a tool clamp: always "closed", so translation is never refused."""

    @classmethod
    def from_config(cls, config: NoClampConfig, clock: Clock) -> NoClamp:
        return cls()

    @property
    def closed(self) -> bool:
        return True

    async def set_closed(self, closed: bool) -> None:
        """Nothing to move: the master's lever has no effect."""

    def status(self) -> dict[str, Any]:
        return {
            "backend": "none",
            "closed": True,
            "note": "no clamp configured: translation is not interlocked",
        }


class NoClampConfig(BaseModel):
    """`backend = "none"`: the robot has no clamp (says so explicitly)."""

    model_config = ConfigDict(extra="forbid")
    backend: Literal["none"]


class SimClampConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")
    backend: Literal["sim"] = "sim"
    travel_s: float = Field(default=0.3, ge=0.0, le=10.0)  # time to open or close


class ClampLines(BaseModel):
    """The clamp's wiring and timing on the slave Pi (libgpiod line offsets = BCM numbers)."""

    model_config = ConfigDict(extra="forbid")
    chip: str = "/dev/gpiochip0"
    output_offset: int = Field(default=23, ge=0)  # BCM 23, physical pin 16: actuator driver
    #: the output level that closes the clamp. Default: the line energises the actuator to
    #: OPEN, so a spring-closed clamp keeps holding the tool when power or the Pi fails
    closed_level_high: bool = False
    switch_offset: int = Field(default=24, ge=0)  # BCM 24, physical pin 18: position switch
    #: the position switch is made at the closed end; switch to ground with the pull-up on
    switch_active_low: bool = True
    timeout_s: float = Field(default=1.0, gt=0.0, le=30.0)  # the switch must confirm by then
    settle_s: float = Field(default=0.02, ge=0.0, le=1.0)  # and stay there this long (bounce)
    poll_s: float = Field(default=0.005, gt=0.0, le=0.5)


class GpioClampConfig(ClampLines):
    backend: Literal["gpio"]


class SimGpioClampConfig(ClampLines):
    """The real clamp code over a simulated actuator and position switch."""

    backend: Literal["sim_gpio"]
    travel_s: float = Field(default=0.3, ge=0.0, le=10.0)  # the simulated actuator's travel
    jammed: bool = False  # fault injection: the actuator does not move
    switch_disconnected: bool = False  # fault injection: the switch always reads open
