"""`rcs certs DIR`: the private CA and the certificates of a robot, as `ros2 security
create_keystore` makes a keystore: the CA, the slave's server certificate (named `--slave-name`,
what the master's `[link.tls] peer_name` checks) and one client certificate for each role the
slave tells apart by the subject's OU — master (drives), monitor (reads status), admin (reset,
home, zero) — each carrying `--peer-name` (the slave's `[link.tls] peer_name`). Keys are
written 0600, never overwritten; `--force` replaces an existing set."""

from __future__ import annotations

import argparse
import datetime
import ipaddress
import os
import sys
from pathlib import Path

from firmware_shims.daemon.tls import CERT_ROLES

FILES = ("ca", "slave", *CERT_ROLES)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "certs",
        help="make the private CA and the slave's and the three roles' certificates",
        description=__doc__,
    )
    p.add_argument("dir", metavar="DIR", help="where to write them (e.g. /etc/rcs/tls)")
    p.add_argument("--slave-name", default="rcs-slave", help="the slave certificate's name")
    p.add_argument(
        "--slave-ip",
        action="append",
        default=[],
        help="also name the slave by this IP address (repeatable)",
    )
    p.add_argument("--peer-name", default="rcs-master", help="the name every role carries")
    p.add_argument("--days", type=int, default=825, help="validity of the certificates")
    p.add_argument("--force", action="store_true", help="replace an existing set")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    out = Path(args.dir)
    if not 1 <= args.days <= 3650:
        print("rcs certs: --days must be 1 to 3650", file=sys.stderr)
        return 2
    try:
        ips = [ipaddress.ip_address(a) for a in args.slave_ip]
    except ValueError as exc:
        print(f"rcs certs: --slave-ip: {exc}", file=sys.stderr)
        return 2
    existing = [f"{n}.pem" for n in FILES if (out / f"{n}.pem").exists()]
    if existing and not args.force:
        print(
            f"rcs certs: {out} already holds {', '.join(existing)}: give --force to replace "
            "them (every peer then needs the new CA)",
            file=sys.stderr,
        )
        return 1
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        print(f"rcs certs: cannot make {out}: {exc.strerror}", file=sys.stderr)
        return 1
    now = datetime.datetime.now(datetime.UTC)
    until = now + datetime.timedelta(days=args.days)

    def name(cn: str, ou: str | None = None) -> x509.Name:
        attrs = [x509.NameAttribute(NameOID.ORGANIZATION_NAME, "rcs")]
        if ou:
            attrs.append(x509.NameAttribute(NameOID.ORGANIZATIONAL_UNIT_NAME, ou))
        attrs.append(x509.NameAttribute(NameOID.COMMON_NAME, cn))
        return x509.Name(attrs)

    def write(stem: str, key: ec.EllipticCurvePrivateKey, cert: x509.Certificate) -> None:
        key_path = out / f"{stem}.key"
        fd = os.open(key_path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "wb") as f:
            f.write(
                key.private_bytes(
                    serialization.Encoding.PEM,
                    serialization.PrivateFormat.PKCS8,
                    serialization.NoEncryption(),
                )
            )
        os.chmod(key_path, 0o600)
        (out / f"{stem}.pem").write_bytes(cert.public_bytes(serialization.Encoding.PEM))

    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_name = name("rcs private CA")
    ca = (
        x509.CertificateBuilder()
        .subject_name(ca_name)
        .issuer_name(ca_name)
        .public_key(ca_key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now)
        .not_valid_after(until)
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(
            x509.KeyUsage(
                digital_signature=True,
                key_cert_sign=True,
                crl_sign=True,
                content_commitment=False,
                key_encipherment=False,
                data_encipherment=False,
                key_agreement=False,
                encipher_only=False,
                decipher_only=False,
            ),
            critical=True,
        )
        .sign(ca_key, hashes.SHA256())
    )
    write("ca", ca_key, ca)

    def leaf(
        stem: str, cn: str, ou: str | None, sans: list[x509.GeneralName], server: bool
    ) -> None:
        key = ec.generate_private_key(ec.SECP256R1())
        usage = ExtendedKeyUsageOID.SERVER_AUTH if server else ExtendedKeyUsageOID.CLIENT_AUTH
        cert = (
            x509.CertificateBuilder()
            .subject_name(name(cn, ou))
            .issuer_name(ca_name)
            .public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(now)
            .not_valid_after(until)
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.SubjectAlternativeName(sans), critical=False)
            .add_extension(x509.ExtendedKeyUsage([usage]), critical=False)
            .sign(ca_key, hashes.SHA256())
        )
        write(stem, key, cert)

    slave_sans: list[x509.GeneralName] = [x509.DNSName(args.slave_name)]
    slave_sans += [x509.IPAddress(ip) for ip in ips]
    leaf("slave", args.slave_name, None, slave_sans, server=True)
    for role in CERT_ROLES:
        leaf(role, args.peer_name, role, [x509.DNSName(args.peer_name)], server=False)
    print(f"rcs certs: in {out}: ca.pem (+ ca.key: keep it off the robot)")
    print(f"  slave.pem/.key   name {args.slave_name} (the master's [link.tls] peer_name)")
    for role in CERT_ROLES:
        print(f"  {role + '.pem/.key':<16} OU={role}, name {args.peer_name}")
    print(f"valid until {until:%Y-%m-%d}; keys are 0600: chown them to the daemon's user")
    return 0
