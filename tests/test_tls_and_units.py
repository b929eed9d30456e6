"""Mutual TLS on the link (trustme CA), the plaintext-off-loopback refusal, the monitor CLI
against a real slave process, and the systemd units checked offline."""

from __future__ import annotations

import asyncio
import json
import subprocess
import sys
from pathlib import Path

import pytest
import trustme
from conftest import require_tool
from test_slave_server import RawClient

from firmware_shims.daemon.config import LinkConfig, TlsConfig
from firmware_shims.daemon.tls import client_ssl_context, require_tls_off_loopback
from protocol.messages import AckStatus
from slave_daemon.app import SlaveApp
from slave_daemon.config import SlaveConfig
from tools.procs import start_slave

REPO = Path(__file__).resolve().parents[1]
RCS = str(Path(sys.executable).with_name("rcs"))


def _tls(tmp: Path, ca: trustme.CA, name: str, peer: str, role: str | None = None) -> TlsConfig:
    """A certificate for `name`; `role` goes in the subject's OU (what the slave reads)."""
    cert = ca.issue_cert(name, organization_unit_name=role) if role else ca.issue_cert(name)
    cert.private_key_and_cert_chain_pem.write_to_path(str(tmp / f"{name}.pem"))
    ca.cert_pem.write_to_path(str(tmp / "ca.pem"))
    return TlsConfig(
        cert_file=str(tmp / f"{name}.pem"),
        key_file=str(tmp / f"{name}.pem"),
        ca_file=str(tmp / "ca.pem"),
        peer_name=peer,
    )


async def _slave(tls: TlsConfig) -> SlaveApp:
    cfg = SlaveConfig(link=LinkConfig(port=0, tls=tls), time_scale=100.0)
    app = SlaveApp(cfg)
    await app.start()
    return app


async def _tls_hello(port: int, tls: TlsConfig) -> RawClient:
    """A raw client on a TLS connection to the slave (as rcs-master's peer) that has sent its
    Hello; the answer is the caller's to read."""
    c = RawClient()
    c.reader, c.writer = await asyncio.open_connection(
        "127.0.0.1", port, ssl=client_ssl_context(tls), server_hostname="rcs-slave"
    )
    c.writer.write(c.session.connect())
    return c


async def test_mutual_tls_link_carries_steps(tmp_path: Path) -> None:
    ca = trustme.CA()
    slave = await _slave(_tls(tmp_path, ca, "rcs-slave", peer="rcs-master"))
    master_tls = _tls(tmp_path, ca, "rcs-master", peer="rcs-slave", role="master")
    c = await _tls_hello(slave.server.port, master_tls)
    await c.frames()
    ack = await c.step(1.0, 16.0)
    assert ack.status is AckStatus.DONE
    c.close()
    await slave.close()


async def test_tls_refuses_a_stranger_and_a_wrong_name(tmp_path: Path) -> None:
    ca = trustme.CA()
    slave = await _slave(_tls(tmp_path, ca, "rcs-slave", peer="rcs-master"))
    port = slave.server.port
    # a certificate from another CA
    (tmp_path / "other").mkdir()
    other = _tls(tmp_path / "other", trustme.CA(), "rcs-master", peer="rcs-slave")
    ctx = client_ssl_context(other)
    ctx.load_verify_locations(str(tmp_path / "ca.pem"))  # it trusts the slave, not vice versa
    r, w = await asyncio.open_connection("127.0.0.1", port, ssl=ctx, server_hostname="rcs-slave")
    # TLS 1.3: the refusal shows as EOF (or a reset) on the first read, never as a HelloAck
    try:
        data = await asyncio.wait_for(r.read(100), 5)
    except (ConnectionError, OSError):
        data = b""
    assert data == b""
    w.close()
    # right CA, but the certificate names someone else: refused at the application level
    wrong = _tls(tmp_path, ca, "intruder", peer="rcs-slave", role="master")
    c = RawClient()
    c.reader, c.writer = await asyncio.open_connection(
        "127.0.0.1", port, ssl=client_ssl_context(wrong), server_hostname="rcs-slave"
    )
    c.writer.write(c.session.connect())
    (frame,) = await c.frames()
    assert frame.message.reason.name == "UNAUTHORISED"
    c.close()
    assert slave.server.stats.frames_rejected == 1
    await slave.close()


@pytest.mark.parametrize(
    ("cert_role", "claimed", "allowed"),
    [
        ("monitor", "MASTER", False),  # a monitor certificate cannot send steps
        (None, "MASTER", False),  # a certificate without a role is a monitor at most
        ("master", "MASTER", True),
        ("master", "ADMIN", False),  # clearing faults needs an admin certificate
        ("admin", "ADMIN", True),
    ],
)
async def test_the_certificate_decides_the_role(
    tmp_path: Path, cert_role: str | None, claimed: str, allowed: bool
) -> None:
    from protocol import encode_frame
    from protocol.messages import Hello, Role

    ca = trustme.CA()
    slave = await _slave(_tls(tmp_path, ca, "rcs-slave", peer="rcs-master"))
    tls = _tls(tmp_path, ca, "rcs-master", peer="rcs-slave", role=cert_role)
    c = RawClient()
    c.reader, c.writer = await asyncio.open_connection(
        "127.0.0.1", slave.server.port, ssl=client_ssl_context(tls), server_hostname="rcs-slave"
    )
    c.session.connect()
    c.writer.write(
        encode_frame(Hello(role=Role[claimed], software="test"), session_id=c.session.session_id)
    )
    frames = await c.frames()
    name = type(frames[0].message).__name__
    if allowed:
        assert name == "HelloAck"
    else:
        assert name == "Error" and frames[0].message.reason.name == "UNAUTHORISED"
    c.close()
    await slave.close()


def test_plaintext_is_refused_off_loopback_and_needs_saying_so_on_it() -> None:
    require_tls_off_loopback("127.0.0.1", None, plaintext=True)
    require_tls_off_loopback("localhost", None, plaintext=True)
    with pytest.raises(ValueError, match=r"link\.plaintext"):
        require_tls_off_loopback("127.0.0.1", None)  # loopback mode must be asked for
    with pytest.raises(ValueError, match=r"link\.plaintext"):
        SlaveApp(SlaveConfig())
    with pytest.raises(ValueError, match="mutual TLS"):
        require_tls_off_loopback("192.0.2.10", None)
    with pytest.raises(ValueError):
        SlaveApp(SlaveConfig(link=LinkConfig(host="0.0.0.0", plaintext=True)))


def test_rcs_status_reset_stop_against_a_slave_process(tmp_path: Path) -> None:
    ready = tmp_path / "port"
    admin = tmp_path / "slave.sock"
    sets = ["link.port=0", "link.plaintext=true", f'link.admin_socket="{admin}"']
    slave, port_n = start_slave("slave", sets, tmp_path / "slave.log", ready, timeout_s=20)
    port = str(port_n)
    try:
        out = subprocess.run(
            [RCS, "status", "--port", port, "--json"],
            capture_output=True,
            text=True,
            timeout=30,
            check=True,
        )
        status = json.loads(out.stdout)
        assert status["state"] == "ready" and status["translation_mm"] == 15.0
        assert "drives" in status["extra"]
        # clearing a fault needs the admin role: refused on plaintext TCP, by name ...
        out = subprocess.run(
            [RCS, "reset", "--port", port], capture_output=True, text=True, timeout=30
        )
        assert out.returncode == 1 and "admin" in out.stderr and "Traceback" not in out.stderr
        # ... and a monitor that claims it anyway is refused by the slave
        from protocol.messages import Reset, ResetAck, Role
        from tools.client import ClientError, monitor_call

        with pytest.raises(ClientError, match="UNAUTHORISED"):  # plaintext TCP: master at most
            asyncio.run(monitor_call("127.0.0.1", int(port), Reset(), ResetAck, role=Role.ADMIN))
        # ... and granted on the local admin socket (its file permissions are the credential)
        assert admin.stat().st_mode & 0o777 == 0o660
        out = subprocess.run(
            [RCS, "reset", "--socket", str(admin)], capture_output=True, text=True, timeout=30
        )
        assert out.returncode == 0 and "no fault latched" in out.stdout, out.stderr
        out = subprocess.run(
            [RCS, "stop", "--socket", str(admin)], capture_output=True, text=True, timeout=30
        )
        assert out.returncode == 0, out.stderr
    finally:
        assert slave.stop(timeout_s=10) == 0  # clean shutdown on SIGTERM
    out = subprocess.run(
        [RCS, "status", "--port", port], capture_output=True, text=True, timeout=30
    )
    assert out.returncode == 1 and "cannot reach the slave" in out.stderr


def test_bad_config_is_a_clear_startup_error(tmp_path: Path) -> None:
    bad = tmp_path / "slave.toml"
    bad.write_text("[translation]\nmin_mm = 200\nmax_mm = 100\n[link]\nprot = 1\n")
    out = subprocess.run(
        [sys.executable, "-m", "slave_daemon", "--config", str(bad)],
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert out.returncode == 2
    assert "translation" in out.stderr and "link.prot" in out.stderr


@pytest.mark.parametrize("unit", ["rcs-slave.service", "rcs-master.service"])
def test_systemd_units_verify_offline(tmp_path: Path, unit: str) -> None:
    analyze = require_tool("systemd-analyze", "systemd")
    text = (REPO / "systemd" / unit).read_text()
    bindir = str(Path(sys.executable).parent)
    (tmp_path / unit).write_text(text.replace("/opt/rcs/venv/bin", bindir))
    out = subprocess.run(
        [analyze, "verify", "--recursive-errors=no", str(tmp_path / unit)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 0, out.stderr
    assert "Unknown key" not in out.stderr and "Invalid" not in out.stderr, out.stderr
    sec = subprocess.run(
        [analyze, "security", "--offline=true", "--threshold=50", str(tmp_path / unit)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert sec.returncode == 0, sec.stdout[-2000:]
