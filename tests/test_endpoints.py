"""The listening plumbing both daemons' servers share (`firmware_shims/daemon/endpoints.py`):
plaintext only on a socket really bound to loopback, the admin socket's file mode and its
failures in one line, the status token bucket and packing a report into one Status frame."""

from __future__ import annotations

import asyncio
import json
import os
import socket
import stat
from pathlib import Path

import pytest

from firmware_shims.daemon.endpoints import (
    EXTRA_JSON_MAX,
    PlaintextRefused,
    TokenBucket,
    fit_json,
    listen_tcp,
    listen_unix,
    remove_unix_socket,
)

pytestmark = pytest.mark.timeout(30)


async def _nothing(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
    writer.close()


async def test_plaintext_is_served_only_where_the_socket_is_bound_to_loopback() -> None:
    server = await listen_tcp(
        _nothing, "127.0.0.1", 0, ssl_context=None, handshake_timeout_s=1.0, setting="status"
    )
    server.close()
    with pytest.raises(PlaintextRefused) as info:
        await listen_tcp(
            _nothing, "0.0.0.0", 0, ssl_context=None, handshake_timeout_s=1.0, setting="status"
        )
    assert "\n" not in str(info.value) and "status.host" in str(info.value)


async def test_the_admin_socket_replaces_a_stale_one_and_keeps_its_mode(tmp_path: Path) -> None:
    path = tmp_path / "admin.sock"
    with socket.socket(socket.AF_UNIX) as stale:
        stale.bind(str(path))  # an earlier run's, never removed
    server = await listen_unix(_nothing, str(path), 0o600, setting="link.admin_socket")
    try:
        assert stat.S_IMODE(os.stat(path).st_mode) == 0o600
        await server.start_serving()
        reader, writer = await asyncio.open_unix_connection(str(path))
        assert await reader.read() == b""  # served: the handler closed it
        writer.close()
    finally:
        server.close()
        remove_unix_socket(str(path))
    assert not path.exists()
    remove_unix_socket(str(path))  # already gone: nothing to do


async def test_an_admin_socket_that_cannot_be_made_is_one_line(tmp_path: Path) -> None:
    where = tmp_path / "no such dir" / "admin.sock"
    with pytest.raises(OSError) as info:
        await listen_unix(_nothing, str(where), 0o660, setting="link.admin_socket")
    assert str(info.value) == f"link.admin_socket {where}: No such file or directory"


def test_the_token_bucket_allows_a_burst_then_the_rate_then_cuts_a_flood() -> None:
    bucket = TokenBucket(rate_hz=8.0, burst=3)
    t = 64.0  # times and rates exact in binary
    assert [bucket.take(t) for _ in range(4)] == [True, True, True, False]
    t += 0.125
    assert bucket.take(t) and not bucket.take(t)  # one earned in 0.125 s at 8/s
    for _ in range(3 * 4 - 1):  # refused in a row, short of four bursts past the budget
        assert not bucket.take(t)
    assert not bucket.flooding
    assert not bucket.take(t) and bucket.flooding
    assert bucket.cut_off().reason.name == "RATE_LIMITED"
    assert bucket.take(t + 1.0) and not bucket.flooding  # paid up: no longer flooding


def test_a_report_is_packed_into_one_frame_dropping_the_largest_sections_whole() -> None:
    extra = {"small": {"a": 1}, "big": "x" * 2000, "rows": [{"n": i} for i in range(400)]}
    data = json.loads(fit_json(extra))
    assert data["small"] == {"a": 1}
    assert data["big"] == data["rows"] == "omitted (too long for one Status frame)"
    trimmed = json.loads(fit_json({"small": {"a": 1}, "rows": extra["rows"]}, trim="rows"))
    assert trimmed["rows"][-1] == {"n": 399} and len(trimmed["rows"]) < 400  # oldest go first
    assert len(fit_json(extra, trim="rows")) <= EXTRA_JSON_MAX
    assert fit_json({"x": {"y": float("nan")}}, limit=5) == "{}"
    many = {f"section_{i}": {"value": i} for i in range(100)}  # even every note is too long
    assert fit_json(many, limit=200) == "{}"
