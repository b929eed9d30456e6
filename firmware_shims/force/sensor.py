"""Force stream: parser, the real reader (pyserial-asyncio-fast), and a simulated amplifier
writing to a pty so that the same reader code runs in loopback and CI.

Line format: one reading in newtons per line, ASCII, optional unit, CR/LF tolerated, e.g.
`+0.1234 N`. Anything else (noise on the line, a torn line at start-up, an over-range value) is
counted and dropped. Ages are real (monotonic) time, since staleness is about the serial link.
"""

from __future__ import annotations

import abc
import asyncio
import contextlib
import math
import os
import re
import time
from typing import Any, Literal

import numpy as np
import serial_asyncio_fast
import structlog
from pydantic import BaseModel, ConfigDict, Field

from firmware_shims.azd_kd.pty import RelayPty
from firmware_shims.clock import Clock

log = structlog.get_logger("force")

MAX_LINE_BYTES = 64
_LINE = re.compile(rb"^\s*([+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?)\s*(?:N)?\s*$")


class ForceConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")
    backend: Literal["none", "sim", "serial"] = "none"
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


class LineParser:
    """Bytes of one line → newtons, or None (counted) if the line is not a valid reading."""

    def __init__(self, range_n: float = 2.0, overrange: float = 1.1) -> None:
        self.limit_n = range_n * overrange
        self.valid_n = 0
        self.malformed_n = 0
        self.overrange_n = 0

    def parse(self, line: bytes) -> float | None:
        m = _LINE.match(line) if len(line) <= MAX_LINE_BYTES else None
        if m is None:
            self.malformed_n += 1
            return None
        value = float(m.group(1))
        if not math.isfinite(value) or abs(value) > self.limit_n:
            self.overrange_n += 1
            return None
        self.valid_n += 1
        return value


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
    def reading(self) -> tuple[float | None, float | None]:
        return None, None

    def stats(self) -> dict[str, Any]:
        return {"backend": "none"}


class SerialForceSensor(ForceSensor):
    """Reads the amplifier's line stream with pyserial-asyncio-fast."""

    def __init__(self, port: str, *, baudrate: int = 115200, max_age_ms: float = 250.0,
                 range_n: float = 2.0, overrange: float = 1.1) -> None:
        self.port = port
        self.baudrate = baudrate
        self.max_age_ms = max_age_ms
        self.parser = LineParser(range_n, overrange)
        self.latest_n: float | None = None
        self.latest_at = 0.0
        self.lines_n = 0
        self.errors_n = 0
        self._writer: asyncio.StreamWriter | None = None
        self._task: asyncio.Task[None] | None = None

    async def start(self) -> None:
        reader, self._writer = await serial_asyncio_fast.open_serial_connection(
            url=self.port, baudrate=self.baudrate, limit=4 * MAX_LINE_BYTES)
        self._task = asyncio.create_task(self._read_loop(reader), name="force-reader")
        log.info("force_open", port=self.port, baudrate=self.baudrate)

    def feed(self, line: bytes) -> None:
        """One line from the stream (also the parser's test seam)."""
        self.lines_n += 1
        value = self.parser.parse(line)
        if value is not None:
            self.latest_n = value
            self.latest_at = time.monotonic()

    async def _read_loop(self, reader: asyncio.StreamReader) -> None:
        first = True
        discarding = False  # inside a line far too long: dropped, counted once
        while True:
            try:
                line = await reader.readuntil(b"\n")
            except asyncio.LimitOverrunError as exc:
                await reader.readexactly(exc.consumed)
                if not discarding:
                    self.lines_n += 1
                    self.parser.malformed_n += 1
                discarding = True
                continue
            except asyncio.IncompleteReadError:
                log.warning("force_stream_closed", port=self.port)
                return
            except Exception as exc:  # a dead port must not kill the daemon
                self.errors_n += 1
                log.error("force_read_error", port=self.port, error=str(exc))
                return
            if discarding:  # the tail of the over-long line
                discarding = False
                continue
            if first:  # the first line may be torn (we joined mid-line): not a fault
                first = False
                if _LINE.match(line) is None:
                    continue
            self.feed(line)

    def reading(self) -> tuple[float | None, float | None]:
        if self.latest_n is None:
            return None, None
        age_ms = (time.monotonic() - self.latest_at) * 1e3
        if age_ms > self.max_age_ms:
            return None, None
        return self.latest_n, age_ms

    def stats(self) -> dict[str, Any]:
        force, age = self.reading()
        return {
            "backend": "serial", "port": self.port, "lines_n": self.lines_n,
            "valid_n": self.parser.valid_n, "malformed_n": self.parser.malformed_n,
            "overrange_n": self.parser.overrange_n, "errors_n": self.errors_n,
            "force_n": force, "age_ms": age, "stale": force is None,
        }

    async def close(self) -> None:
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
            self._task = None
        if self._writer is not None:
            self._writer.close()
            self._writer = None


class SimAmplifier:
    """Writes a plausible force signal (slow sine plus noise, in simulated time) as lines to a
    serial port path, optionally garbling every n-th line."""

    def __init__(self, port: str, config: ForceConfig, clock: Clock) -> None:
        self.port = port
        self.config = config
        self.clock = clock
        self.rng = np.random.default_rng(config.seed)
        self.lines_n = 0
        self._fd = -1
        self._task: asyncio.Task[None] | None = None
        self.paused = False  # tests: stop streaming to make the data stale

    def line(self) -> bytes:
        c = self.config
        self.lines_n += 1
        if c.sim_garbage_every_n and self.lines_n % c.sim_garbage_every_n == 0:
            return b"\x00#E!r" + bytes(self.rng.integers(33, 127, 5).tolist()) + b"\r\n"
        t = self.clock.now()
        f = c.sim_amplitude_n * math.sin(2 * math.pi * t / c.sim_period_s)
        f += c.sim_noise_n * float(self.rng.standard_normal())
        f = round(f / 0.002) * 0.002  # the sensor's resolution
        return f"{f:+.4f} N\r\n".encode()

    async def start(self) -> None:
        self._fd = os.open(self.port, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        self._task = asyncio.create_task(self._run(), name="force-sim")

    async def _run(self) -> None:
        period = 1.0 / self.config.sim_rate_hz
        while True:
            if not self.paused:
                with contextlib.suppress(BlockingIOError, OSError):
                    os.write(self._fd, self.line())
            await asyncio.sleep(period)  # real time: the stream is a real serial link

    async def close(self) -> None:
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
            self._task = None
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1


class SimForceSensor(ForceSensor):
    """The real `SerialForceSensor` reading a simulated amplifier across a pty pair."""

    def __init__(self, config: ForceConfig, clock: Clock) -> None:
        self.config = config
        self.clock = clock
        self.pty = RelayPty()
        self.reader: SerialForceSensor | None = None
        self.amplifier: SimAmplifier | None = None

    async def start(self) -> None:
        reader_end, amp_end = await self.pty.start()
        c = self.config
        self.amplifier = SimAmplifier(amp_end, c, self.clock)
        self.reader = SerialForceSensor(reader_end, baudrate=c.baudrate, max_age_ms=c.max_age_ms,
                                        range_n=c.range_n, overrange=c.overrange)
        await self.reader.start()
        await self.amplifier.start()

    def reading(self) -> tuple[float | None, float | None]:
        return self.reader.reading() if self.reader else (None, None)

    def stats(self) -> dict[str, Any]:
        s = self.reader.stats() if self.reader else {}
        return {**s, "backend": "sim"}

    async def close(self) -> None:
        if self.amplifier is not None:
            await self.amplifier.close()
        if self.reader is not None:
            await self.reader.close()
        await self.pty.close()


def build_force_sensor(config: ForceConfig, clock: Clock) -> ForceSensor:
    if config.backend == "sim":
        return SimForceSensor(config, clock)
    if config.backend == "serial":
        return SerialForceSensor(config.port, baudrate=config.baudrate,
                                 max_age_ms=config.max_age_ms, range_n=config.range_n,
                                 overrange=config.overrange)
    return NullForceSensor()
