"""The master survives a broken link: a proxy between the daemons swallows an acknowledgement
and cuts the connection; the master reconnects with backoff, resends the outstanding step under
its own number, the slave replays the cached ack, and nothing moves twice or is lost."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest
from link_helpers import AckProxy, stroke_master
from strategies import answer_hello

from firmware_shims.daemon.clock import ScaledClock
from firmware_shims.daemon.config import LinkConfig
from firmware_shims.motion.sim import ProfileMotionSource
from firmware_shims.world.profiles import UniformProfile
from master_daemon.app import build_master
from master_daemon.config import MasterConfig, ReconnectConfig
from protocol import FrameDecoder
from protocol.steplog import read_steplog
from slave_daemon.app import SlaveApp
from slave_daemon.config import SlaveConfig

SCALE = 20.0


class AckEatingProxy(AckProxy):
    """Swallows the `eat`-th StepAck and then cuts the connection."""

    def __init__(self, upstream_port: int, eat: int) -> None:
        super().__init__(upstream_port)
        self.eat = eat

    async def cut_at_ack(self, data: bytes, client: asyncio.StreamWriter) -> bool:
        return self.acks == self.eat


@pytest.mark.parametrize("eat", [3, 10])
async def test_lost_ack_is_replayed_after_reconnect(tmp_path, eat: int) -> None:
    slave = SlaveApp(
        SlaveConfig(link=LinkConfig(plaintext=True, port=0, link_timeout_s=2.0), time_scale=SCALE)
    )
    port = await slave.start()
    proxy = AckEatingProxy(port, eat)
    proxy_port = await proxy.start()
    cfg = MasterConfig(
        link=LinkConfig(plaintext=True, port=proxy_port, link_timeout_s=2.0),
        reconnect=ReconnectConfig(initial_s=0.02, give_up_after_s=10.0),
        time_scale=SCALE,
        exit_when_done=True,
    )
    log_path = tmp_path / "steps.csv"
    master = stroke_master(cfg, 60.0, log_path)
    assert await asyncio.wait_for(master.run(), 60) == 0
    cols = read_steplog(log_path)
    assert proxy.cuts == 1 and master.link.stats.connects == 2
    assert master.link.stats.resent == 1 and master.link.stats.replays == 1
    assert slave.server.stats.steps_replayed == 1
    # executed exactly once each: the slave's count equals the master's, no jump in positions
    assert slave.executor.steps_done == 12 == cols["run"].size
    assert np.allclose(cols["slave_before_mm"][1:], cols["slave_after_mm"][:-1])
    assert cols["cmd_mm"].sum() == pytest.approx(60.0, abs=1e-3)
    assert list(cols["seq"]) == list(range(1, 13))
    await slave.close()


async def test_master_gives_up_after_the_configured_time() -> None:
    cfg = MasterConfig(
        link=LinkConfig(plaintext=True, port=1),
        reconnect=ReconnectConfig(initial_s=0.01, max_s=0.05, give_up_after_s=0.3),
    )
    clock = ScaledClock(1.0)
    master = build_master(cfg, motion=ProfileMotionSource(UniformProfile(10.0), clock), clock=clock)
    assert await asyncio.wait_for(master.run(), 10) == 1


async def test_master_answers_a_malformed_frame_with_error_and_reconnects() -> None:
    """A fake slave sends garbage after the handshake: the master replies Error(BAD_CRC),
    closes, and comes back with the same session (resumed) — nothing was executed twice."""
    from protocol import StepLedger, encode_frame
    from protocol.messages import Error

    ledger = StepLedger()
    seen: list = []
    connections = 0

    async def fake_slave(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        nonlocal connections
        connections += 1
        session = await answer_hello(reader, writer, ledger)
        if connections == 1:
            bad = bytearray(encode_frame(Error(reason=1), session_id=session.session_id))
            bad[-1] ^= 0xFF  # CRC broken
            writer.write(bytes(bad))
        while data := await reader.read(65536):
            for frame in _frames(data):
                seen.append((connections, type(frame.message).__name__, frame))
        writer.close()

    def _frames(data: bytes):
        dec = FrameDecoder()
        dec.feed(data)
        try:
            return dec.frames()
        except Exception:  # the test only looks at what parses
            return []

    server = await asyncio.start_server(fake_slave, "127.0.0.1", 0)
    port = server.sockets[0].getsockname()[1]
    cfg = MasterConfig(
        link=LinkConfig(plaintext=True, port=port, link_timeout_s=0.5),
        reconnect=ReconnectConfig(initial_s=0.02, give_up_after_s=5.0),
        time_scale=50.0,
    )
    clock = ScaledClock(50.0)
    master = build_master(cfg, motion=ProfileMotionSource(UniformProfile(0.0), clock), clock=clock)
    task = asyncio.create_task(master.run())
    for _ in range(200):
        if connections >= 2:
            break
        await asyncio.sleep(0.02)
    task.cancel()
    await asyncio.gather(task, return_exceptions=True)
    server.close()
    errors = [f.message for c, name, f in seen if c == 1 and name == "Error"]
    assert errors and errors[0].reason.name == "BAD_CRC"
    assert connections >= 2 and master.link.stats.errors == {"BAD_CRC": 1}
