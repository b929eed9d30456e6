"""The rotation's soft limits, max step and max speed in the HelloAck (tail fields): their
encoding beside the older tail (the window) both ways, a slave that predates them (its HelloAck
rebuilt without them by a proxy in front of a real slave), and `rcs jog rotation` refusing a
target past them before anything moves: just inside moves, just past is one line, nothing
moved; without them the slave's own check stops the jog at the last step inside."""

from __future__ import annotations

import asyncio
import contextlib
import threading
from collections.abc import Iterator
from typing import Any

import pytest
from processes import rcs

from protocol.codec import Layout
from protocol.errors import Reason, RemoteProtocolError
from protocol.frame import encode_frame
from protocol.messages import (
    MAX_ABS_DELTA_MU,
    MAX_ABS_POSITION_MU,
    MAX_ABS_VELOCITY_MU_S,
    HelloAck,
)
from slave_daemon.executor import AxisLimits
from slave_daemon.server.status import rotation_limit_fields
from tools.chaos.harness import Harness
from tools.chaos.scenarios import _slave_sets, status

pytestmark = pytest.mark.timeout(120)

BASE: dict[str, Any] = {
    "resumed": False,
    "last_executed_seq": 7,
    "translation_mm": 20.0,
    "translation_target_mm": 20.0,
    "rotation_deg": -3.5,
    "rotation_target_deg": -3.5,
    "translation_min_mm": 15.0,
    "translation_max_mm": 135.0,
    "max_step_mm": 10.0,
    "max_speed_mm_s": 50.0,
    "link_timeout_ms": 500,
    "model_id": "gru-0123456789ab",
}
ROTATION = {
    "rotation_min_deg": -3600.0,
    "rotation_max_deg": 100.0,
    "max_step_deg": 20.0,
    "max_speed_deg_s": 360.0,
}
ROTATION_FIELDS = tuple(ROTATION)


def one_line(text: str) -> bool:
    return text.count("\n") == 1 and "Traceback" not in text


def test_the_rotation_tail_follows_the_window_and_each_decodes_alone() -> None:
    plain = HelloAck(**BASE)
    # nothing beyond the defaults: the HelloAck's bytes as before any tail field existed
    old_layout = Layout.compile(
        tuple((n, c) for n, c in HelloAck.WIRE if not c.startswith("+")), {}
    )
    assert plain.encode_payload() == old_layout.pack(plain)
    with_window = HelloAck(**BASE, window=2)
    assert len(with_window.encode_payload()) == len(plain.encode_payload()) + 1
    # the rotation's limits at window 1: the window's byte goes too (the tail is a prefix)
    full = HelloAck(**BASE, **ROTATION)
    assert len(full.encode_payload()) == len(plain.encode_payload()) + 1 + 4 * 8
    for msg in (plain, with_window, full, HelloAck(**BASE, **ROTATION, window=2)):
        back = HelloAck.decode_payload(msg.encode_payload())
        assert back == msg
    # a slave that predates them (only the window, or no tail): the rotation's are unknown
    for msg in (plain, with_window):
        back = HelloAck.decode_payload(msg.encode_payload())
        assert isinstance(back, HelloAck) and back.rotation_limits() is None
        assert all(getattr(back, name) is None for name in ROTATION_FIELDS)
    assert full.rotation_limits() == (-3600.0, 100.0)


def test_a_tail_that_is_no_prefix_is_refused_and_an_old_peer_refuses_the_new_one() -> None:
    full = HelloAck(**BASE, **ROTATION).encode_payload()
    for cut in (1, 3, 7, 31):  # part of a field: no prefix of the tail
        with pytest.raises(RemoteProtocolError) as err:
            HelloAck.decode_payload(full[:-cut])
        assert err.value.reason is Reason.BAD_LENGTH
    # a master that knows only the window refuses the new tail, it never misreads it
    window_only = Layout.compile(
        tuple((n, c) for n, c in HelloAck.WIRE if n not in ROTATION_FIELDS), {"window": 1}
    )
    assert window_only.unpack(HelloAck(**BASE, window=2).encode_payload())["window"] == 2
    with pytest.raises(RemoteProtocolError) as err:
        window_only.unpack(full)
    assert err.value.reason is Reason.BAD_LENGTH
    # out of range or not a number (NaN is "not given" on the wire): BAD_FIELD / unknown
    bad = HelloAck.model_construct(**{**BASE, **ROTATION, "max_step_deg": 400.0, "window": 1})
    with pytest.raises(RemoteProtocolError) as err:
        HelloAck.decode_payload(bad.encode_payload())
    assert err.value.reason is Reason.BAD_FIELD and "max_step_deg" in err.value.detail
    nan = HelloAck.model_construct(**{**BASE, **ROTATION, "rotation_max_deg": float("nan")})
    back = HelloAck.decode_payload(nan.encode_payload())
    assert isinstance(back, HelloAck) and back.rotation_limits() is None
    assert back.rotation_min_deg == -3600.0


class OldSlaveProxy:
    """127.0.0.1 TCP in front of a real slave that rebuilds the slave's first frame, its
    HelloAck, without the rotation's tail fields: what a slave that predates them sends."""

    def __init__(self, upstream_port: int) -> None:
        self.upstream_port = upstream_port
        self.rebuilt = 0
        self._loop = asyncio.new_event_loop()
        self._ready = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self.port = 0

    def _run(self) -> None:
        asyncio.set_event_loop(self._loop)
        self._loop.run_until_complete(self._start())
        self._ready.set()
        self._loop.run_forever()

    async def _start(self) -> None:
        self._server = await asyncio.start_server(self._handle, "127.0.0.1", 0)
        self.port = self._server.sockets[0].getsockname()[1]

    async def _handle(self, cr: asyncio.StreamReader, cw: asyncio.StreamWriter) -> None:
        sr, sw = await asyncio.open_connection("127.0.0.1", self.upstream_port)

        async def pump(r: asyncio.StreamReader, w: asyncio.StreamWriter) -> None:
            with contextlib.suppress(OSError, asyncio.IncompleteReadError):
                while data := await r.read(65536):
                    w.write(data)
                    await w.drain()
            w.close()

        async def from_slave() -> None:
            with contextlib.suppress(OSError, asyncio.IncompleteReadError):
                head = await sr.readexactly(22)
                body = await sr.readexactly(int.from_bytes(head[18:22], "big") + 4)
                if head[3] == HelloAck.TYPE:
                    ack = HelloAck.decode_payload(body[:-4])
                    old = ack.model_copy(update=dict.fromkeys(ROTATION_FIELDS))
                    cw.write(
                        encode_frame(
                            old,
                            session_id=int.from_bytes(head[6:10], "big"),
                            seq=int.from_bytes(head[10:18], "big"),
                            flags=head[4],
                        )
                    )
                    self.rebuilt += 1
                else:
                    cw.write(head + body)
            await pump(sr, cw)

        await asyncio.gather(pump(cr, sw), from_slave())

    def __enter__(self) -> OldSlaveProxy:
        self._thread.start()
        assert self._ready.wait(10.0)
        return self

    def __exit__(self, *exc: object) -> None:
        self._loop.call_soon_threadsafe(self._loop.stop)
        self._thread.join(10.0)


@contextlib.contextmanager
def slave(tmp_path: Any) -> Iterator[int]:
    with Harness(tmp_path) as h:
        _, port = h.slave(
            _slave_sets("rotation.max_deg=100.0", "rotation.max_step_deg=20.0", time_scale=20.0)
        )
        yield port


def test_jog_rotation_refuses_a_target_past_the_soft_limit_before_moving(tmp_path: Any) -> None:
    with slave(tmp_path) as port:
        p = str(port)
        start = status(port)
        # just inside the upper limit (100°): it goes there, in the slave's max steps (20°):
        # none refused as too large
        distance = 99.6 - start["rotation_deg"]
        out = rcs("jog", "rotation", f"{distance:.4f}", "--speed-deg-s", "120", "--port", p)
        assert out.returncode == 0, out.stderr
        there = status(port)
        assert there["rotation_deg"] == pytest.approx(99.6, abs=0.5)
        assert there["steps_rejected"] == start["steps_rejected"]
        assert there["steps_done"] - start["steps_done"] >= distance / 20.0
        # just past it: one line, nothing sent to the slave, nothing moved
        past = 100.05 - there["rotation_deg"]
        out = rcs("jog", "rotation", f"{past:.4f}", "--port", p)
        assert out.returncode == 1 and one_line(out.stderr), out.stderr
        assert "is outside the soft limits [-3600, 100] deg; nothing moved" in out.stderr
        after = status(port)
        assert after["rotation_deg"] == there["rotation_deg"]
        assert (after["steps_done"], after["steps_rejected"]) == (
            there["steps_done"],
            there["steps_rejected"],
        )
        # the lower limit alike, from the other side
        out = rcs("jog", "rotation", f"{-3600.2 - there['rotation_deg']:.4f}", "--port", p)
        assert out.returncode == 1 and "[-3600, 100] deg; nothing moved" in out.stderr
        assert status(port)["steps_done"] == there["steps_done"]


def test_a_slave_without_the_rotation_tail_still_jogs_and_stops_at_its_limit(
    tmp_path: Any,
) -> None:
    """A slave that does not tell the rotation's limits: the jog works as before, the slave's
    check on each step stands (halving a step it finds too large, stopping at the last step
    inside the soft limit and saying where)."""
    with slave(tmp_path) as port, OldSlaveProxy(port) as proxy:
        p = str(proxy.port)
        start = status(port)
        out = rcs("jog", "rotation", f"{90.0 - start['rotation_deg']:.4f}", "--port", p)
        assert out.returncode == 0, out.stderr
        assert proxy.rebuilt == 1
        moved = status(port)
        assert moved["rotation_deg"] == pytest.approx(90.0, abs=0.5)
        assert moved["steps_rejected"] - start["steps_rejected"] == 2  # 45°, then 22.5°
        out = rcs("jog", "rotation", "15", "--port", p)  # to 105°: past 100° and its 1°
        assert proxy.rebuilt == 2
        assert out.returncode == 1 and one_line(out.stderr), out.stderr
        at = status(port)["rotation_deg"]
        if "nothing moved" not in out.stderr:  # a step inside it went before the refusal
            assert f"stopped at {at:.3f} deg" in out.stderr
        assert "OUT_OF_LIMITS" in out.stderr and "outside [-3600.0, 100.0]" in out.stderr
        assert at <= 100.0 + 1.0  # the limit and its tolerance


def test_a_slave_configured_past_the_wire_bounds_tells_the_bounds() -> None:
    """A rotation allowed steps or speeds no frame can carry (a step's delta is at most 360 on
    the wire) tells what the wire carries: its HelloAck still validates."""
    lim = AxisLimits(-1e6, 1e6, 720.0, 1.0, 20_000.0)
    told = rotation_limit_fields(lim)
    assert told == {
        "rotation_min_deg": -MAX_ABS_POSITION_MU,
        "rotation_max_deg": MAX_ABS_POSITION_MU,
        "max_step_deg": MAX_ABS_DELTA_MU,
        "max_speed_deg_s": MAX_ABS_VELOCITY_MU_S,
    }
    ack = HelloAck(**BASE, **told)
    assert HelloAck.decode_payload(ack.encode_payload()) == ack
