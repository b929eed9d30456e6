"""One RS485 bus: a shared `AsyncModbusSerialClient` behind a lock, since the translation and
rotation drivers are two device ids on the same pair of wires and RTU allows one transaction
on the line at a time.

The client runs with `retries=0`: this class retries reads itself (and counts them), and never
retries a write unless asked, so a move trigger whose answer was lost is never sent twice. It
also keeps the spec's silence between frames (t3.5: 1.75 ms above 19200 baud), which pymodbus
does not, and tells a lost answer (timeout) from a garbled one (bytes arrived but no frame
passed its CRC).

RTU has no transaction ids, so a late answer to a timed-out request could pass for the next
request's reply: after a timeout the bus stays quiet a moment (20 ms at most, so the STOP that
follows a fault is not held up; a late answer arrives and is dropped), and a reply whose shape
does not match its request (device id, function code, register count, echoed address) is a
garbled frame, never data.

The silence is kept where it matters, on the line: it is counted from the moment the last
reply byte arrived and waited out in pymodbus' packet hook, just before the request's bytes
are written, so building the request and decoding the reply overlap it instead of adding to it
(Modbus RTU framing: a frame starts after at least t3.5 of silence; HM-60262E's Modbus RTU
chapter, communication timing, has the driver keep the same rule). The request is
then written at once: pymodbus' serial transport would only register a writer and write on
the loop's next turn, a delay after the silence that the line pays for.
"""

from __future__ import annotations

import asyncio
import contextlib
import select
import termios
import time
from collections.abc import Awaitable, Callable
from typing import Protocol

import structlog
from pymodbus import FramerType
from pymodbus.client import AsyncModbusSerialClient
from pymodbus.exceptions import ConnectionException, ModbusException, ModbusIOException
from pymodbus.pdu import ModbusPDU

from firmware_shims.drive import DriveFault, DriveStats, FaultReason
from firmware_shims.drive.azd_kd import registers as R
from firmware_shims.serial_line import char_time_s
from firmware_shims.serial_line.rtu import silences_s

log = structlog.get_logger("azd_kd.bus")

#: the last part of a silence is kept by a bounded spin: any timed sleep returns 50–100 µs late
#: here (timer slack, a virtual machine's timers), ~0.3 ms at worst
SPIN_S = 0.25e-3
QUIET_AFTER_TIMEOUT_S = 0.02  # a driver late by more than this is not answering at all

EXCEPTION_NAMES = {
    1: "illegal function",
    2: "illegal data address",
    3: "illegal data value",
    4: "device failure",
    5: "acknowledge",
    6: "device busy",
}


def _registers_from(device_id: int, function_code: int, count: int) -> Callable[[ModbusPDU], bool]:
    """The check of a reading's answer: from `device_id`, to `function_code`, `count` registers."""
    return lambda rr: (
        rr.dev_id == device_id
        and rr.function_code == function_code
        and len(getattr(rr, "registers", ())) == count
    )


class Line(Protocol):
    """What the bus connects to: a real port, or a simulated driver on a pty. A line may also
    say how long a character really takes on it (`char_s`: the emulated line of the simulator,
    0 for a bare pty); otherwise the bus's baud rate and framing decide."""

    async def open(self) -> str:
        """Make the port available; return its path."""
        ...

    async def close(self) -> None: ...


class PortLine:
    """A real serial port: nothing to start."""

    def __init__(self, port: str) -> None:
        self.port = port

    async def open(self) -> str:
        return self.port

    async def close(self) -> None:
        return None


class ModbusBus:
    def __init__(
        self,
        line: Line,
        *,
        baudrate: int = 115200,
        parity: str = "E",
        stopbits: int = 1,
        timeout_s: float = 0.1,
        read_retries: int = 2,
        frame_gap_s: float | None = None,
        broadcast_gap_s: float = 5e-3,
    ) -> None:
        self.line = line
        self.baudrate = baudrate
        self.parity = parity
        self.stopbits = stopbits
        self.timeout_s = timeout_s
        self.read_retries = read_retries
        self.char_s = char_time_s(baudrate, parity, stopbits)
        #: the real time of a character on the line, for timing predictions (0: no line time)
        self.line_char_s = float(getattr(line, "char_s", self.char_s))
        # Modbus over Serial Line V1.02 §2.5.1.1: t3.5, fixed at 1.75 ms above 19200 baud
        spec_gap_s = silences_s(baudrate, parity, stopbits)[1]
        self.frame_gap_s = spec_gap_s if frame_gap_s is None else frame_gap_s
        self.broadcast_gap_s = broadcast_gap_s
        self._broadcast_at = -1e9
        self.port = ""
        self._client: AsyncModbusSerialClient | None = None
        self._lock = asyncio.Lock()
        self._users = 0
        self._free_at = 0.0
        self._quiet_until = 0.0
        self.sent_at = 0.0
        self._rx_seen = False
        self._direct_transport: object | None = None
        #: a simulated line whose relay thread shares this process (and its GIL) asks the bus
        #: to let go of the GIL this long after each write, or the relay reads the bytes (and
        #: starts their line time) only once this thread next blocks, ~0.1 ms later
        self.handoff_s = float(getattr(line, "handoff_s", 0.0))

    # -- lifetime: shared by the drives on this bus ---------------------------------------------
    async def acquire(self) -> None:
        """First user opens the line and connects; later users share it."""
        async with self._lock:
            if self._users == 0:
                await self._connect()
            self._users += 1

    async def release(self) -> None:
        async with self._lock:
            self._users = max(0, self._users - 1)
            if self._users == 0:
                if self._client is not None:
                    self._client.close()
                    self._client = None
                await self.line.close()

    async def _connect(self) -> None:
        self.port = await self.line.open()
        client = AsyncModbusSerialClient(
            self.port,
            framer=FramerType.RTU,
            baudrate=self.baudrate,
            bytesize=8,
            parity=self.parity,
            stopbits=self.stopbits,
            timeout=self.timeout_s,
            retries=0,
            reconnect_delay=0.1,
            trace_packet=self._trace,
        )
        try:
            ok = await client.connect()
        except (termios.error, OSError) as exc:  # pymodbus may raise instead of returning False
            ok = False
            detail = str(exc)
        else:
            detail = "connect() returned False"
        if not ok:
            client.close()
            await self.line.close()
            hint = (
                "check the port exists and is ours (dialout group); on a pty use parity N"
                if self.parity != "N"
                else "check the port exists and is ours (dialout)"
            )
            raise DriveFault(
                FaultReason.DRIVE_NOT_READY, f"cannot open {self.port}: {detail}", hint=hint
            )
        self._client = client
        log.info(
            "bus_open",
            port=self.port,
            baudrate=self.baudrate,
            parity=self.parity,
            gap_us=round(self.frame_gap_s * 1e6),
        )

    def _trace(self, sending: bool, data: bytes) -> bytes:
        if sending:
            self._write_at_once()
            self._keep_silence()
            self.sent_at = time.monotonic()  # the request's first byte goes on the line now
        elif data:
            self._rx_seen = True
            self._free_at = time.monotonic()  # the line is silent from its last byte
        return data

    def _write_at_once(self) -> None:
        """Make the transport about to send this request write it now, with pymodbus' own
        write routine (which still falls back to a loop writer if the port takes only part),
        instead of on the loop's next turn. Checked per request: a reconnect makes a new
        transport. A transport without that routine keeps its own write path."""
        transport = getattr(getattr(self._client, "ctx", None), "transport", None)
        if transport is None or transport is self._direct_transport:
            return
        ready = getattr(transport, "intern_write_ready", None)
        if ready is None or not isinstance(getattr(transport, "intern_write_buffer", None), list):
            return

        handoff_s = self.handoff_s

        def write(data: bytes) -> None:
            transport.intern_write_buffer.append(data)
            ready()
            if handoff_s:
                time.sleep(handoff_s)  # the GIL to the relay thread that now reads the bytes

        transport.write = write
        self._direct_transport = transport

    def wire_s(self, nbytes: float) -> float:
        """Line time of `nbytes` characters (0 on a line with no timing)."""
        return nbytes * self.line_char_s

    # -- transactions ---------------------------------------------------------------------------
    async def read(self, device_id: int, address: int, count: int, stats: DriveStats) -> list[int]:
        """FC03, retried up to `read_retries` times on a lost or garbled answer."""
        client = self._need_client()
        rr = await self._transact(
            lambda: client.read_holding_registers(address, count=count, device_id=device_id),
            stats,
            retries=self.read_retries,
            what=f"read 0x{address:04X}x{count}",
            device_id=device_id,
            check=_registers_from(device_id, R.FC_READ_HOLDING, count),
        )
        return list(rr.registers)

    async def write(
        self,
        device_id: int,
        address: int,
        values: list[int],
        stats: DriveStats,
        *,
        retries: int = 0,
    ) -> None:
        """FC16; by default never resent (a lost answer is a fault, not a second move)."""
        client = self._need_client()
        await self._transact(
            lambda: client.write_registers(address, values, device_id=device_id),
            stats,
            retries=retries,
            what=f"write 0x{address:04X}x{len(values)}",
            device_id=device_id,
            check=lambda rr: (
                rr.dev_id == device_id
                and rr.function_code == R.FC_WRITE_MULTIPLE
                and getattr(rr, "address", None) == address
                and getattr(rr, "count", None) == len(values)
            ),
        )

    async def write_read(
        self,
        device_id: int,
        write_address: int,
        values: list[int],
        read_address: int,
        read_count: int,
        stats: DriveStats,
    ) -> list[int]:
        """FC17: write, then read, in one transaction (never resent: it may carry a move)."""
        client = self._need_client()
        rr = await self._transact(
            lambda: client.readwrite_registers(
                read_address=read_address,
                read_count=read_count,
                write_address=write_address,
                values=values,
                device_id=device_id,
            ),
            stats,
            retries=0,
            what=f"write 0x{write_address:04X}x{len(values)} + read 0x{read_address:04X}",
            device_id=device_id,
            check=_registers_from(device_id, R.FC_READ_WRITE, read_count),
        )
        return list(rr.registers)

    async def broadcast(self, address: int, values: list[int], stats: DriveStats) -> None:
        """FC16 to id 0: every driver on the bus executes it, none answers. The bus then stays
        quiet `broadcast_gap_s` (the drivers' processing, unknown for the AZ: 5 ms, as
        Oriental's own master waits around each transaction)."""
        client = self._need_client()
        async with self._lock:
            if (quiet := self._quiet_until - time.monotonic()) > 0:
                await asyncio.sleep(quiet)
            await self._gap()
            stats.requests += 1
            try:
                await client.write_registers(
                    address, values, device_id=0, no_response_expected=True
                )
            except ModbusException as exc:
                raise DriveFault(
                    FaultReason.DRIVE_TIMEOUT,
                    f"broadcast write 0x{address:04X} on {self.port}: {exc}",
                    hint="check the serial port",
                ) from exc
            request_s = self.wire_s(R.write_frame_bytes(len(values))[0])
            self._free_at = time.monotonic() + request_s
            self._quiet_until = self._free_at + self.broadcast_gap_s
            self._broadcast_at = time.monotonic()

    def broadcast_recent(self, within_s: float) -> bool:
        """A broadcast went out less than `within_s` ago (one STOP frame serves every axis)."""
        return time.monotonic() - self._broadcast_at < within_s

    def _need_client(self) -> AsyncModbusSerialClient:
        if self._client is None:
            raise DriveFault(
                FaultReason.DRIVE_NOT_READY,
                "bus not open",
                hint="the drive was not opened (or was closed)",
            )
        return self._client

    async def _gap(self) -> None:
        """The coarse part of the silence (slow baud rates), leaving the loop free; the last
        millisecond is kept by `_keep_silence` at the moment the request is written."""
        remaining = self._free_at + self.frame_gap_s - time.monotonic()
        if remaining > 0.002:
            await asyncio.sleep(remaining - 0.001)

    def _keep_silence(self) -> None:
        """Wait out the rest of the silence (loop timers are 1 ms; this is well under one): a
        sleep up to `SPIN_S` before its end, then a bounded spin to the exact moment (at
        115200 baud the whole silence is 0.33 ms, most of it spent decoding the reply)."""
        until = self._free_at + self.frame_gap_s
        if (left := until - time.monotonic()) > SPIN_S:
            time.sleep(left - SPIN_S)
        spin_until(until)

    async def _transact(
        self,
        call: Callable[[], Awaitable[ModbusPDU]],
        stats: DriveStats,
        *,
        retries: int,
        what: str,
        device_id: int,
        check: Callable[[ModbusPDU], bool] = lambda rr: True,
    ) -> ModbusPDU:
        async with self._lock:
            attempt = 0
            while True:
                if (quiet := self._quiet_until - time.monotonic()) > 0:
                    await asyncio.sleep(quiet)  # a late answer to a timed-out request lands now
                await self._gap()
                self._rx_seen = False
                stats.requests += 1
                t0 = time.perf_counter()
                try:
                    rr = await call()
                    error: tuple[FaultReason, str] | None = None
                    if not rr.isError() and not check(rr):
                        # RTU has no transaction ids: a reply of the wrong shape is a late
                        # answer to an earlier request (or a foreign one), never data
                        stats.crc_errors += 1
                        error = (FaultReason.DRIVE_CRC, "reply does not match the request")
                except ModbusIOException as exc:
                    error = self._lost(stats, str(exc))
                except ConnectionException as exc:
                    stats.timeouts += 1
                    error = (FaultReason.DRIVE_TIMEOUT, f"not connected: {exc}")
                except ModbusException as exc:
                    stats.crc_errors += 1
                    error = (FaultReason.DRIVE_CRC, f"bad reply: {exc}")
                finally:
                    if not self._rx_seen:  # nothing came back: silent since the timeout
                        self._free_at = time.monotonic()
                if error is not None and error[0] is FaultReason.DRIVE_TIMEOUT:
                    # let a late answer arrive (and be dropped) before the next request, so it
                    # can never be taken for that request's reply; bounded, since the next
                    # request may be the STOP of the fault that follows
                    quiet_s = min(self.timeout_s, QUIET_AFTER_TIMEOUT_S)
                    self._quiet_until = time.monotonic() + quiet_s
                latency_s = time.perf_counter() - t0
                _record_latency(stats, latency_s)
                if error is None:
                    if rr.isError():
                        stats.exceptions += 1
                        code = int(getattr(rr, "exception_code", 0))
                        raise DriveFault(
                            FaultReason.DRIVE_EXCEPTION,
                            f"{what} on id {device_id}: exception {code} "
                            f"({EXCEPTION_NAMES.get(code, 'unknown')})",
                            hint="the driver refused the request: check the register map, "
                            "the device id and the values written",
                        )
                    return rr
                reason, detail = error
                if attempt >= retries:
                    if reason is FaultReason.DRIVE_CRC:
                        hint = "check the RS485 wiring, termination, baud rate and parity"
                        raise DriveFault(reason, f"{what} on id {device_id}: {detail}", hint=hint)
                    raise DriveFault(
                        reason,
                        f"no drive answers as id {device_id} on {self.port} ({what}: {detail})",
                        hint=f"check that a driver is set to id {device_id} (its ID switch), "
                        "powered, and on this RS485 cable, at this baud rate and parity",
                    )
                attempt += 1
                stats.retries += 1
                log.warning(
                    "bus_retry", what=what, device_id=device_id, reason=reason.name, attempt=attempt
                )

    def _lost(self, stats: DriveStats, detail: str) -> tuple[FaultReason, str]:
        if self._rx_seen:
            stats.crc_errors += 1
            return FaultReason.DRIVE_CRC, "answer failed its CRC (garbled frame)"
        stats.timeouts += 1
        return FaultReason.DRIVE_TIMEOUT, f"no answer within {self.timeout_s * 1e3:.0f} ms"

    async def close(self) -> None:
        """Force-close regardless of users (tools, tests)."""
        self._users = 1
        with contextlib.suppress(Exception):
            await self.release()


def spin_until(until: float) -> None:
    """Busy-wait to `until` (time.monotonic): callers bound it to `SPIN_S`. Each turn lets go
    of the GIL, not of the CPU (`sched_yield` beside a busy process would give the CPU away for
    a whole time slice, milliseconds)."""
    while time.monotonic() < until:
        select.select([], [], [], 0)


def _record_latency(stats: DriveStats, latency_s: float) -> None:
    ms = latency_s * 1e3
    extra = stats.extra
    n = extra.get("latency_n", 0) + 1
    extra["latency_n"] = n
    extra["latency_ms_last"] = round(ms, 3)
    extra["latency_ms_max"] = round(max(ms, extra.get("latency_ms_max", 0.0)), 3)
    mean = extra.get("latency_ms_mean", 0.0)
    extra["latency_ms_mean"] = round(mean + (ms - mean) / n, 4)
    extra["bus_s"] = extra.get("bus_s", 0.0) + latency_s
