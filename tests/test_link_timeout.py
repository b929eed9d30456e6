"""One deadman: the slave advertises its link timeout in `HelloAck`, and the master starts a
session only when it is its own `link.link_timeout_s`. A mismatch, or a value no slave can be
configured with (a rogue slave), is refused before any step: the master says so in one line
naming both values and the setting, tells the slave why, and exits 1 without retrying."""

from __future__ import annotations

import asyncio
import json
from pathlib import Path

import pytest
from daemon_pair import ROOT
from strategies import answer_hello

from firmware_shims.daemon.config import LinkConfig
from master_daemon.app import run_master
from master_daemon.config import MasterConfig, ReconnectConfig
from master_daemon.status_server import StatusEndpointConfig
from protocol import FrameDecoder
from protocol.messages import U32_MAX, Error
from protocol.session import StepLedger
from protocol.timers import link_timeout_refusal
from tools.procs import daemon_env, start_master, start_slave, stopping, wait_until_up

pytestmark = pytest.mark.timeout(120)


def _not_json(text: str) -> list[str]:
    """The lines of a daemon's output that are not its JSON log: what a user reads."""
    out = []
    for line in text.splitlines():
        try:
            json.loads(line)
        except ValueError:
            out.append(line)
    return out


def test_a_slave_with_another_link_timeout_is_refused_in_one_line(tmp_path: Path) -> None:
    """Real daemons: a master at 0.5 s meets a slave at 0.8 s (refused, exit 1, one line, the
    slave told why and still serving); a master at 0.8 s then gets its session."""
    env = daemon_env(PYTHONPATH=str(ROOT))
    slave_sets = ["link.port=0", "link.plaintext=true", "link.link_timeout_s=0.8"]
    slave, port = start_slave(
        "slave", slave_sets, tmp_path / "slave.log", tmp_path / "port", env=env, cwd=ROOT
    )
    with stopping(slave):
        master_sets = [
            f"link.port={port}",
            "link.plaintext=true",
            "status.enabled=false",
            "reconnect.give_up_after_s=20",
        ]
        refused = start_master(
            "refused", [*master_sets, "link.link_timeout_s=0.5"], tmp_path / "m1.log", env=env
        )
        with stopping(refused):
            assert refused.wait(30) == 1
        lines = _not_json(refused.log_tail(100_000))
        assert lines == [
            f"rcs-master: refused the session with the slave at 127.0.0.1:{port}: the slave's "
            "link timeout is 0.8 s but this master's link.link_timeout_s is 0.5 s: set "
            "link.link_timeout_s to the same value in the master's and the slave's configuration"
        ]
        assert not any(e.get("event") == "connected" for e in refused.events())
        told = [e for e in slave.events() if e.get("event") == "peer_error"]
        assert told and told[0]["reason"] == "BAD_FIELD" and "0.5 s" in told[0]["detail"]
        assert slave.alive()

        agreed = start_master(
            "agreed", [*master_sets, "link.link_timeout_s=0.8"], tmp_path / "m2.log", env=env
        )
        with stopping(agreed):
            wait_until_up(
                agreed,
                lambda: any(e.get("event") == "connected" for e in agreed.events()),
                30.0,
                "the master at the slave's link timeout to connect",
            )


# 0xFFFFFFFF is what a negative timeout (-1 as a signed 32-bit int) is on the wire
@pytest.mark.parametrize("advertised_ms", [0, U32_MAX, 60_001, 10**9])
async def test_a_rogue_slave_advertising_an_absurd_timeout_is_refused(
    advertised_ms: int, capsys: pytest.CaptureFixture[str]
) -> None:
    """A real socket on 127.0.0.1 answering the master's Hello with an absurd link timeout:
    refused at once (no retry), one line naming the value, and the rogue is told why."""
    ledger = StepLedger()
    connections = 0
    told: list[Error] = []

    async def rogue(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        nonlocal connections
        connections += 1
        await answer_hello(reader, writer, ledger, link_timeout_ms=advertised_ms)
        decoder = FrameDecoder()
        while data := await reader.read(65536):
            decoder.feed(data)
            told.extend(f.message for f in decoder.frames() if isinstance(f.message, Error))
        writer.close()

    server = await asyncio.start_server(rogue, "127.0.0.1", 0)
    port = server.sockets[0].getsockname()[1]
    cfg = MasterConfig(
        link=LinkConfig(plaintext=True, port=port, link_timeout_s=0.5),
        reconnect=ReconnectConfig(initial_s=0.02, give_up_after_s=5.0),
        status=StatusEndpointConfig(enabled=False),
    )
    try:
        async with asyncio.timeout(30):
            code = await run_master(cfg)
        await asyncio.sleep(0.05)  # the rogue reads the Error
    finally:
        server.close()
    err = capsys.readouterr().err
    assert code == 1 and connections == 1 and "Traceback" not in err
    said = [line for line in err.splitlines() if line.startswith("rcs-master:")]  # not the log
    assert said == [
        f"rcs-master: refused the session with the slave at 127.0.0.1:{port}: the slave "
        f"advertises a link timeout of {advertised_ms} ms, which no slave can be configured "
        "with (1 ms to 60 s; this master's link.link_timeout_s is 0.5 s): is it our slave?"
    ]
    assert [e.reason.name for e in told] == ["BAD_FIELD"]


@pytest.mark.parametrize(
    ("advertised_ms", "configured_s", "refused"),
    [(500, 0.5, False), (60_000, 60.0, False), (1, 0.0004, False), (499, 0.5, True)],
)
def test_the_timeouts_agree_to_the_millisecond(
    advertised_ms: int, configured_s: float, refused: bool
) -> None:
    """The slave advertises its timeout rounded to whole ms (at least 1): that is equality."""
    assert bool(link_timeout_refusal(advertised_ms, configured_s)) is refused
