"""The tool clamp on the slave's sliding plate: opened and closed on the master's `Clamp`
command. While it is open the slave refuses translation (the tool would slip)."""

from __future__ import annotations

import abc

from firmware_shims.clock import Clock


class ClampActuator(abc.ABC):
    @property
    @abc.abstractmethod
    def closed(self) -> bool: ...

    @abc.abstractmethod
    async def set_closed(self, closed: bool) -> None:
        """Open or close and wait until the clamp reports the new position."""


class SimClamp(ClampActuator):
    """A simulated clamp that takes `travel_s` (simulated time) to open or close."""

    def __init__(self, clock: Clock, closed: bool = True, travel_s: float = 0.3) -> None:
        self.clock = clock
        self._closed = closed
        self.travel_s = travel_s
        self.operations = 0

    @property
    def closed(self) -> bool:
        return self._closed

    async def set_closed(self, closed: bool) -> None:
        if closed != self._closed:
            await self.clock.sleep(self.travel_s)
            self._closed = closed
            self.operations += 1
