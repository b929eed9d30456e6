"""Loopback step round trip excluding simulated motion: master send → slave ack received, with
the real slave daemon in its own process on 127.0.0.1 (target p99 <= 2 ms)."""

from __future__ import annotations

import argparse
import asyncio
import tempfile
import time
from pathlib import Path

from protocol import MasterSession
from protocol.messages import AckStatus, Axis, Step, StepAck
from tools.bench import BenchResult, percentiles
from tools.procs import start_slave, stopping

NAME = "roundtrip"
DESCRIPTION = "step round trip over TCP to the slave daemon process, motion time excluded"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("-n", type=int, default=2000, help="steps")
    parser.add_argument("--drive", default="sim", help="slave drive backend (sim, azd_kd_sim)")


async def _client(port: int, n: int) -> tuple[list[float], list[float]]:
    reader, writer = await asyncio.open_connection("127.0.0.1", port)
    session = MasterSession(0xBE7C)
    writer.write(session.connect())
    while not session.receive_data(await reader.read(65536)):
        pass
    ack_ready = session.hello_ack
    assert ack_ready is not None
    pos = ack_ready.translation_target_mm
    rtt, overhead = [], []
    for i in range(n):
        delta = 1.0 if i % 2 == 0 else -1.0  # back and forth inside the stroke
        pos += delta
        data = session.send_action(
            Step(axis=Axis.TRANSLATION, delta_mu=delta, target_mu=pos, master_v_mu_s=10.0)
        )
        t0 = time.perf_counter()
        writer.write(data)
        ack = None
        while ack is None:
            for frame in session.receive_data(await reader.read(65536)):
                if isinstance(frame.message, StepAck):
                    ack = frame.message
        dt_ms = (time.perf_counter() - t0) * 1e3
        if ack.status is not AckStatus.DONE:
            raise RuntimeError(f"step {i} not done: {ack.reason.name} {ack.detail}")
        rtt.append(dt_ms)
        overhead.append(dt_ms - ack.move_ms)
    writer.close()
    return rtt, overhead


def run(args: argparse.Namespace) -> BenchResult:
    sets = [
        "link.port=0",
        "link.plaintext=true",
        "time_scale=1000",
        "log_level=warning",
        f"drive.backend={args.drive}",
        "link.link_timeout_s=5.0",
    ]
    with tempfile.TemporaryDirectory() as tmp:
        slave, port = start_slave("slave", sets, Path(tmp) / "slave.log", Path(tmp) / "port")
        with stopping(slave):
            rtt, overhead = asyncio.run(_client(port, args.n))
    r, o = percentiles(rtt), percentiles(overhead)
    rows = [
        {"measure": "round trip (ms)", **{k: v for k, v in r.items() if k != "n"}},
        {"measure": "excluding motion (ms)", **{k: v for k, v in o.items() if k != "n"}},
    ]
    return BenchResult(
        NAME,
        rows,
        {"steps": args.n, "drive": args.drive, "rtt_ms": r, "overhead_ms": o, "target_p99_ms": 2.0},
        notes=["motion time = the slave's wall time inside drive.move_absolute"],
    ).with_target("round trip excluding motion p99", o["p99"], 2.0, unit=" ms")
