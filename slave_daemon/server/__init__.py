"""The slave's server: one master at a time, observers (monitors, admins) up to their slots, the
deadman, and the execution of the master's actions.

- `control`: the `SlaveServer` — who controls the robot, the deadman, running the actions
- `listening`: the TCP port and the admin socket, the handshake bound, how connections are read
- `access`: credentials and roles — who may do what (docs/protocol.md, threat model)
- `admin`: the admin's requests (reset, drive referencing, the model store)
- `status`: what monitors are told (`Status`, `HelloAck`, the link's counters)
"""

from slave_daemon.server.control import SlaveServer

__all__ = ["SlaveServer"]
