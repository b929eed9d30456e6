"""Quadrature encoders of the master handle.

    quadrature.py     the 4× decoding table and the numpy batch decoder (plus a reference)
    spi.py            SpiBus: the SPI boundary (real: spidev; simulated: sim.SimLs7366r)
    ls7366r.py        the LS7366R 32-bit counter driver (the production path, 100 kHz encoders)
    gpiod_backend.py  libgpiod v2 edge events + the software decoder (slow hand wheels, bench)
    sim.py            the simulated LS7366R (byte-level SPI) and gpiod edge stream

Both backends implement `Encoder` (below): `read()` returns the unwrapped count and the errors
seen since the last read, so the handle can turn counts into millimetres and errors into faults.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass


@dataclass(frozen=True, slots=True)
class EncoderReading:
    count: int  # unwrapped 4× count since open()
    errors_n: int = 0  # new errors since the previous read (illegal transitions, gaps, jumps)
    error: str = ""  # the most recent error's reason, if any in this read
    fatal: str = ""  # the device itself is not answering / reset: the count is meaningless


class EncoderError(OSError):
    """The encoder cannot be used: names the reason and what to check."""

    def __init__(self, reason: str, hint: str = "") -> None:
        self.reason = reason
        self.hint = hint
        super().__init__(f"{reason} ({hint})" if hint else reason)


class Encoder(abc.ABC):
    name: str = "encoder"

    async def open(self) -> None:  # noqa: B027 - optional hook
        """Acquire and configure the device."""

    async def close(self) -> None:  # noqa: B027 - optional hook
        """Release the device."""

    @abc.abstractmethod
    def read(self) -> EncoderReading:
        """The count now (cheap: called at the sampling rate from the event loop)."""
