"""Modbus RTU framing as a receiving slave keeps it (Modbus over Serial Line V1.02 §2.5.1.1).

A frame is a run of characters with at most t1.5 between two of them, after at least t3.5 of
silence on the line (counted from the last character anyone put on it, the slave's own reply
included). Above 19200 baud both are fixed: t1.5 = 750 µs, t3.5 = 1.75 ms; below, 1.5 and 3.5
character times. A frame that breaks either rule, fails its CRC, or is not exactly one request
is discarded without a reply, and so is a frame for a device id nobody on this end serves:
the master sees silence (a timeout), as it would from a real bus.

Timing is judged only on an emulated line (`timing`): on a bare pty the chunks' times are when
a thread got round to reading them, not line times (a starved reader would see two well-spaced
requests as one), so there requests are taken by their length, one after the other, and only
a bad CRC, an unknown function code or an absent id is discarded.

The receiver decides on a frame as soon as its last byte is in (the request length follows
from the function code), so a simulated slave answers no later than a real one. A real slave
also discards a frame followed within t3.5 by more characters; here the frame has already run
by then, and only the intruding frame is discarded (so the master still sees no answer to its
second request)."""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Callable

import structlog

from firmware_shims.serial_line import char_time_s

log = structlog.get_logger("rtu.rx")

#: the spec's fixed silences above 19200 baud
FIXED_T15_S = 750e-6
FIXED_T35_S = 1.75e-3


def silences_s(
    baudrate: int, parity: str = "E", stopbits: int = 1, bytesize: int = 8
) -> tuple[float, float]:
    """(t1.5, t3.5) in seconds at this baud rate and framing."""
    if baudrate > 19200:
        return FIXED_T15_S, FIXED_T35_S
    char_s = char_time_s(baudrate, parity, stopbits, bytesize)
    return 1.5 * char_s, 3.5 * char_s


def crc16(data: bytes) -> int:
    """Modbus CRC-16 (polynomial 0xA001 reflected, initial 0xFFFF); sent low byte first."""
    crc = 0xFFFF
    for b in data:
        crc ^= b
        for _ in range(8):
            crc = (crc >> 1) ^ 0xA001 if crc & 1 else crc >> 1
    return crc


def with_crc(pdu: bytes) -> bytes:
    """An ADU (id + PDU) with its CRC appended."""
    crc = crc16(pdu)
    return pdu + bytes([crc & 0xFF, crc >> 8])


def crc_ok(frame: bytes) -> bool:
    return len(frame) >= 4 and crc16(frame[:-2]) == frame[-2] | frame[-1] << 8


def request_length(frame: bytes) -> int | None:
    """The length a request starting with these bytes has, or None while its header is not
    in yet; -1 for a function code a slave cannot size (the frame is discarded)."""
    if len(frame) < 2:
        return None
    fc = frame[1]
    if fc in (0x01, 0x02, 0x03, 0x04, 0x05, 0x06, 0x08):
        return 8
    if fc in (0x0F, 0x10):
        return None if len(frame) < 7 else 9 + frame[6]
    if fc == 0x17:
        return None if len(frame) < 11 else 13 + frame[10]
    return -1


class RtuReceiver:
    """The receiving half of a slave's UART, fed the characters on the line with their line
    times (`start` of the first, `end` of the last); returns the frames to process.
    `serves(device_id)` says which ids are on this end (0, broadcast, always is)."""

    def __init__(
        self,
        t15_s: float,
        t35_s: float,
        serves: Callable[[int], bool] = lambda _id: True,
        *,
        timing: bool = True,
    ) -> None:
        self.timing = timing
        self.t15_s = t15_s
        self.t35_s = t35_s
        self.serves = serves
        self._buf = bytearray()
        self._bad = False  # the frame in progress breaks a rule: discard it whole
        self._line_quiet_from = -math.inf  # end of the last character on the line (either way)
        self.discarded: Counter[str] = Counter()
        self.frames = 0

    def transmitted(self, end: float) -> None:
        """The slave's own reply ended at `end`: the line is silent from then."""
        self._line_quiet_from = max(self._line_quiet_from, end)

    def _drop(self, why: str) -> None:
        self.discarded[why] += 1
        log.info("rtu_frame_discarded", why=why, nbytes=len(self._buf))
        self._buf.clear()
        self._bad = False

    def feed(self, data: bytes, start: float, end: float) -> list[bytes]:
        if not self.timing:
            return self._split(data)
        gap = start - self._line_quiet_from
        if self._buf or self._bad:
            if gap > self.t35_s:  # silence: what came before is over
                if self._buf:  # ... short of its length
                    self._drop("frame incomplete")
                self._bad = False
            elif gap > self.t15_s and not self._bad:  # a pause inside the frame
                self._drop("pause inside the frame")
                self._bad = True
        elif gap < self.t35_s:  # a new frame needs t3.5 of silence before it
            self._bad = True
            self.discarded["no silence before the frame"] += 1
            log.info("rtu_frame_discarded", why="no silence before the frame", nbytes=len(data))
        self._line_quiet_from = end
        if self._bad:
            self._buf.clear()  # swallowed until the line has been quiet for t3.5
            return []
        self._buf += data
        need = request_length(bytes(self._buf))
        if need is None:
            return []
        frame = bytes(self._buf)
        if need < 0 or len(frame) > need:
            self._drop("not one request (unknown function, or more bytes than one request)")
            self._bad = True  # the rest of it too, until the line is quiet
            return []
        if len(frame) < need:
            return []
        self._buf.clear()
        return self._take(frame)

    def _take(self, frame: bytes) -> list[bytes]:
        if not crc_ok(frame):
            self.discarded["bad CRC"] += 1
            log.info("rtu_frame_discarded", why="bad CRC", nbytes=len(frame))
            return []
        if frame[0] != 0 and not self.serves(frame[0]):
            self.discarded["absent device id"] += 1
            return []
        self.frames += 1
        return [frame]

    def _split(self, data: bytes) -> list[bytes]:
        """Without line time (a bare pty, where the chunks' times are only when a thread got
        round to reading them): requests by their length, one after the other."""
        self._buf += data
        out: list[bytes] = []
        while (need := request_length(bytes(self._buf))) is not None:
            if need < 0:
                self._drop("unknown function code")
                break
            if len(self._buf) < need:
                break
            frame = bytes(self._buf[:need])
            del self._buf[:need]
            out += self._take(frame)
        return out
