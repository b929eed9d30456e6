"""A pseudo-terminal pair with two named ends, standing in for an RS485 line in tests, loopback
and `rcs drive sim`.

`os.openpty()` names only one end, so either socat joins two ptys, or `RelayPty` does it
in-process (two ptys, a thread copying bytes between their master sides). The relay can also
emulate the line's byte timing: RS485 is half duplex, so each chunk occupies the one line for
`len × char_s` after the line is free, and is delivered when its last byte would have arrived.
A thread with `select` timeouts (woken early, then spinning to the due time on zero-timeout
`select` calls, which let go of the GIL but not of the CPU) keeps that timing to a few µs (the
asyncio loop rounds timers to 1 ms, and any timed sleep, even `time.sleep(0)`, returns tens of
µs late on a virtual machine); it asks Linux for a 1 µs timer slack (the default 50 µs would
make every emulated frame late by that much). A pty refuses even/odd parity (tcsetattr
EINVAL): pty setups use parity N.

A simulated device living in the relay's process may also put its bytes on the line directly
(`transmit`, stamped when called) instead of through its pty, whose hop to the relay thread is
emulation plumbing, not line time; and the relay can keep the device's turnaround (the least
silence between the last byte the device received and its answer: a Modbus RTU slave's 3.5
characters), so a fast simulated device still answers no sooner than a real one may. A `gate`
(the device's receiver, e.g. `rtu.RtuReceiver`) decides what of the bytes reaching end B it
takes, given their line times: a real slave's receive-side framing.
"""

from __future__ import annotations

import abc
import asyncio
import contextlib
import ctypes
import ctypes.util
import heapq
import os
import select
import shutil
import subprocess
import threading
import time
import tty
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import structlog

log = structlog.get_logger("azd_kd.pty")


PR_SET_TIMERSLACK = 29
#: the relay wakes this much before a chunk is due and spins the rest, since a thread's wake-up
#: from `select` is itself late by tens of µs (up to ~0.25 ms on a busy virtual machine)
EARLY_WAKE_S = 200e-6


def _fine_timer_slack(slack_ns: int = 1000) -> None:
    """This thread's timer slack (Linux prctl); elsewhere, or if refused, nothing changes."""
    with contextlib.suppress(Exception):
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        libc.prctl(PR_SET_TIMERSLACK, ctypes.c_ulong(slack_ns), 0, 0, 0)


class PtyPair(abc.ABC):
    """Two connected serial ports: `end_a` (the master's side) and `end_b` (the device's)."""

    end_a: str
    end_b: str

    @abc.abstractmethod
    async def start(self) -> tuple[str, str]: ...

    @abc.abstractmethod
    async def close(self) -> None: ...

    @property
    def bytes_relayed(self) -> int:
        return 0


def link_end(target: str, link: str | None) -> str:
    if link is None:
        return target
    path = Path(link)
    with contextlib.suppress(FileNotFoundError):
        path.unlink()
    path.symlink_to(target)
    return str(path)


@dataclass(frozen=True)
class LineRecord:
    """One chunk on the emulated line (monotonic seconds): `to_device` is its direction,
    `start`/`end` its line time, `delivered` when the relay wrote it to the other end."""

    to_device: bool
    nbytes: int
    start: float
    end: float
    delivered: float


class FrameGate(Protocol):
    """The device's receiver (e.g. `rtu.RtuReceiver`): which of the characters reaching end B
    make frames it takes, given their line times; told when end B's own transmissions end."""

    def feed(self, data: bytes, start: float, end: float) -> list[bytes]: ...

    def transmitted(self, end: float) -> None: ...


class RelayPty(PtyPair):
    """Two ptys joined by an in-process relay thread, optionally with line byte timing.

    `turnaround_s`: the least silence end B (the device's) keeps after the last byte it
    received before it answers. `gate`: end B's receiver, which decides what it takes (called
    from the relay thread). `record`: keep a `LineRecord` of every chunk (tests)."""

    def __init__(
        self,
        *,
        char_s: float = 0.0,
        links: tuple[str | None, str | None] = (None, None),
        turnaround_s: float = 0.0,
        gate: FrameGate | None = None,
        record: bool = False,
    ) -> None:
        self.char_s = char_s
        self.gate = gate
        self.links = links
        self.turnaround_s = turnaround_s
        self.records: list[LineRecord] | None = [] if record else None
        self._fds: list[int] = []
        self._thread: threading.Thread | None = None
        self._wake_r, self._wake_w = -1, -1
        self._running = False
        self._relayed = 0
        self._outbox: list[tuple[float, bytes]] = []  # (stamp, data) from `transmit`
        self._outbox_lock = threading.Lock()
        self._seq = 0
        self._line_free_at = 0.0
        self._device_heard_at = 0.0  # when the last chunk to the device end arrived there

    async def start(self) -> tuple[str, str]:
        m_a, s_a = os.openpty()
        m_b, s_b = os.openpty()
        for fd in (s_a, s_b):
            tty.setraw(fd)  # no echo, no line discipline, before anyone opens the ends
        for fd in (m_a, m_b):
            os.set_blocking(fd, False)
        self._wake_r, self._wake_w = os.pipe()
        # the slave fds stay open here so that a client closing its end never hangs up the pty
        self._fds = [m_a, s_a, m_b, s_b, self._wake_r, self._wake_w]
        self._peer = {m_a: m_b, m_b: m_a}
        self._device_fd = m_b
        self.end_a = link_end(os.ttyname(s_a), self.links[0])
        self.end_b = link_end(os.ttyname(s_b), self.links[1])
        self._running = True
        self._thread = threading.Thread(target=self._run, name="pty-relay", daemon=True)
        self._thread.start()
        log.debug(
            "pty_relay_started", end_a=self.end_a, end_b=self.end_b, char_us=self.char_s * 1e6
        )
        return self.end_a, self.end_b

    @property
    def bytes_relayed(self) -> int:
        return self._relayed

    def transmit(self, data: bytes) -> None:
        """End B's device puts `data` on the line now (thread-safe): what its transmitter does,
        without the hop through its pty to the relay thread."""
        with self._outbox_lock:
            if not data or not self._running:  # nothing to send, or the line is gone
                return
            self._outbox.append((time.monotonic(), data))
            with contextlib.suppress(OSError):
                os.write(self._wake_w, b"t")

    def _schedule(
        self, queue: list[tuple[float, int, int, bytes, float]], src: int, data: bytes, t: float
    ) -> None:
        """`data` went on the line at `t` (or once the line is free, and for the device once
        its turnaround has passed); queue it for when its last byte arrives."""
        self._relayed += len(data)  # on the line now: counted before anyone sees it
        start = max(t, self._line_free_at)
        from_device = src == self._device_fd
        if from_device:
            start = max(start, self._device_heard_at + self.turnaround_s)
        end = start + len(data) * self.char_s
        self._line_free_at = end
        if not from_device:
            self._device_heard_at = end
        elif self.gate is not None:
            self.gate.transmitted(end)
        self._seq += 1
        heapq.heappush(queue, (end, self._seq, self._peer[src], data, start))

    def _run(self) -> None:
        if self.char_s:
            _fine_timer_slack()
        masters = list(self._peer)
        queue: list[tuple[float, int, int, bytes, float]] = []  # (due, seq, dst, data, start)
        while self._running:
            timeout = None
            if queue:  # wake a little early, then yield until the exact delivery time
                timeout = max(0.0, queue[0][0] - time.monotonic() - EARLY_WAKE_S)
            try:
                readable, _, _ = select.select([*masters, self._wake_r], [], [], timeout)
            except (OSError, ValueError):
                return
            now = time.monotonic()
            for fd in readable:
                if fd == self._wake_r:
                    with contextlib.suppress(OSError):
                        os.read(fd, 4096)
                    with self._outbox_lock:
                        sent, self._outbox = self._outbox, []
                    for stamp, data in sent:
                        self._schedule(queue, self._device_fd, data, stamp)
                    continue
                try:
                    data = os.read(fd, 4096)
                except (BlockingIOError, InterruptedError):
                    continue
                except OSError:  # EIO: nobody has the end open right now
                    continue
                if data:
                    self._schedule(queue, fd, data, now)
            if queue and not readable:
                due = queue[0][0]
                while time.monotonic() < due:
                    # not sched_yield: beside a busy process it gives the CPU away for a
                    # whole time slice (ms); a zero-timeout select only lets go of the GIL
                    select.select([], [], [], 0)
            now = time.monotonic()
            while queue and queue[0][0] <= now:
                due, _, dst, data, start = heapq.heappop(queue)
                to_device = dst == self._device_fd
                if to_device and self.gate is not None:
                    for frame in self.gate.feed(data, start, due):
                        self._write_all(dst, frame)
                else:
                    self._write_all(dst, data)
                if self.records is not None:
                    self.records.append(LineRecord(to_device, len(data), start, due, now))

    def _write_all(self, fd: int, data: bytes) -> None:
        view = memoryview(data)
        deadline = time.monotonic() + 1.0
        while view and time.monotonic() < deadline:
            try:
                n = os.write(fd, view)
                view = view[n:]
            except BlockingIOError:
                select.select([], [fd], [], 0.01)
            except OSError:
                return

    async def close(self) -> None:
        with self._outbox_lock:  # no `transmit` writes to the wake pipe once it may be closed
            self._running = False
        if self._wake_w >= 0:
            with contextlib.suppress(OSError):
                os.write(self._wake_w, b"x")
        if self._thread is not None:
            await asyncio.to_thread(self._thread.join, 2.0)
            self._thread = None
        for fd in self._fds:
            with contextlib.suppress(OSError):
                os.close(fd)
        self._fds = []
        self._wake_r, self._wake_w = -1, -1
        for link in self.links:
            if link:
                with contextlib.suppress(FileNotFoundError):
                    Path(link).unlink()


class SocatPty(PtyPair):
    """`socat pty,raw,echo=0,link=A pty,raw,echo=0,link=B` (no byte timing)."""

    def __init__(self, links: tuple[str, str]) -> None:
        self.links = links
        self._proc: subprocess.Popen[bytes] | None = None

    async def start(self) -> tuple[str, str]:
        exe = shutil.which("socat")
        if exe is None:
            raise FileNotFoundError("socat is not installed (apt-get install socat)")
        for link in self.links:
            with contextlib.suppress(FileNotFoundError):
                Path(link).unlink()
        self._proc = subprocess.Popen(
            [exe, f"pty,raw,echo=0,link={self.links[0]}", f"pty,raw,echo=0,link={self.links[1]}"],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        deadline = time.monotonic() + 5.0
        while not all(Path(link).exists() for link in self.links):
            if self._proc.poll() is not None or time.monotonic() > deadline:
                await self.close()
                raise RuntimeError("socat did not create the pty pair")
            await asyncio.sleep(0.01)
        self.end_a, self.end_b = self.links
        return self.end_a, self.end_b

    async def close(self) -> None:
        if self._proc is not None:
            self._proc.terminate()
            try:
                await asyncio.to_thread(self._proc.wait, 2.0)
            except subprocess.TimeoutExpired:
                self._proc.kill()
            self._proc = None


def make_pty_pair(
    kind: str = "relay",
    *,
    char_s: float = 0.0,
    links: tuple[str | None, str | None] = (None, None),
    turnaround_s: float = 0.0,
    gate: FrameGate | None = None,
) -> PtyPair:
    if kind == "relay":
        return RelayPty(char_s=char_s, links=links, turnaround_s=turnaround_s, gate=gate)
    if kind == "socat":
        if char_s:
            raise ValueError("byte timing needs the in-process relay, not socat")
        if links[0] is None or links[1] is None:
            raise ValueError("socat needs two link paths")
        return SocatPty((links[0], links[1]))
    raise ValueError(f"unknown pty kind {kind!r}")
