"""Attacks on the link's safety, each over real sockets (loopback only): plaintext on a
wildcard address, a Step followed in the same write by a protocol violation, an action left
running, Stop and Status under full slots, idle observers, re-referencing a drive while a master
session may resume, certificates naming several roles, model uploads that try to escape the
store or would walk the carriage away."""

from __future__ import annotations

import asyncio
import base64
import hashlib
import io
import math
import time
from contextlib import redirect_stderr, redirect_stdout
from pathlib import Path

import numpy as np
import pytest
from test_model_store import cmd, make_admin, one_line, upload
from test_slave_server import RawClient, make_server, serving

from firmware_shims.daemon.config import TlsConfig
from firmware_shims.daemon.tls import (
    AmbiguousRole,
    is_loopback,
    peer_role,
    require_tls_off_loopback,
)
from master_daemon.status_server import StatusEndpointConfig, StatusServer
from protocol import MasterSession
from protocol.frame import encode_frame
from protocol.messages import (
    UPLOAD_CHUNK_BYTES,
    AckStatus,
    Axis,
    DriveAction,
    DriveCommand,
    DriveCommandAck,
    Error,
    Hello,
    HelloAck,
    ModelAction,
    ModelUpload,
    Reason,
    Role,
    Status,
    StatusRequest,
    Step,
    StepAck,
)
from slave_daemon.compensation import CompensationConfig, build_compensator
from slave_daemon.compensation.admin import validate_compensator
from slave_daemon.compensation.compensators import Predictor
from slave_daemon.server import SlaveServer
from tools.chaos.models import constant_model
from tools.cli import main as rcs_main


def pos(server: SlaveServer) -> float:
    return server.executor.axes[Axis.TRANSLATION].position_mu


def step(delta: float, target: float) -> Step:
    return Step(axis=Axis.TRANSLATION, delta_mu=delta, target_mu=target, master_v_mu_s=10.0)


# ---- plaintext only on loopback ------------------------------------------------------------
@pytest.mark.parametrize("host", ["", "0.0.0.0", "::"])
def test_plaintext_on_a_wildcard_host_is_refused_in_one_line(host: str) -> None:
    assert not is_loopback(host)
    with pytest.raises(ValueError) as info:
        require_tls_off_loopback(host, None, True)
    one_line(str(info.value), "every interface", "[link.tls]")
    assert is_loopback("127.0.0.1") and is_loopback("::1") and is_loopback("::ffff:127.0.0.1")


async def test_the_slave_checks_the_address_its_socket_is_bound_to() -> None:
    server, _ = await make_server()
    try:  # what the socket reports, not the configured string
        assert all(is_loopback(s.getsockname()[0]) for s in server._server.sockets)
    finally:
        await server.close()
    wild = SlaveServer(server.executor, host="0.0.0.0", port=0)  # never connected to
    with pytest.raises(OSError) as info:
        await wild.bind()
    one_line(str(info.value), "refusing plaintext", "0.0.0.0", "not loopback")
    assert wild._server is None


def test_rcs_slave_with_an_empty_host_and_plaintext_exits_naming_why() -> None:
    from slave_daemon.__main__ import main

    err = io.StringIO()
    with redirect_stderr(err):
        code = main(["--set", "link.plaintext=true", "--set", 'link.host=""'])
    assert code == 1
    (said,) = [ln for ln in err.getvalue().splitlines() if ln.startswith("rcs-slave:")]
    one_line(said, "refusing plaintext", "every interface")


async def test_the_master_status_endpoint_never_serves_plaintext_off_loopback() -> None:
    class Source:
        def status(self) -> Status:
            raise AssertionError("never asked")

    server = StatusServer(StatusEndpointConfig(host="0.0.0.0", port=0), Source())  # type: ignore[arg-type]
    await server.start()
    try:
        assert server.port is None and not server._servers  # refused, logged, not served
    finally:
        await server.close()


# ---- the decoder never loses an event ------------------------------------------------------
async def _master(port: int) -> tuple[RawClient, int]:
    client = RawClient(0x5150)
    ack = await client.connect(port)
    assert isinstance(ack, HelloAck)
    assert client.session.nonce is not None
    return client, client.session.nonce


async def _read_all(client: RawClient, timeout: float = 3.0) -> list:
    """Every frame until the slave closes the connection."""
    out: list = []
    with pytest.raises(ConnectionError):
        while True:
            out.extend(f.message for f in await client.frames(timeout))
    return out


async def _settled(server: SlaveServer, timeout_s: float = 5.0) -> None:
    t0 = time.monotonic()
    while server.ledger.running is not None and time.monotonic() - t0 < timeout_s:
        await asyncio.sleep(0.01)
    assert server.ledger.running is None, "an action was left running"


@pytest.mark.parametrize("violation", ["second_step", "garbage", "pipelined"])
async def test_a_step_and_a_violation_in_one_write_never_wedge_the_slave(violation: str) -> None:
    async with serving(make_server()) as (server, _):
        start = pos(server)
        if violation == "pipelined":  # Hello, Step, Step: all before the HelloAck
            client = RawClient(0x5150)
            client.reader, client.writer = await asyncio.open_connection("127.0.0.1", server.port)
            sid = 0x5150
            data = encode_frame(Hello(), session_id=sid)
            data += encode_frame(step(1.0, start + 1.0), session_id=sid, seq=1)
            data += encode_frame(step(1.0, start + 2.0), session_id=sid, seq=2)
            client.writer.write(data)
        else:
            client, nonce = await _master(server.port)
            data = encode_frame(step(1.0, start + 1.0), session_id=nonce, seq=1)
            if violation == "second_step":
                data += encode_frame(step(1.0, start + 2.0), session_id=nonce, seq=2)
            else:
                data += b"GARBAGE!"
            client.writer.write(data)
        messages = []
        reader = client.reader
        with pytest.raises((ConnectionError, asyncio.IncompleteReadError)):
            while True:
                chunk = await asyncio.wait_for(reader.read(65536), 3.0)
                if not chunk:
                    raise ConnectionError("closed")
                messages.append(chunk)
        assert any(b"\xca\x7e" in m for m in messages)  # the Error frame reached the peer
        await _settled(server)
        # the step before the violation was executed once, and its ack is kept for replay
        assert server.executor.steps_done == 1
        assert pos(server) == pytest.approx(start + 1.0, abs=0.05)
        assert server.ledger.last_executed_seq == 1
        resumed = RawClient(0x5150)
        resumed.session.next_seq = 1
        resumed.session.unacked.append((1, step(1.0, start + 1.0)))
        hello = await resumed.connect(server.port)
        assert isinstance(hello, HelloAck) and hello.resumed
        resumed.writer.write(resumed.session.resend_outstanding() or b"")
        (replay,) = [f.message for f in await resumed.frames()]
        assert isinstance(replay, StepAck) and replay.status is AckStatus.DONE
        assert server.executor.steps_done == 1  # answered from the ledger: nothing moved
        resumed.close()


async def test_a_step_behind_a_status_flood_is_failed_and_acknowledged_never_left_running() -> None:
    async with serving(make_server()) as (server, drive):
        start = pos(server)
        client, _ = await _master(server.port)
        flood = b"".join(client.session.send(StatusRequest()) for _ in range(120))
        client.writer.write(flood + client.session.send_action(step(1.0, start + 1.0)))
        got = await _read_all(client)
        acks = [m for m in got if isinstance(m, StepAck)]
        errors = [m for m in got if isinstance(m, Error)]
        assert len(acks) == 1 and acks[0].status is AckStatus.REJECTED  # explicitly failed
        assert errors and errors[-1].reason is Reason.RATE_LIMITED
        await _settled(server)
        assert server.stats.actions_abandoned == 1 and drive.moves == 0


async def test_the_watchdog_fails_an_action_nothing_executes() -> None:
    async with serving(make_server(link_timeout_s=0.2)) as (server, drive):
        server.ledger.begin(0x77)
        server.ledger.start(1, step(1.0, pos(server) + 1.0))  # started, then lost
        t0 = time.monotonic()
        while server.ledger.running is not None and time.monotonic() - t0 < 5.0:
            await asyncio.sleep(0.05)
        assert server.ledger.running is None and server.stats.watchdog_failed == 1
        cached = server.ledger.cached_ack(1)
        assert cached is not None and cached.status is AckStatus.REJECTED and drive.moves == 0


# ---- Stop always gets through --------------------------------------------------------------
async def _admin(path: str, session_id: int) -> RawClient:
    """An admin connection on the admin socket, admitted."""
    admin = RawClient(session_id)
    admin.session = MasterSession(session_id, role=Role.ADMIN)
    admin.reader, admin.writer = await asyncio.open_unix_connection(path)
    admin.writer.write(admin.session.connect())
    assert isinstance((await admin.frames())[0].message, HelloAck)
    return admin


def _rcs(*argv: str) -> tuple[int, str]:
    out, err = io.StringIO(), io.StringIO()
    with redirect_stdout(out), redirect_stderr(err):
        code = rcs_main(list(argv))
    return code, (out.getvalue() + err.getvalue()).strip()


async def test_stop_reset_and_status_answer_under_monitor_and_admin_floods() -> None:
    server, _ = await make_server()
    sock = str(server.admin_socket)
    holders = []
    try:
        for i in range(4):  # every TCP monitor slot
            mon = RawClient(0x100 + i)
            assert isinstance(await mon.connect(server.port, Role.MONITOR), HelloAck)
            holders.append(mon)
        for i in range(4):  # idle admins on the admin socket
            admin = await _admin(sock, 0x200 + i)
            holders.append(admin)
        for argv in (("stop", "--socket", sock), ("reset", "--socket", sock)):
            code, text = await asyncio.to_thread(_rcs, *argv)
            assert code == 0, text
        code, text = await asyncio.to_thread(_rcs, "status", "--socket", sock, "--json")
        assert code == 0 and '"state"' in text, text
        assert len(server.monitors) == 4  # the monitors were not disturbed
        extra = RawClient(0x300)  # a fifth TCP monitor is still refused
        refused = await extra.connect(server.port, Role.MONITOR)
        assert isinstance(refused, Error) and refused.reason is Reason.BUSY
        extra.close()
    finally:
        for h in holders:
            h.close()
        await server.close()


async def test_an_admin_past_every_slot_gets_stop_and_status_only() -> None:
    async with serving(make_server()) as (server, _):
        server.max_local = 0  # every admin-socket slot taken
        admin = await _admin(str(server.admin_socket), 0x400)
        assert isinstance(await admin.request(StatusRequest(), Status), Status)
        ack = await admin.request(
            DriveCommand(axis=Axis.TRANSLATION, action=DriveAction.ZERO), DriveCommandAck
        )
        assert not ack.ok and "slot" in ack.detail
        admin.close()


async def test_idle_admin_and_monitor_connections_time_out() -> None:
    async with serving(make_server()) as (server, _):
        server.admin_idle_s = server.monitor_idle_s = 0.3
        mon = RawClient(0x500)
        assert isinstance(await mon.connect(server.port, Role.MONITOR), HelloAck)
        admin = await _admin(str(server.admin_socket), 0x501)
        for conn in (mon, admin):
            assert await asyncio.wait_for(conn.reader.read(), 3.0) == b""  # closed
        assert server.stats.idle_closed == 2 and not server.monitors and not server.local


# ---- no re-referencing while a master session may resume ------------------------------------
async def test_zero_during_a_master_outage_is_refused_until_the_session_lapses() -> None:
    async with serving(make_server(link_timeout_s=0.4)) as (server, _):
        client, _ = await _master(server.port)
        await client.step(1.0, pos(server) + 1.0)
        client.writer.transport.abort()  # the link goes down; the session may resume
        while server.master is not None:
            await asyncio.sleep(0.005)
        zero = DriveCommand(axis=Axis.TRANSLATION, action=DriveAction.ZERO, position_mu=0.0)
        admin = await _admin(str(server.admin_socket), 0x600)
        ack = await admin.request(zero, DriveCommandAck)
        assert not ack.ok and "master session is live" in ack.detail, ack.detail
        admin.close()
        # `rcs zero` waits for the session to lapse, then asks again: only then does the
        # request reach the drive (the simulated one cannot zero, and says so)
        code, text = await asyncio.to_thread(
            _rcs, "zero", "translation", "--socket", str(server.admin_socket)
        )
        (said,) = [ln for ln in text.splitlines() if ln.startswith("rcs zero:")]
        assert code != 0 and "cannot be zeroed" in said, text
        left = server._master_left_at
        assert left is not None and time.monotonic() >= left + server.deadman.timeout_s


async def test_a_new_master_is_held_while_the_previous_session_may_resume() -> None:
    async with serving(make_server(link_timeout_s=0.4)) as (server, _):
        first, _ = await _master(server.port)
        first.close()
        while server.master is not None:
            await asyncio.sleep(0.005)
        left = server._master_left_at
        assert left is not None
        second = RawClient(0x9999)  # another session (a restarted master, rcs jog)
        assert isinstance(await second.connect(server.port), HelloAck)
        assert time.monotonic() >= left + server.deadman.timeout_s  # only once it lapsed
        assert server.stats.hellos_held >= 1
        second.close()


# ---- certificates ----------------------------------------------------------------------------
def _cert(*ous: str) -> dict:
    return {"subject": ((("commonName", "x"),), *((("organizationalUnitName", o),) for o in ous))}


def test_a_certificate_names_exactly_one_role_whatever_the_order() -> None:
    assert peer_role(_cert("Cardiology", "admin")) == "admin"
    assert peer_role(_cert("admin", "Cardiology")) == "admin"
    assert peer_role(_cert("master", "master")) == "master"
    assert peer_role(_cert("Cardiology")) is None
    for ous in (("monitor", "admin"), ("admin", "monitor"), ("master", "Cardiology", "admin")):
        with pytest.raises(AmbiguousRole) as info:
            peer_role(_cert(*ous))
        one_line(str(info.value), "several roles", "exactly one")


# ---- models checked before they move anything -------------------------------------------------
@pytest.mark.parametrize("bad_id", ["../escaped-model", "/tmp/rcs-abs-model", "gru-0123456789ab\n"])
def test_an_upload_id_that_is_a_path_is_refused_and_nothing_is_written(
    tmp_path: Path, bad_id: str
) -> None:
    admin, _ = make_admin(tmp_path / "store")
    data, _ = constant_model()
    before = {p for p in tmp_path.rglob("*")}
    sha = hashlib.sha256(data).hexdigest()
    ack = admin.upload(  # announce and first chunk alike are refused
        ModelUpload(offset=0, total_bytes=len(data), model_id=bad_id, sha256=sha, chunk_b64="")
    )
    assert not ack.ok
    one_line(ack.detail, "not a model id", "nothing written")
    chunk = base64.b64encode(data[:UPLOAD_CHUNK_BYTES]).decode()
    ack = admin.upload(
        ModelUpload(offset=0, total_bytes=len(data), model_id=bad_id, sha256=sha, chunk_b64=chunk)
    )
    assert not ack.ok and not ack.stored
    one_line(ack.detail, "not a model id", "nothing written")
    assert {p for p in tmp_path.rglob("*")} == before
    assert not Path(bad_id.strip() + ".onnx").exists()
    assert not (tmp_path / "escaped-model.onnx").exists()


def test_a_hostile_model_is_refused_on_upload_and_on_activation(tmp_path: Path) -> None:
    admin, runner = make_admin(tmp_path / "store")
    data, model_id = constant_model()
    active = runner.compensator.model_id
    ack = upload(admin, data, model_id)
    assert not ack.ok and not ack.stored
    one_line(ack.detail, model_id, "validation inputs", "refused")
    assert not admin.store.has(model_id)  # type: ignore[union-attr]
    admin.store.add(data, model_id, {})  # type: ignore[union-attr]  # planted, not uploaded
    got = cmd(admin, ModelAction.ACTIVATE, model_id)
    assert not got.ok and "validation inputs" in got.detail
    assert runner.compensator.model_id == active  # the running model kept running


class _NanPredictor(Predictor):
    model_id = "nan-test"

    def predict(self, ctx, u_mm: np.ndarray) -> np.ndarray:
        return np.where(np.asarray(u_mm) > 1.5, math.nan, u_mm)


def test_a_model_with_non_finite_outputs_is_refused_and_the_shipped_one_passes() -> None:
    comp = build_compensator(CompensationConfig())
    validate_compensator(comp, "shipped")
    comp.predictor = _NanPredictor()  # type: ignore[attr-defined]
    with pytest.raises(ValueError) as info:
        validate_compensator(comp, "nan-test")
    one_line(str(info.value), "non-finite", "validation inputs")


def _two_ou_cert(tmp: Path, ca: object, ous: tuple[str, ...]) -> TlsConfig:
    """A client certificate signed by `ca` (a trustme CA) whose subject has several OUs, in the
    given order (trustme itself issues one)."""
    import datetime

    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    key = ec.generate_private_key(ec.SECP256R1())
    name = x509.Name(
        [x509.NameAttribute(NameOID.COMMON_NAME, "rcs-master")]
        + [x509.NameAttribute(NameOID.ORGANIZATIONAL_UNIT_NAME, ou) for ou in ous]
    )
    now = datetime.datetime.now(datetime.UTC)
    ca_cert, ca_key = ca._certificate, ca._private_key  # type: ignore[attr-defined]
    cert = (
        x509.CertificateBuilder()
        .subject_name(name)
        .issuer_name(ca_cert.subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(hours=1))
        .not_valid_after(now + datetime.timedelta(hours=1))
        .add_extension(x509.SubjectAlternativeName([x509.DNSName("rcs-master")]), False)
        .sign(ca_key, hashes.SHA256())
    )
    pem = tmp / "two-ou.pem"
    pem.write_bytes(
        key.private_bytes(
            serialization.Encoding.PEM,
            serialization.PrivateFormat.PKCS8,
            serialization.NoEncryption(),
        )
        + cert.public_bytes(serialization.Encoding.PEM)
    )
    return TlsConfig(
        cert_file=str(pem), key_file=str(pem), ca_file=str(tmp / "ca.pem"), peer_name="rcs-slave"
    )


@pytest.mark.parametrize("ous", [("monitor", "admin"), ("admin", "monitor")])
async def test_a_certificate_naming_two_roles_is_refused_over_tls(
    tmp_path: Path, ous: tuple[str, ...]
) -> None:
    import trustme
    from test_tls_and_units import _slave, _tls, _tls_hello

    ca = trustme.CA()
    slave = await _slave(_tls(tmp_path, ca, "rcs-slave", peer="rcs-master"))
    try:
        tls = _two_ou_cert(tmp_path, ca, ous)
        c = await _tls_hello(slave.server.port, tls)
        (frame,) = await c.frames()
        assert isinstance(frame.message, Error) and frame.message.reason is Reason.UNAUTHORISED
        one_line(frame.message.detail, "several roles", "OU=admin", "OU=monitor")
        c.close()
    finally:
        await slave.close()
