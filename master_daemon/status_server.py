"""The master's status endpoint: what the handle, the teleoperation and the link are doing, for
`rcs status --master` and `rcs watch`.

It speaks the slave's monitor protocol (the same frames, `SlaveSession` on this end, so the one
state table refuses anything but Hello, Heartbeat and StatusRequest from a monitor with
`FORBIDDEN`) and authorises as the slave does: mutual TLS when `[link.tls]` is configured,
plaintext TCP only in loopback mode (`link.plaintext = true`, a loopback address), and an
optional local Unix socket whose file permissions decide who may connect. Only the MONITOR role
is admitted: nobody steers the master through it.

The endpoint must never slow the sampling: it answers from a `Status` rebuilt at most every
`cache_s` from in-memory counters (no I/O), and each connection has a token bucket of status
requests; a flood is cut off. It is an observer, so a port it cannot bind is logged and the
master runs on without it.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import os
import ssl
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import structlog
from pydantic import BaseModel, ConfigDict, Field

from firmware_shims.daemon.tls import require_loopback_bound
from protocol.errors import ProtocolError, Reason, RemoteProtocolError
from protocol.messages import (
    MAX_ABS_POSITION_MU,
    AckReason,
    Axis,
    Heartbeat,
    HeartbeatAck,
    HelloAck,
    Role,
    Status,
    StatusRequest,
)
from protocol.session import (
    Control,
    HelloReceived,
    PeerError,
    SlaveSession,
    StepLedger,
    error_frame,
)
from protocol.steplog import StepLogWriter

if TYPE_CHECKING:
    from master_daemon.link import SlaveLink
    from master_daemon.teleop import Teleoperation

log = structlog.get_logger("master.status")

#: `Status.extra_json`'s bound (the frame's); the master's sections are packed to fit it
EXTRA_JSON_MAX = 1500
#: step rows kept for monitors (the last few are shown; all of them fit one frame)
RECENT_STEPS = 8


class StatusEndpointConfig(BaseModel):
    """`[status]`: where the master answers monitors."""

    model_config = ConfigDict(extra="forbid")
    enabled: bool = True
    host: str = "127.0.0.1"
    port: int | None = Field(default=5711, ge=0, le=65535)  # None: no TCP; 0: any free port
    #: a local Unix socket as well (e.g. /run/rcs/master.sock); its mode decides who may read
    socket: str | None = None
    socket_mode: int = Field(default=0o660, ge=0, le=0o777)
    #: TLS: the name in the master's certificate that `rcs status --master` checks
    server_name: str | None = None
    max_monitors: int = Field(default=4, ge=1, le=64)
    status_rate_hz: float = Field(default=50.0, gt=0.0, le=10000.0)
    status_burst: int = Field(default=20, ge=1, le=10000)
    handshake_timeout_s: float = Field(default=1.0, gt=0.0, le=30.0)
    monitor_idle_s: float = Field(default=60.0, gt=0.0)
    cache_s: float = Field(default=0.02, ge=0.0, le=1.0)  # one Status serves every monitor


# -- what is reported --------------------------------------------------------------------------
def _num(value: Any, digits: int = 4) -> Any:
    """JSON-safe and short: floats rounded, NaN/inf as null."""
    if isinstance(value, float):
        return round(value, digits) if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _num(v, digits) for k, v in value.items()}
    if isinstance(value, list):
        return [_num(v, digits) for v in value]
    return value


def fit_json(extra: dict[str, Any], limit: int = EXTRA_JSON_MAX) -> str:
    """Compact JSON within `limit` characters: the step rows shrink first, then the largest
    sections are replaced by a note rather than cut mid-text."""
    extra = dict(extra)
    while True:
        text = json.dumps(extra, separators=(",", ":"))
        if len(text) <= limit or not extra:
            return text if len(text) <= limit else "{}"
        steps = extra.get("steps")
        if isinstance(steps, list) and len(steps) > 1:
            extra["steps"] = steps[1:]
            continue
        biggest = max(extra, key=lambda k: len(json.dumps(extra[k])))
        extra[biggest] = "omitted (too long for one Status frame)"


class StatusRecorder(StepLogWriter):
    """The teleoperation's step log as seen by monitors: the last rows in memory (the step
    errors, round trips and tracking lag `rcs watch` shows), passed on to the configured CSV
    writer when there is one."""

    def __init__(self, inner: StepLogWriter | None, keep: int = RECENT_STEPS) -> None:
        # no file of its own: StepLogWriter.__init__ is not called
        self.inner = inner
        self.path = inner.path if inner is not None else Path(os.devnull)
        self.recent: deque[dict[str, Any]] = deque(maxlen=keep)
        self.rows = 0
        self.last_force_n: float | None = None
        self.last_rtt_ms: float | None = None
        self.last_lag_ms: float | None = None

    def write(self, row: dict[str, Any]) -> None:
        if self.inner is not None:
            self.inner.write(row)
        self.rows += 1
        before, after, cmd = row.get("slave_before_mm"), row.get("slave_after_mm"), row["cmd_mm"]
        error = None
        if row["status"] == "DONE" and before is not None and after is not None:
            error = after - before - cmd
        if row.get("force_n") is not None:
            self.last_force_n = row["force_n"]
        if row.get("rtt_ms") is not None:
            self.last_rtt_ms = row["rtt_ms"]
        if row.get("lag_ms") is not None:
            self.last_lag_ms = row["lag_ms"]
        self.recent.append(
            {
                "seq": row.get("seq"),
                "status": row["status"],
                "reason": row.get("reason", ""),
                "cmd_mm": cmd,
                "slave_mm": after,
                "err_mm": error,  # slave displacement − command (the loopback's convention)
                "rtt_ms": row.get("rtt_ms"),
                "lag_ms": row.get("lag_ms"),
            }
        )

    def close(self) -> None:
        if self.inner is not None:
            self.inner.close()


class MasterStatus:
    """Builds the master's `Status` (and the HelloAck a monitor gets) from in-memory state."""

    def __init__(
        self,
        link: SlaveLink,
        teleop: Teleoperation,
        recorder: StatusRecorder,
        *,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.link = link
        self.teleop = teleop
        self.recorder = recorder
        self._clock = clock
        self._started = clock()

    def _handle(self) -> dict[str, Any]:
        """The handle's own counters (encoder counts, clutch, ADC channels): hardware and
        sim_hardware backends; a scripted source has none."""
        motion = self.teleop.motion
        report = getattr(motion, "status", None)
        out: dict[str, Any] = dict(report()) if callable(report) else {"backend": "scripted"}
        analog = getattr(motion, "analog", None)
        if analog is not None:
            cfg, st = analog.config, analog.state
            volts_per_code = cfg.vref_v / 256
            out["lever_v"] = st.codes[cfg.clamp_channel] * volts_per_code
            out["lever"] = {True: "closed", False: "open", None: "unknown"}[st.clamp_closed]
            force = self.recorder.last_force_n
            if force is not None and math.isfinite(force):  # what the indicator shows
                out["force_dac"] = min(255, round(abs(force) / cfg.force_full_scale_n * 255))
        return out

    def status(self) -> Status:
        teleop, link = self.teleop, self.link
        sample = teleop.last_sample
        tr, rot = teleop.segmenters[Axis.TRANSLATION], teleop.segmenters[Axis.ROTATION]
        linked = link.status()
        handle = self._handle()
        fault = sample.fault if sample is not None else ""
        stats = teleop.stats
        rtts = stats.rtt_ms[-50:]
        extra = {
            "handle": _num(handle, 3),
            "knob": {
                "translation_mm": sample.translation_mm if sample else None,
                "rotation_deg": sample.rotation_deg if sample else None,
                "clutch_engaged": sample.clutch_engaged if sample else None,
                "slave_mm": teleop.slave_mm,
            },
            "teleop": {
                "steps_sent": stats.steps_sent,
                "pending_mm": tr.pending_mu,
                "in_flight_mm": tr.frame.in_flight_mu,  # sent, not yet acknowledged
                "rtt_ms": self.recorder.last_rtt_ms,
                "rtt_mean_ms": sum(rtts) / len(rtts) if rtts else None,
                "lag_ms": self.recorder.last_lag_ms,
                "outages": stats.link_outages,
                "last_fault": stats.last_fault,
                **{k: v for k, v in teleop.status().items() if k.startswith("lost_")},
            },
            "link": {k: v for k, v in linked.items() if k != "session_id"}
            | {
                "session": f"{linked['session_id']:#010x}",
                "slave": f"{link.config.host}:{link.config.port}",
            },
            "steps": list(self.recorder.recent),
        }
        state = "fault" if fault else ("connected" if linked["connected"] else "connecting")
        return Status(
            translation_mm=_clip(tr.frame.master_mu(tr.travel_mu())),
            rotation_deg=_clip(rot.frame.master_mu(rot.travel_mu())),
            fault_reason=AckReason.NONE,
            clamp_closed=sample.clamp_closed if sample is not None else True,
            master_connected=bool(linked["connected"]),  # here: connected to the slave
            steps_done=stats.steps_done,
            steps_rejected=stats.steps_rejected,
            steps_fault=stats.steps_fault,
            steps_replayed=int(linked["replays"]),
            frames_rejected=sum(int(v) for v in linked["errors"].values()),
            uptime_s=max(0.0, self._clock() - self._started),
            force_n=_force(self.recorder.last_force_n),
            state=state,
            model_id=(link.hello_ack.model_id if link.hello_ack is not None else "")[:500],
            fault_detail=fault[:500],
            extra_json=fit_json(_num(extra)),
        )

    def hello_ack(self) -> HelloAck:
        """What a monitor learns first: where the hand is, and the slave's limits as the master
        last heard them (wide bounds before the first session)."""
        st = self.status()
        slave = self.link.hello_ack
        return HelloAck(
            resumed=False,
            last_executed_seq=self.link.session.last_acked_seq,
            translation_mm=st.translation_mm,
            translation_target_mm=st.translation_mm,
            rotation_deg=st.rotation_deg,
            rotation_target_deg=st.rotation_deg,
            translation_min_mm=slave.translation_min_mm if slave else -MAX_ABS_POSITION_MU,
            translation_max_mm=slave.translation_max_mm if slave else MAX_ABS_POSITION_MU,
            max_step_mm=slave.max_step_mm if slave else 1.0,
            max_speed_mm_s=slave.max_speed_mm_s if slave else 1.0,
            link_timeout_ms=max(1, round(self.link.config.link_timeout_s * 1e3)),
            clamp_closed=st.clamp_closed,
            fault=st.state == "fault",
            model_id=st.model_id,
        )


def _clip(value_mu: float) -> float:
    if not math.isfinite(value_mu):
        return 0.0
    return max(-MAX_ABS_POSITION_MU, min(MAX_ABS_POSITION_MU, value_mu))


def _force(force_n: float | None) -> float | None:
    if force_n is None or not math.isfinite(force_n):
        return None
    return max(-1000.0, min(1000.0, force_n))


# -- the server --------------------------------------------------------------------------------
@dataclass
class TokenBucket:
    """StatusRequests a connection may send: `rate_hz` on average, `burst` at once."""

    rate_hz: float
    burst: int
    tokens: float = 0.0
    at: float = 0.0
    over: int = 0  # requests refused in a row

    def take(self, now: float) -> bool:
        self.tokens = min(float(self.burst), self.tokens + (now - self.at) * self.rate_hz)
        self.at = now
        if self.tokens >= 1.0:
            self.tokens -= 1.0
            self.over = 0
            return True
        self.over += 1
        return False


@dataclass
class EndpointStats:
    connections: int = 0
    monitors: int = 0
    refused: dict[str, int] = field(default_factory=dict)
    status_throttled: int = 0


class _Closing(Exception):
    """The peer said Error: close quietly."""


class StatusServer:
    """Monitors of the master: TCP (TLS unless loopback mode) and/or a local Unix socket."""

    def __init__(
        self,
        config: StatusEndpointConfig,
        source: MasterStatus,
        *,
        ssl_context: ssl.SSLContext | None = None,
    ) -> None:
        self.config = config
        self.source = source
        self.ssl_context = ssl_context
        self.port: int | None = None
        self.stats = EndpointStats()
        self._ledger = StepLedger()  # only for the connection nonces: monitors never act
        self._monitors = 0
        self._cache: tuple[float, Status] | None = None
        self._servers: list[asyncio.base_events.Server] = []
        self._socket_bound = False  # ours to remove at close

    async def start(self) -> None:
        """Listen; a place that cannot be bound is logged, never fatal (an observer must not
        stop the teleoperation)."""
        cfg = self.config
        if cfg.port is not None:
            await self._start_tcp(cfg)
        if cfg.socket:
            path = Path(cfg.socket)
            try:
                if path.is_socket():
                    path.unlink()  # a stale socket of an earlier run
                server = await asyncio.start_unix_server(
                    lambda r, w: self._handle(r, w, "unix"), path=str(path)
                )
                os.chmod(path, cfg.socket_mode)
                self._servers.append(server)
                self._socket_bound = True
                log.info("status_listening", socket=str(path))
            except OSError as exc:
                log.error(
                    "status_endpoint_unavailable",
                    where=str(path),
                    error=exc.strerror or str(exc),
                    action="teleoperation goes on without the status socket",
                )

    async def _start_tcp(self, cfg: StatusEndpointConfig) -> None:
        """The TCP endpoint; plaintext only where the bound socket really is loopback (a
        wildcard or a name resolving elsewhere is refused, logged, and not served)."""
        assert cfg.port is not None
        tls = self.ssl_context is not None
        try:
            server = await asyncio.start_server(
                lambda r, w: self._handle(r, w, "tls" if tls else "plaintext"),
                cfg.host,
                cfg.port,
                ssl=self.ssl_context,
                ssl_handshake_timeout=cfg.handshake_timeout_s if tls else None,
                start_serving=False,
            )
        except OSError as exc:
            log.error(
                "status_endpoint_unavailable",
                where=f"{cfg.host}:{cfg.port}",
                error=exc.strerror or str(exc),
                hint="another master on this machine? set status.port (0: any free port)",
                action="teleoperation goes on without the status endpoint",
            )
            return
        if not tls:
            try:
                require_loopback_bound("status.host", server.sockets)
            except OSError as exc:
                server.close()
                log.error(
                    "status_endpoint_refused",
                    error=str(exc),
                    action="teleoperation goes on without the status endpoint",
                )
                return
        await server.start_serving()
        self._servers.append(server)
        self.port = server.sockets[0].getsockname()[1]
        log.info("status_listening", host=cfg.host, port=self.port, tls=tls)

    async def close(self) -> None:
        for server in self._servers:
            server.close()
        self._servers.clear()
        if self._socket_bound and self.config.socket:
            self._socket_bound = False
            with contextlib.suppress(OSError):
                os.unlink(self.config.socket)

    def _status(self, now: float) -> Status:
        cached = self._cache
        if cached is None or now - cached[0] > self.config.cache_s:
            cached = (now, self.source.status())
            self._cache = cached
        return cached[1]

    async def _handle(
        self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter, transport: str
    ) -> None:
        name = writer.get_extra_info("peername")
        peer = "{}:{}".format(*name[:2]) if isinstance(name, tuple) else transport
        conn_log = log.bind(peer=peer, transport=transport)
        session = SlaveSession(self._ledger)
        bucket = TokenBucket(self.config.status_rate_hz, self.config.status_burst)
        admitted = False
        self.stats.connections += 1
        try:
            while True:
                limit = self.config.monitor_idle_s if admitted else self.config.handshake_timeout_s
                try:
                    async with asyncio.timeout(limit):
                        data = await reader.read(65536)
                except TimeoutError:
                    conn_log.info("idle" if admitted else "handshake_timeout", action="close")
                    break
                if not data:
                    break
                events = session.receive_data(data)
                while events:
                    for event in events:
                        if isinstance(event, HelloReceived):
                            self._admit(session, event, writer)
                            admitted = True
                        else:
                            self._answer(session, event, bucket, writer)
                    events = session.receive_data(b"")
                await writer.drain()
        except ProtocolError as exc:
            reason = exc.reason.name
            self.stats.refused[reason] = self.stats.refused.get(reason, 0) + 1
            conn_log.warning("refused", reason=reason, detail=exc.detail, action="close")
            if not writer.is_closing():
                writer.write(error_frame(exc.reason, exc.detail, session.nonce or 0))
        except _Closing:
            pass
        except (ConnectionError, ssl.SSLError) as exc:
            conn_log.info("connection_error", error=str(exc))
        finally:
            if admitted:
                self._monitors -= 1
            writer.close()

    def _admit(
        self, session: SlaveSession, event: HelloReceived, writer: asyncio.StreamWriter
    ) -> None:
        if event.role is not Role.MONITOR:
            raise RemoteProtocolError(
                Reason.UNAUTHORISED,
                f"the master's status endpoint admits monitors only (not {event.role.name})",
            )
        if self._monitors >= self.config.max_monitors:
            raise RemoteProtocolError(Reason.BUSY, "too many monitors")
        session.admit()
        self._monitors += 1
        self.stats.monitors += 1
        writer.write(session.send(self.source.hello_ack()))

    def _answer(
        self,
        session: SlaveSession,
        event: object,
        bucket: TokenBucket,
        writer: asyncio.StreamWriter,
    ) -> None:
        if isinstance(event, PeerError):
            raise _Closing
        # the table admits nothing else from a monitor: anything but a Control is a bug here
        assert isinstance(event, Control), type(event).__name__
        msg = event.message
        now = time.monotonic()
        if isinstance(msg, Heartbeat):
            st = self._status(now)
            writer.write(
                session.send(
                    HeartbeatAck(sent_ns=msg.sent_ns, busy=False, fault=st.state == "fault")
                )
            )
        elif isinstance(msg, StatusRequest):
            if bucket.take(now):
                writer.write(session.send(self._status(now)))
                return
            self.stats.status_throttled += 1
            if bucket.over > 4 * bucket.burst:
                raise RemoteProtocolError(
                    Reason.RATE_LIMITED,
                    f"status requested faster than {bucket.rate_hz:g}/s; connection closed",
                )
