"""`rcs certs DIR` makes a CA and certificates the link accepts: each role's certificate
completes mutual TLS with the slave's over loopback, names rcs-master and carries its role in
the OU; the slave's names rcs-slave (what the master checks); keys are 0600; an existing set is
never overwritten without --force."""

from __future__ import annotations

import asyncio
import contextlib
import io
import os
import ssl
import stat
from pathlib import Path

import pytest

from firmware_shims.daemon.config import TlsConfig
from firmware_shims.daemon.tls import (
    CERT_ROLES,
    client_ssl_context,
    peer_names,
    peer_role,
    server_ssl_context,
)
from tools.cli import main

pytestmark = pytest.mark.timeout(60)


class Out:
    def __init__(self, returncode: int, stderr: str) -> None:
        self.returncode, self.stderr = returncode, stderr


def certs(*args: str) -> Out:
    """`rcs certs ARGS` in this process (the command is a few key generations)."""
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        code = main(["certs", *args])
    return Out(code, err.getvalue())


def test_certs_make_a_ca_the_slave_and_three_roles_the_link_accepts(tmp_path: Path) -> None:
    out = certs(str(tmp_path / "tls"))
    assert out.returncode == 0, out.stderr
    d = tmp_path / "tls"
    for stem in ("ca", "slave", *CERT_ROLES):
        assert stat.S_IMODE(os.stat(d / f"{stem}.key").st_mode) == 0o600

    def tls(stem: str, peer: str) -> TlsConfig:
        return TlsConfig(
            cert_file=str(d / f"{stem}.pem"),
            key_file=str(d / f"{stem}.key"),
            ca_file=str(d / "ca.pem"),
            peer_name=peer,
        )

    seen: list[tuple[str | None, set[str]]] = []

    async def main() -> None:
        async def handle(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
            cert = writer.get_extra_info("peercert")
            seen.append((peer_role(cert), peer_names(cert)))
            writer.write(b"ok")
            await writer.drain()
            writer.close()

        server = await asyncio.start_server(
            handle, "127.0.0.1", 0, ssl=server_ssl_context(tls("slave", "rcs-master"))
        )
        port = server.sockets[0].getsockname()[1]
        async with server:
            for role in CERT_ROLES:
                ctx = client_ssl_context(tls(role, "rcs-slave"))
                reader, writer = await asyncio.open_connection(
                    "127.0.0.1", port, ssl=ctx, server_hostname="rcs-slave"
                )
                assert await reader.read(2) == b"ok"
                writer.close()
            with pytest.raises(ssl.SSLCertVerificationError):  # the slave is not "elsewhere"
                await asyncio.open_connection(
                    "127.0.0.1",
                    port,
                    ssl=client_ssl_context(tls("master", "x")),
                    server_hostname="elsewhere",
                )

    asyncio.run(main())
    assert [r for r, _ in seen] == list(CERT_ROLES)
    assert all("rcs-master" in names for _, names in seen)
    again = certs(str(d))
    assert again.returncode == 1 and "--force" in again.stderr and again.stderr.count("\n") == 1
    assert certs(str(d), "--force").returncode == 0
