"""A TCP proxy between master and slave that cuts the link at the worst moments: in the middle
of a frame, after a step has reached the slave but before its acknowledgement is forwarded, and
in the middle of the acknowledgement; at link window 2 also (`LOOKAHEAD_MODES`) just after a
step has reached the slave behind one still unacknowledged, i.e. while it is queued there. A
step is a `Step` or a combined `Move` (both axes at once); with `only_combined` every cut falls
on a combined step (`CutStats.combined_cuts` counts them either way). Seeded, so a run can be
repeated."""

from __future__ import annotations

import asyncio
import contextlib
import random
import struct
from dataclasses import dataclass, field

from protocol.frame import CRC, HEADER, HEADER_SIZE
from protocol.messages import Move, MoveAck, Step, StepAck

CUT_MODES = ("mid_frame", "after_step", "mid_ack")
LOOKAHEAD_MODES = (*CUT_MODES, "while_queued")
STEP_TYPES = frozenset({Step.TYPE, Move.TYPE})
ACK_TYPES = frozenset({StepAck.TYPE, MoveAck.TYPE})


def split_frames(buffer: bytearray) -> list[bytes]:
    """Complete frames at the front of `buffer` (removed from it), by the header's length."""
    out: list[bytes] = []
    while len(buffer) >= HEADER_SIZE:
        try:
            length = HEADER.unpack_from(buffer)[7]
        except struct.error:
            break
        size = HEADER_SIZE + length + CRC.size
        if length > 1 << 20:  # not a frame of ours: pass the bytes through as they are
            out.append(bytes(buffer))
            buffer.clear()
            break
        if len(buffer) < size:
            break
        out.append(bytes(buffer[:size]))
        del buffer[:size]
    return out


def frame_type(frame: bytes) -> int:
    return frame[3] if len(frame) > 3 else -1


@dataclass
class CutStats:
    connections: int = 0
    cuts: dict[str, int] = field(default_factory=dict)
    steps_forwarded: int = 0
    acks_forwarded: int = 0
    combined_cuts: int = 0  # cuts that fell on a combined step (in it, or in its ack)

    @property
    def total_cuts(self) -> int:
        return sum(self.cuts.values())


class CuttingProxy:
    """Forwards 127.0.0.1:listen → 127.0.0.1:upstream. Each connection is cut once, after a
    random number (0..`max_steps_between`) of complete step round trips, in a random mode, until
    `max_cuts` cuts have been made; then it forwards faithfully."""

    def __init__(
        self,
        upstream_port: int,
        *,
        max_cuts: int,
        seed: int = 0,
        max_steps_between: int = 2,
        modes: tuple[str, ...] = CUT_MODES,
        only_combined: bool = False,
    ) -> None:
        self.upstream_port = upstream_port
        self.only_combined = only_combined
        self.max_cuts = max_cuts
        self.rng = random.Random(seed)
        self.max_steps_between = max_steps_between
        self.modes = modes
        self.stats = CutStats(cuts=dict.fromkeys(modes, 0))
        self._server: asyncio.Server | None = None

    async def start(self) -> int:
        self._server = await asyncio.start_server(self._handle, "127.0.0.1", 0)
        return int(self._server.sockets[0].getsockname()[1])

    async def close(self) -> None:
        if self._server is not None:
            self._server.close()
            with contextlib.suppress(Exception):
                await self._server.wait_closed()

    def _plan(self) -> tuple[str, int] | None:
        if self.stats.total_cuts >= self.max_cuts:
            return None
        return self.rng.choice(self.modes), self.rng.randint(0, self.max_steps_between)

    async def _handle(self, cr: asyncio.StreamReader, cw: asyncio.StreamWriter) -> None:
        self.stats.connections += 1
        try:
            sr, sw = await asyncio.open_connection("127.0.0.1", self.upstream_port)
        except OSError:
            cw.close()
            return
        plan = self._plan()
        cut = asyncio.Event()
        state = {"steps": 0, "acks": 0, "armed": False, "combined": False}  # (steps: forwarded)
        cuts_on = frozenset({Move.TYPE}) if self.only_combined else STEP_TYPES

        def do_cut(mode: str) -> None:
            if not cut.is_set():
                self.stats.cuts[mode] += 1
                self.stats.combined_cuts += bool(state["combined"])
                cut.set()
                for w in (cw, sw):
                    # abort: no FIN handshake, the peer sees a reset as after a pulled cable
                    with contextlib.suppress(Exception):
                        w.transport.abort()

        async def up() -> None:  # master → slave
            buf = bytearray()
            while not cut.is_set() and (data := await cr.read(65536)):
                buf += data
                for frame in split_frames(buf):
                    if plan is not None and frame_type(frame) in cuts_on and not state["armed"]:
                        mode, after = plan
                        if state["acks"] >= after:
                            state["combined"] = frame_type(frame) == Move.TYPE
                            if mode == "mid_frame":
                                sw.write(frame[: self.rng.randint(1, len(frame) - 1)])
                                await sw.drain()
                                do_cut(mode)
                                return
                            if mode == "while_queued":
                                if state["steps"] - state["acks"] >= 1:  # one is unacked
                                    sw.write(frame)
                                    await sw.drain()
                                    await asyncio.sleep(0.002)  # taken and queued there
                                    do_cut(mode)
                                    return
                            else:
                                state["armed"] = True  # cut on (or in) this step's ack
                    sw.write(frame)
                    if frame_type(frame) in STEP_TYPES:
                        state["steps"] += 1
                        self.stats.steps_forwarded += 1
                await sw.drain()
            with contextlib.suppress(Exception):
                sw.close()

        async def down() -> None:  # slave → master
            buf = bytearray()
            while not cut.is_set() and (data := await sr.read(65536)):
                buf += data
                for frame in split_frames(buf):
                    if frame_type(frame) in ACK_TYPES:
                        if state["armed"] and plan is not None:
                            mode = plan[0]
                            if mode == "mid_ack":
                                cw.write(frame[: self.rng.randint(1, len(frame) - 1)])
                                await cw.drain()
                            do_cut(mode)
                            return
                        state["acks"] += 1
                        self.stats.acks_forwarded += 1
                    cw.write(frame)
                await cw.drain()
            with contextlib.suppress(Exception):
                cw.close()

        await asyncio.gather(up(), down(), return_exceptions=True)
        for w in (cw, sw):
            with contextlib.suppress(Exception):
                w.close()
