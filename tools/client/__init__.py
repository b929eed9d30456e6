"""The one client of the daemons: `Target` (where one answers: TCP, TLS or the slave's admin
Unix socket), `ClientError` (why it could not be reached or refused, one line), `Connection`
(a session as a role) and what is built on it — `AdminLink` (model store, home, zero),
`ScriptedMaster` (given steps, one at a time), `MonitorClient` and `call`/`monitor_call`
(status, reset, stop) — and the target options every command that talks to a daemon shares
(`add_target_options`, `args_target`)."""

from tools.client.admin import AdminLink
from tools.client.connection import ADMIN_HINT, ClientError, Connection, Target
from tools.client.master import STUCK_MM, ScriptedMaster
from tools.client.monitor import MonitorClient, call, monitor_call, role_for
from tools.client.targets import add_target_options, args_target, master_target, slave_target

__all__ = [
    "ADMIN_HINT",
    "STUCK_MM",
    "AdminLink",
    "ClientError",
    "Connection",
    "MonitorClient",
    "ScriptedMaster",
    "Target",
    "add_target_options",
    "args_target",
    "call",
    "master_target",
    "monitor_call",
    "role_for",
    "slave_target",
]
