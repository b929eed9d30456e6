"""TLS for the master–slave link: TCP is plaintext only on loopback, mutual TLS elsewhere. Only
the contexts and the peer checks live here; what the bytes mean is the sans-IO session's job."""

from __future__ import annotations

import ipaddress
import os
import socket
import ssl
from collections.abc import Iterable

from firmware_shims.daemon.config import TlsConfig


def is_loopback(host: str) -> bool:
    """A loopback address or `localhost`; never the empty host (it means every interface)."""
    if host == "localhost":
        return True
    try:
        addr = ipaddress.ip_address(host.split("%", 1)[0])
    except ValueError:
        return False
    if isinstance(addr, ipaddress.IPv6Address) and addr.ipv4_mapped is not None:
        addr = addr.ipv4_mapped
    return addr.is_loopback


def require_loopback_bound(what: str, sockets: Iterable[socket.socket]) -> None:
    """Plaintext listens only on loopback: checked on what each bound socket reports, not on
    the configured host (a name can resolve anywhere). Raises OSError naming the address."""
    for sock in sockets:
        address = str(sock.getsockname()[0])
        if not is_loopback(address):
            raise OSError(
                f"refusing plaintext: {what} is bound to {address or 'every interface'}, not "
                "loopback; use 127.0.0.1 or ::1, or configure [link.tls]"
            )


def _mutual_context(protocol: int, tls: TlsConfig) -> ssl.SSLContext:
    """Our certificate and key, the private CA that signs the peer, TLS 1.2 at least. A missing
    or unreadable file is named (the ssl module's errors do not say which file)."""
    ctx = ssl.SSLContext(protocol)
    ctx.minimum_version = ssl.TLSVersion.TLSv1_2
    for what, path in (
        ("cert_file", tls.cert_file),
        ("key_file", tls.key_file),
        ("ca_file", tls.ca_file),
    ):
        if not os.path.isfile(path):
            raise OSError(f"link.tls.{what}: no such file {path}")
    try:
        ctx.load_cert_chain(tls.cert_file, tls.key_file)
        ctx.load_verify_locations(tls.ca_file)
    except ssl.SSLError as exc:
        raise OSError(
            f"link.tls: cannot load {tls.cert_file} / {tls.key_file} / {tls.ca_file}: "
            f"{exc.reason or exc}"
        ) from exc
    return ctx


def server_ssl_context(tls: TlsConfig) -> ssl.SSLContext:
    ctx = _mutual_context(ssl.PROTOCOL_TLS_SERVER, tls)
    ctx.verify_mode = ssl.CERT_REQUIRED
    return ctx


def client_ssl_context(tls: TlsConfig) -> ssl.SSLContext:
    ctx = _mutual_context(ssl.PROTOCOL_TLS_CLIENT, tls)
    ctx.check_hostname = True  # the slave's certificate must name `peer_name`
    return ctx


def peer_names(cert: dict | None) -> set[str]:
    """DNS names and common names of a peer certificate (from `getpeercert()`)."""
    if not cert:
        return set()
    alt = cert.get("subjectAltName", ())
    names = {value for kind, value in alt if kind in ("DNS", "IP Address")}
    for rdn in cert.get("subject", ()):
        for key, value in rdn:
            if key == "commonName":
                names.add(value)
    return names


def require_tls_off_loopback(host: str, tls: TlsConfig | None, plaintext: bool = False) -> None:
    """Plaintext only on loopback, and only when the configuration says so (loopback mode)."""
    if tls is not None:
        return
    if not is_loopback(host):
        where = repr(host) + (" (every interface)" if host in ("", "0.0.0.0", "::") else "")
        raise ValueError(
            f"refusing plaintext on {where}: plaintext is for a loopback address only "
            "(127.0.0.1, ::1); configure [link.tls] (mutual TLS) off loopback"
        )
    if not plaintext:
        raise ValueError(
            "no [link.tls] configured: set link.plaintext = true for loopback mode (no "
            "authentication), or configure mutual TLS"
        )


#: the roles a certificate can carry, in its subject's organizational unit (OU)
CERT_ROLES = ("master", "monitor", "admin")


class AmbiguousRole(ValueError):
    """A certificate names more than one role: refused, whatever the order of its OUs."""


def peer_role(cert: dict | None) -> str | None:
    """The one role the peer's certificate names (a subject OU of master, monitor or admin;
    other OUs, e.g. a department, are ignored). None when it names none; `AmbiguousRole` when
    it names several, since a role must never depend on the order of the OUs."""
    if not cert:
        return None
    roles = sorted(
        {
            str(value).lower()
            for rdn in cert.get("subject", ())
            for key, value in rdn
            if key == "organizationalUnitName" and str(value).lower() in CERT_ROLES
        }
    )
    if len(roles) > 1:
        raise AmbiguousRole(
            f"certificate names several roles ({', '.join('OU=' + r for r in roles)}): issue "
            "it with exactly one role OU"
        )
    return roles[0] if roles else None
