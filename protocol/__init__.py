"""The master–slave wire protocol, sans-IO: frames, messages, session state machines, timers.

No sockets and no asyncio here; the daemons own the I/O (see master_daemon.link / slave_daemon).
"""

from protocol.errors import LocalProtocolError, ProtocolError, Reason, RemoteProtocolError
from protocol.frame import FLAG_REPLAY, MAX_FRAME, Frame, FrameDecoder, encode_frame
from protocol.messages import *  # noqa: F403
from protocol.messages import MESSAGE_TYPES, Message
from protocol.session import (
    AwaitRunning,
    Control,
    ExecuteAction,
    HelloReceived,
    MasterSession,
    MasterState,
    ReplayAck,
    SlaveSession,
    SlaveState,
    StepLedger,
    Verdict,
    error_frame,
)
from protocol.timers import Deadman, HeartbeatSchedule

__all__ = [
    "FLAG_REPLAY",
    "MAX_FRAME",
    "MESSAGE_TYPES",
    "AwaitRunning",
    "Control",
    "Deadman",
    "ExecuteAction",
    "Frame",
    "FrameDecoder",
    "HeartbeatSchedule",
    "HelloReceived",
    "LocalProtocolError",
    "MasterSession",
    "MasterState",
    "Message",
    "ProtocolError",
    "Reason",
    "RemoteProtocolError",
    "ReplayAck",
    "SlaveSession",
    "SlaveState",
    "StepLedger",
    "Verdict",
    "encode_frame",
    "error_frame",
]
