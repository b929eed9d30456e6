"""Where the commands find a daemon, and the options that say it (the same on every command
that talks to one): command-line options first, then the configuration file (`--config`, else
/etc/rcs/master.toml, else /etc/rcs/slave.toml when present), then the defaults (slave
127.0.0.1:5710, master 127.0.0.1:5711). A master's file names both: `[link]` the slave,
`[status]` itself; TLS comes from `[link.tls]`."""

from __future__ import annotations

import argparse
import dataclasses

from pydantic import BaseModel, ConfigDict

from firmware_shims.daemon.config import ConfigError, LinkConfig, default_config_path, load_config
from firmware_shims.daemon.tls import client_ssl_context
from master_daemon.status_server import StatusEndpointConfig
from tools.client.connection import ClientError, Target

CONFIG_HELP = (
    "a daemon's TOML file: [link] names the slave (host, port, tls), a master's [status] "
    "itself (default: /etc/rcs/master.toml, else /etc/rcs/slave.toml, when present)"
)


def add_target_options(p: argparse.ArgumentParser, daemon: str = "slave", prefix: str = "") -> None:
    """`--host`, `--port`, `--socket` naming `daemon` (with `prefix`, e.g. `--slave-host`, for a
    command that talks to two); `--config` once per parser."""
    section = "[link]" if daemon == "slave" else "[status]"
    port = 5710 if daemon == "slave" else 5711
    p.add_argument(
        f"--{prefix}host",
        default=None,
        help=f"the {daemon}'s address (default: {section} of the configuration, else 127.0.0.1)",
    )
    p.add_argument(
        f"--{prefix}port",
        type=int,
        default=None,
        help=f"the {daemon}'s TCP port (default: {section} of the configuration, else {port})",
    )
    if daemon == "slave":
        p.add_argument(
            "--socket",
            default=None,
            metavar="PATH",
            help="the slave's local admin socket (default: link.admin_socket of the "
            "configuration, when no address is given); the admin role needs it, or an admin "
            "certificate",
        )
    if not any("--config" in a.option_strings for a in p._actions):
        p.add_argument("--config", default=None, help=CONFIG_HELP)


def args_target(
    args: argparse.Namespace, daemon: str = "slave", prefix: str = "", *, timeout_s: float = 10.0
) -> Target:
    """The `Target` that `add_target_options`' arguments name (`timeout_s` for connecting
    and each answer)."""
    key = prefix.replace("-", "_")
    host, port = getattr(args, key + "host"), getattr(args, key + "port")
    # `--socket` names the slave, or (`rcs status --master`) the one daemon a command asks
    socket = getattr(args, "socket", None) if daemon == "slave" or not prefix else None
    find = slave_target if daemon == "slave" else master_target
    return dataclasses.replace(find(args.config, host, port, socket), timeout_s=timeout_s)


class _Endpoints(BaseModel):
    """Any daemon configuration file: only its [link] and [status] sections matter here."""

    model_config = ConfigDict(extra="ignore")
    link: LinkConfig = LinkConfig()
    status: StatusEndpointConfig = StatusEndpointConfig()


def load_endpoints(path: str | None) -> _Endpoints:
    found = path or default_config_path("master") or default_config_path("slave")
    try:
        return load_config(_Endpoints, found)
    except ConfigError as exc:
        raise ClientError(" ".join(str(exc).split())) from exc


def _connect_to(listen: str) -> str:
    """A daemon's listen address as a client dials it."""
    return {"0.0.0.0": "127.0.0.1", "": "127.0.0.1", "::": "::1"}.get(listen, listen)


def slave_target(
    config: str | None, host: str | None, port: int | None, socket: str | None
) -> Target:
    link = load_endpoints(config).link
    # the admin socket, when configured and no address was given, needs no certificate
    socket_path = socket or (link.admin_socket if host is None and port is None else None)
    return Target(
        host or _connect_to(link.host),
        port if port is not None else link.port,
        unix_path=socket_path,
        ssl_context=client_ssl_context(link.tls) if link.tls else None,
        server_hostname=link.tls.peer_name if link.tls else None,
    )


def master_target(
    config: str | None, host: str | None, port: int | None, socket: str | None
) -> Target:
    ends = load_endpoints(config)
    status, link = ends.status, ends.link
    socket_path = socket or (status.socket if host is None and port is None else None)
    if not socket_path and status.port is None:
        raise ClientError(
            "the master's status endpoint has no TCP port (status.port) here: "
            "give --socket or --port"
        )
    tls = link.tls if not socket_path else None
    if tls is not None and not status.server_name:
        raise ClientError(
            "the master's status endpoint uses TLS: set status.server_name (the "
            "name in the master's certificate) in the configuration"
        )
    return Target(
        host or _connect_to(status.host),
        port if port is not None else (status.port or 5711),
        unix_path=socket_path,
        ssl_context=client_ssl_context(tls) if tls else None,
        server_hostname=status.server_name if tls else None,
        daemon="master",
    )
