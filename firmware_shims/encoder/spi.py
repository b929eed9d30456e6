"""The SPI boundary: one full-duplex transfer with chip select held for its duration.

Real backend: spidev (a Pi extra, imported only when used). Simulated: `sim.SimLs7366r`, a
chip that answers byte by byte, so the LS7366R driver runs unchanged in CI.
"""

from __future__ import annotations

import abc


class SpiBus(abc.ABC):
    @abc.abstractmethod
    def xfer(self, data: bytes) -> bytes:
        """Clock out `data`, return the bytes clocked in (same length). Raises OSError."""

    def close(self) -> None:  # noqa: B027 - optional hook
        """Release the device."""


class SpidevBus(SpiBus):
    """/dev/spidevBUS.DEVICE in SPI mode 0 (the LS7366R samples MOSI on the rising edge)."""

    def __init__(self, bus: int = 0, device: int = 0, max_speed_hz: int = 1_000_000) -> None:
        try:
            import spidev  # type: ignore[import-not-found]
        except ImportError as exc:  # a Pi extra: pip install rcs-teleop[pi]
            raise OSError("spidev is not installed (pip install 'rcs-teleop[pi]')") from exc
        self._spi = spidev.SpiDev()
        self._spi.open(bus, device)
        self._spi.mode = 0
        self._spi.max_speed_hz = max_speed_hz
        self.name = f"/dev/spidev{bus}.{device}"

    def xfer(self, data: bytes) -> bytes:
        return bytes(self._spi.xfer2(list(data)))

    def close(self) -> None:
        self._spi.close()
