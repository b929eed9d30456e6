"""What the link tests (tests/test_reconnect.py, tests/test_master_link.py) share: a TCP proxy on
127.0.0.1 that can cut the connection at a StepAck (the tests' proxies differ only in when and
how they cut), and a master that makes one logged stroke."""

from __future__ import annotations

import asyncio
from pathlib import Path

from firmware_shims.daemon.clock import ScaledClock
from firmware_shims.motion.sim import ProfileMotionSource
from firmware_shims.world.profiles import UniformProfile
from master_daemon.app import MasterApp, build_master
from master_daemon.config import MasterConfig
from protocol import FrameDecoder
from protocol.messages import MoveAck, StepAck
from protocol.steplog import StepLogWriter


def stroke_master(cfg: MasterConfig, stroke_mm: float, log_path: Path) -> MasterApp:
    """A master (at `cfg.time_scale`) whose operator makes one `stroke_mm` stroke at 10 mm/s,
    logging its steps to `log_path`."""
    clock = ScaledClock(cfg.time_scale)
    return build_master(
        cfg,
        motion=ProfileMotionSource(UniformProfile(stroke_mm, 10.0), clock),
        clock=clock,
        step_log=StepLogWriter(log_path),
    )


class AckProxy:
    """Forwards TCP both ways and counts the chunks from the slave that carry a StepAck (`acks`);
    at each it asks `cut_at_ack` whether to cut the connection there (counted in `cuts`).
    `upstream_port` may be changed between connections (a restarted slave)."""

    def __init__(self, upstream_port: int) -> None:
        self.upstream_port = upstream_port
        self.acks = 0
        self.cuts = 0

    async def start(self) -> int:
        self.server = await asyncio.start_server(self._handle, "127.0.0.1", 0)
        return self.server.sockets[0].getsockname()[1]

    async def close(self) -> None:
        self.server.close()
        await self.server.wait_closed()

    def admit(self) -> bool:
        """Whether to forward a new connection (False: it is closed at once)."""
        return True

    async def cut_at_ack(self, data: bytes, client: asyncio.StreamWriter) -> bool:
        """Whether to cut at this chunk, which carries the `acks`-th StepAck; True: `data` is
        not forwarded (write what of it should reach the master to `client` first)."""
        return False

    async def _handle(self, cr: asyncio.StreamReader, cw: asyncio.StreamWriter) -> None:
        if not self.admit():
            cw.close()
            return
        try:
            sr, sw = await asyncio.open_connection("127.0.0.1", self.upstream_port)
        except OSError:
            cw.close()
            return

        async def up() -> None:
            while data := await cr.read(65536):
                sw.write(data)
            sw.close()

        async def down() -> None:
            dec = FrameDecoder()
            while data := await sr.read(65536):
                dec.feed(data)
                if any(isinstance(f.message, StepAck | MoveAck) for f in dec.frames()):
                    self.acks += 1
                    if await self.cut_at_ack(data, cw):
                        self.cuts += 1
                        cw.close()
                        sw.close()
                        return
                cw.write(data)
            cw.close()

        await asyncio.gather(up(), down(), return_exceptions=True)
