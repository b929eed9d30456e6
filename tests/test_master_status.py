"""The master daemon's status endpoint, in real processes: `rcs status --master` shows the
handle's encoder counts, clutch, ADC channels and the link, and they change while a stroke
runs; the endpoint admits monitors only and refuses anything but Hello, Heartbeat and
StatusRequest (`FORBIDDEN`) while the master keeps working."""

from __future__ import annotations

import json
import socket
from collections.abc import Iterator
from pathlib import Path

import pytest
from daemon_pair import (
    SLOW_STROKE,
    Pair,
    daemon_pair,
    free_port,
    master_status,
    rcs,
    wait_for,
)

from firmware_shims.daemon.endpoints import EXTRA_JSON_MAX, fit_json
from protocol.frame import Frame, FrameDecoder, encode_frame
from protocol.messages import Axis, Error, HelloAck, Role, Step
from protocol.session import ClientSession

pytestmark = pytest.mark.timeout(240)


@pytest.fixture(scope="module")
def pair(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Pair]:
    with daemon_pair(tmp_path_factory.mktemp("pair")) as p:
        yield p


def _frames(sock: socket.socket, decoder: FrameDecoder, want: int = 1) -> list[Frame]:
    out: list[Frame] = []
    while len(out) < want:
        data = sock.recv(65536)
        if not data:
            break
        decoder.feed(data)
        while (frame := decoder.next_frame()) is not None:
            out.append(frame)
    return out


def _hello(sock: socket.socket, role: Role) -> tuple[ClientSession, FrameDecoder, object]:
    session = ClientSession(0x1234, role=role, software="test")
    sock.sendall(session.connect())
    decoder = FrameDecoder()
    return session, decoder, _frames(sock, decoder)[0].message


def test_counts_clutch_and_link_are_shown_and_change_while_a_stroke_runs(pair: Pair) -> None:
    first = master_status(pair)
    handle, knob, link = first["extra"]["handle"], first["extra"]["knob"], first["extra"]["link"]
    for key in (
        "translation_counts",
        "rotation_counts",
        "encoder_errors",
        "battery_v",
        "lever_v",
        "lever",
        "clutch_pressed",
    ):
        assert key in handle, (key, handle)
    assert isinstance(knob["clutch_engaged"], bool)
    assert link["connected"] is True and link["session"].startswith("0x")
    assert "heartbeat_rtt_ms" in link and "outages" in link
    assert 6.0 < handle["battery_v"] < 14.0 and handle["lever"] == "closed"

    def moved() -> dict | None:
        now = master_status(pair)
        counts = now["extra"]["handle"]["translation_counts"]
        return now if counts != handle["translation_counts"] and now["extra"]["steps"] else None

    later = wait_for("the encoder counts to change and steps to appear", moved)
    assert later["steps_done"] >= 1 and later["extra"]["teleop"]["steps_sent"] >= 1
    row = later["extra"]["steps"][-1]
    assert row["status"] == "DONE" and row["rtt_ms"] > 0 and row["err_mm"] is not None
    assert later["extra"]["link"]["heartbeat_rtt_ms"] is not None


def test_human_text_names_the_counts(pair: Pair) -> None:
    out = rcs("status", "--master", "--port", str(pair.master_port))
    assert out.returncode == 0, out.stderr
    assert out.stdout.startswith("state        connected   connected to the slave: yes")
    assert "encoders     translation " in out.stdout and " counts" in out.stdout
    for raw in ("True", "False", "None", "{", "}"):
        assert raw not in out.stdout, (raw, out.stdout)


def test_a_step_from_a_monitor_is_forbidden_and_the_master_goes_on(pair: Pair) -> None:
    with socket.create_connection(("127.0.0.1", pair.master_port), timeout=10) as sock:
        _, decoder, ack = _hello(sock, Role.MONITOR)
        assert isinstance(ack, HelloAck) and ack.session_nonce != 0
        step = Step(axis=Axis.TRANSLATION, delta_mu=1.0, target_mu=1.0)
        sock.sendall(encode_frame(step, session_id=ack.session_nonce, seq=1))
        reply = _frames(sock, decoder)
        assert reply and isinstance(reply[0].message, Error), reply
        assert reply[0].message.reason.name == "FORBIDDEN", reply[0].message
        assert sock.recv(65536) == b""  # and the connection is closed
    before = master_status(pair)["steps_done"]
    assert pair.master.poll() is None
    wait_for("the master to go on stepping", lambda: master_status(pair)["steps_done"] > before)


@pytest.mark.parametrize("role", [Role.MASTER, Role.ADMIN])
def test_only_monitors_are_admitted(pair: Pair, role: Role) -> None:
    with socket.create_connection(("127.0.0.1", pair.master_port), timeout=10) as sock:
        _, _, reply = _hello(sock, role)
    assert isinstance(reply, Error) and reply.reason.name == "UNAUTHORISED", reply
    assert pair.master.poll() is None


def test_an_unreachable_master_is_one_line() -> None:
    out = rcs("status", "--master", "--port", str(free_port()))
    assert out.returncode == 1 and out.stdout == ""
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("rcs status: cannot reach the master at")


def test_the_unix_socket_answers(tmp_path: Path) -> None:
    sock = tmp_path / "master.sock"
    with daemon_pair(tmp_path, [*SLOW_STROKE, f'status.socket="{sock}"']) as p:
        out = rcs("status", "--master", "--socket", str(sock), "--json")
        assert out.returncode == 0, out.stderr
        assert json.loads(out.stdout)["extra"]["link"]["connected"] is True
        assert p.master.poll() is None
        p.master.terminate()
        assert p.master.wait(15) == 0
    assert not sock.exists()  # removed at shutdown


def test_extra_json_always_fits_one_frame() -> None:
    rows = [{"seq": i, "cmd_mm": 1.23456, "err_mm": 0.001, "rtt_ms": 12.5} for i in range(40)]
    extra = {"handle": {"x" * 10: "y" * 900}, "steps": rows, "link": {"a": 1}}
    text = fit_json(extra, trim="steps")
    assert len(text) <= EXTRA_JSON_MAX
    data = json.loads(text)
    assert data["link"] == {"a": 1} and 1 <= len(data["steps"]) < 40
