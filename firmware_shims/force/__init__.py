"""The proximal force sensor (KD24s, 2 N range, 0.002 N resolution) behind its measuring
amplifier, which streams one reading per line over a serial port.

Each backend (`[force] backend`, registered in `firmware_shims.registry.FORCE`) is an object
with `start()`, `close()`, `reading() -> (force_n, age_ms)` and `stats()`. A missing or stale
reading is `(None, None)`, never zero: a zero force would read as "no contact" to the operator.
"""

from __future__ import annotations

import abc
from typing import Any

from pydantic import BaseModel, ConfigDict, Field

from firmware_shims.daemon.clock import Clock


class ForceConfig(BaseModel):
    """Every force backend's settings (one class: "sim" is the serial reader on a pty)."""

    model_config = ConfigDict(extra="forbid")
    backend: str = "none"  # one of `firmware_shims.registry.FORCE`
    port: str = "/dev/ttyUSB1"
    baudrate: int = Field(default=115200, ge=1200, le=921600)
    max_age_ms: float = Field(default=250.0, gt=0.0)  # older readings are reported as missing
    range_n: float = Field(default=2.0, gt=0.0)  # KD24s nominal range
    overrange: float = Field(default=1.1, ge=1.0)  # accept up to range × this, reject beyond
    # simulated amplifier
    sim_rate_hz: float = Field(default=100.0, gt=0.0, le=2000.0)
    sim_amplitude_n: float = Field(default=0.2, ge=0.0)
    sim_period_s: float = Field(default=5.0, gt=0.0)
    sim_noise_n: float = Field(default=0.002, ge=0.0)
    sim_garbage_every_n: int = Field(default=0, ge=0)  # every n-th line garbled (0: never)
    seed: int = 0


class ForceSensor(abc.ABC):
    async def start(self) -> None:  # noqa: B027 - optional
        """Open the stream."""

    async def close(self) -> None:  # noqa: B027 - optional
        """Release it."""

    @abc.abstractmethod
    def reading(self) -> tuple[float | None, float | None]:
        """(force_n, age_ms), or (None, None) when missing or stale."""

    @abc.abstractmethod
    def stats(self) -> dict[str, Any]: ...


class NullForceSensor(ForceSensor):
    @classmethod
    def from_config(cls, config: ForceConfig, clock: Clock) -> NullForceSensor:
        return cls()

    def reading(self) -> tuple[float | None, float | None]:
        return None, None

    def stats(self) -> dict[str, Any]:
        return {"backend": "none"}
